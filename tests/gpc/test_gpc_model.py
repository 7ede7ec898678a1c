"""The GPC's prediction model against independent references.

- the compiled matrix exponential against scipy.linalg.expm;
- the linearisation against the dynamics module (B_c = M^-1 J^T, drift = forward dynamics
  at zero torque, A_c against an independent finite difference of forward_dynamics);
- G u + f against the step-by-step recursion of the same discrete model (paper 000 eq. 6),
  which checks the block-Toeplitz assembly;
- G against the nonlinear plant: the change of the simulated outputs for a small torque
  change is G times it (first order), and the free response f matches the nonlinear motion
  under the linearisation torque to second order in the horizon.
"""
import numpy as np
import pytest
import scipy.linalg

from crosshead_controller.gpc_model import PredictionModel, expm_small, toeplitz_indices
from crosshead_model.dynamics import dynamics_terms, forward_dynamics
from crosshead_model.geometry import load_robot

MODEL = load_robot()
Q0 = np.array([0.03, -0.02, 0.15])
QD0 = np.array([0.2, -0.1, 0.5])
U0 = np.array([1.0, -0.5, 0.3, 0.8])


@pytest.mark.parametrize("scale", [1e-3, 0.3, 3.0, 40.0])
def test_expm_matches_scipy(scale):
    rng = np.random.default_rng(3)
    a = rng.normal(size=(11, 11)) * scale
    out = np.empty((11, 11))
    expm_small(a, out)
    ref = scipy.linalg.expm(a)
    assert np.max(np.abs(out - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))


@pytest.mark.parametrize("friction", ["frozen", "linearised", "none"])
def test_linearisation_matches_dynamics(friction):
    pm = PredictionModel(MODEL.packed, 5, 0.002, friction)
    assert pm.update(Q0, QD0, U0) == 0
    t = dynamics_terms(MODEL, Q0, QD0)
    np.testing.assert_allclose(pm.b_c[3:], np.linalg.solve(t.mass, t.jacobian.T), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(pm.b_c[:3], 0.0)
    np.testing.assert_array_equal(pm.a_c[:3, 3:], np.eye(3))
    if friction != "none":
        # the drift at the linearisation point is the true acceleration at zero torque
        np.testing.assert_allclose(pm.drift[3:], forward_dynamics(MODEL, Q0, QD0, np.zeros(4)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pm.drift[:3], QD0)


def test_state_jacobian_matches_independent_difference():
    pm = PredictionModel(MODEL.packed, 5, 0.002, "linearised")
    pm.update(Q0, QD0, U0)
    eps = 1e-5   # another step than the kernel's, one-sided from forward_dynamics
    ref = np.zeros((3, 6))
    base = forward_dynamics(MODEL, Q0, QD0, U0)
    for c in range(6):
        q, qd = Q0.copy(), QD0.copy()
        (q if c < 3 else qd)[c % 3] += eps
        ref[:, c] = (forward_dynamics(MODEL, q, qd, U0) - base) / eps
    np.testing.assert_allclose(pm.a_c[3:], ref, rtol=2e-3, atol=2e-3 * np.max(np.abs(ref)))


def test_toeplitz_indices_cover_the_lower_block_triangle():
    n = 4
    dest, src = toeplitz_indices(n)
    assert dest.size == src.size == 12 * n * (n + 1) // 2
    assert np.unique(dest).size == dest.size
    rows, cols = np.divmod(dest, 4 * n)
    assert np.all(rows // 3 >= cols // 4)


@pytest.mark.parametrize("horizon", [1, 3, 10])
def test_prediction_equals_the_recursion(horizon):
    pm = PredictionModel(MODEL.packed, horizon, 0.01, "frozen")
    pm.update(Q0, QD0, U0)
    rng = np.random.default_rng(horizon)
    u = rng.normal(size=(horizon, 4)) * 3.0
    pred = (pm.G @ u.reshape(-1) + pm.f).reshape(horizon, 3)
    np.testing.assert_allclose(pred, pm.simulate(u), rtol=1e-12, atol=1e-14)
    # the block upper triangle is zero: a torque never acts before it is applied
    for i in range(horizon):
        assert np.all(pm.G[3 * i:3 * i + 3, 4 * (i + 1):] == 0.0)


def _nonlinear_outputs(q0, qd0, u_seq, h, substeps=40):
    """RK4 of the full nonlinear dynamics with each torque held over h; poses (N, 3)."""
    x = np.concatenate([q0, qd0])
    out = []

    def deriv(s, u):
        return np.concatenate([s[3:], forward_dynamics(MODEL, s[:3], s[3:], u)])

    dt = h / substeps
    for u in u_seq:
        for _ in range(substeps):
            k1 = deriv(x, u)
            k2 = deriv(x + 0.5 * dt * k1, u)
            k3 = deriv(x + 0.5 * dt * k2, u)
            k4 = deriv(x + dt * k3, u)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x[:3].copy())
    return np.array(out)


def test_G_is_the_torque_sensitivity_of_the_nonlinear_plant():
    n, h = 4, 0.005
    pm = PredictionModel(MODEL.packed, n, h, "linearised")
    pm.update(Q0, QD0, U0)
    rng = np.random.default_rng(7)
    delta = rng.normal(size=(n, 4))
    base = np.tile(U0, (n, 1))
    eps = 1e-3
    plus = _nonlinear_outputs(Q0, QD0, base + eps * delta, h)
    minus = _nonlinear_outputs(Q0, QD0, base - eps * delta, h)
    sens = ((plus - minus) / (2 * eps)).reshape(-1)
    lin = pm.G @ delta.reshape(-1)
    # the linearisation is exact at t = 0; along the horizon the state moves by ~0.4 mm, so
    # the sensitivity drifts by about half a per cent
    assert np.max(np.abs(sens - lin)) <= 0.02 * np.max(np.abs(lin))


@pytest.mark.parametrize("h", [0.002, 0.004])
def test_free_response_matches_the_nonlinear_motion_to_second_order(h):
    n = 5
    pm = PredictionModel(MODEL.packed, n, h, "linearised")
    pm.update(Q0, QD0, U0)
    truth = _nonlinear_outputs(Q0, QD0, np.tile(U0, (n, 1)), h, substeps=10)
    pred = (pm.G @ np.tile(U0, n) + pm.f).reshape(n, 3)
    travel = np.max(np.abs(truth[-1] - Q0))
    err = np.max(np.abs(pred - truth))
    # error of a linearisation frozen over the horizon T = n h: O(T^3) against a travel O(T)
    assert err <= 2e-4 * travel * (h / 0.004) ** 2
