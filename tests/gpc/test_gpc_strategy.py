"""The GPC strategy at single steps, against a model of its criterion built here.

``Criterion`` is the GPC's stated problem written out independently of ``gpc_model`` and
``gpc_qp``: the platform dynamics linearised by finite differences of
``crosshead_model.dynamics.forward_dynamics`` (friction frozen, linearised or left out as
the setting says), discretised by ``scipy.linalg.expm``, predicted step by step, and the
cost |W (G u + f - w)|^2 + lambda |u - u_ff|^2 minimised by a dense least-squares solve. The
checks: the returned first move is that minimiser (every friction mode, both penalty units,
with and without feedforward); the constrained plan costs less than any feasible
perturbation of it and less than the clipped unconstrained plan; lambda -> 0 approaches the
minimum-norm exact-tracking solution and a larger lambda gives a smaller planned effort;
limits, signs and increments hold over the plan; solver failures fall back and are counted
in the result; bad input holds the last command.
"""
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from crosshead_controller.controller import ControllerSettings
from crosshead_controller.errors import SettingsError
from crosshead_controller.gpc import COUNTS, GpcStrategy
from crosshead_controller.settings import make_strategy
from crosshead_controller.strategy import ControlInput, StrategyResult
from crosshead_model.dynamics import forward_dynamics, friction, inverse_dynamics_batch
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles, jacobian
from crosshead_model.trajectory import Trajectory

MODEL = load_robot()
GEOMETRY = MODEL.geometry
LIMIT = float(MODEL.drives.torque_limit[0])

#: the tolerance stated in docs/gpc.md for QP against unconstrained with no active limit
AGREEMENT_NM = 1e-4
#: first move against the independent minimiser [N m]: both solve the same problem up to the
#: finite-difference error of the linearisations (smooth friction modes; the tanh Coulomb
#: term linearised leaves ~1e-7)
MINIMISER_NM = {"frozen": 1e-8, "none": 1e-8, "linearised": 1e-6}


def gpc(**settings) -> GpcStrategy:
    """A GPC from a settings mapping; no bumpless offset, so that a step gives the optimum."""
    return make_strategy("gpc", MODEL, {"bumpless_time": 0.0, **settings})


def _input(pose, velocity, target, *, period=0.002, time=0.0, ramp=0.05):
    """A ControlInput whose reference moves from ``pose`` towards ``target`` in ``ramp`` s."""
    pose = np.asarray(pose, float)
    target = np.asarray(target, float)
    knots = np.linspace(0, 1, 6)[:, None]
    s = 10 * knots ** 3 - 15 * knots ** 4 + 6 * knots ** 5
    sd = (30 * knots ** 2 - 60 * knots ** 3 + 30 * knots ** 4) / ramp
    sdd = (60 * knots - 180 * knots ** 2 + 120 * knots ** 3) / ramp ** 2
    traj = Trajectory(time, ramp / 5, pose + s * (target - pose), sd * (target - pose), sdd * (target - pose))
    rq, rv, ra = traj.sample(time)
    return ControlInput(time=time, period=period, pose=pose, velocity=np.asarray(velocity, float),
                        drive_angles=drive_angles(GEOMETRY, pose), drive_rates=jacobian(GEOMETRY, pose) @ velocity,
                        jacobian=jacobian(GEOMETRY, pose), ref_pose=rq, ref_velocity=rv, ref_acceleration=ra,
                        preview=lambda n, h: traj.preview(time, n, h),
                        ref_drive_angles=drive_angles(GEOMETRY, rq), ref_drive_rates=jacobian(GEOMETRY, rq) @ rv)


class Criterion:
    """The GPC's criterion at one step, built from the plant model alone (see the module doc).

    Args:
        inp: the step's input. last_command: the torque the GPC linearises about (4,).
        horizon, multiple: N and h / Ts. penalty: lambda, relative to sigma_max(W G)^2
            unless ``paper_units``. weights: W (3,). feedforward: penalise u - u_ff.
        friction_mode: "frozen" (the friction torque of the present rates held), "linearised"
            or "none", as the GPC setting ``friction``.
    """

    def __init__(self, inp, last_command, *, horizon=10, multiple=5, penalty=1e-5, paper_units=False,
                 weights=(1.0, 1.0, 1.0), feedforward=True, friction_mode="frozen"):
        n = horizon
        h = inp.period * multiple
        q0, qd0 = np.asarray(inp.pose, float), np.asarray(inp.velocity, float)
        frozen = friction(MODEL, jacobian(GEOMETRY, q0) @ qd0)

        def accel(x, u):
            # forward_dynamics subtracts the friction at the rates of x; put back what the mode says
            q, qd = x[:3], x[3:]
            rates_friction = friction(MODEL, jacobian(GEOMETRY, q) @ qd)
            extra = {"frozen": rates_friction - frozen, "none": rates_friction, "linearised": 0.0}[friction_mode]
            return forward_dynamics(MODEL, q, qd, u + extra)

        x0 = np.concatenate([q0, qd0])
        u0 = np.asarray(last_command, float)
        a_c = np.zeros((6, 6))
        a_c[:3, 3:] = np.eye(3)
        eps = 1e-5
        for c in range(6):
            dx = np.zeros(6)
            dx[c] = eps
            a_c[3:, c] = (accel(x0 + dx, u0) - accel(x0 - dx, u0)) / (2 * eps)
        at_rest = accel(x0, np.zeros(4))
        b_c = np.zeros((6, 4))
        for i in range(4):
            b_c[3:, i] = accel(x0, np.eye(4)[i]) - at_rest     # exact: affine in u
        aug = np.zeros((11, 11))
        aug[:6, :6], aug[:6, 6:10], aug[:6, 10] = a_c * h, b_c * h, np.concatenate([qd0, at_rest]) * h
        e = scipy.linalg.expm(aug)
        phi, b_d, d_d = e[:6, :6], e[:6, 6:10], e[:6, 10]

        def outputs(u_seq):
            x, out = np.zeros(6), []
            for k in range(n):
                x = phi @ x + b_d @ u_seq[4 * k:4 * k + 4] + d_d
                out.append(q0 + x[:3])
            return np.concatenate(out)

        self.f = outputs(np.zeros(4 * n))
        self.G = np.column_stack([outputs(col) - self.f for col in np.eye(4 * n)])
        self.w = np.asarray(inp.preview(n, h)[0], float).reshape(-1)
        self.W = np.tile(np.asarray(weights, float), n)
        self.sigma_max = float(np.linalg.norm(self.W[:, None] * self.G, 2))
        self.lam = penalty if paper_units else penalty * self.sigma_max ** 2
        if feedforward:
            # the efforts at the intervals' midpoints; the first move acts over one control
            # period, so its feedforward is the middle of that
            later = [np.asarray(a, float)[2::2] for a in inp.preview(2 * n, 0.5 * h)]
            first = [np.asarray(a, float) for a in inp.preview(1, 0.5 * inp.period)]
            poses, vels, accs = (np.vstack([f, a]) for f, a in zip(first, later))
            self.u_ff = inverse_dynamics_batch(MODEL, poses, vels, accs).reshape(-1)
        else:
            self.u_ff = np.zeros(4 * n)

    def cost(self, plan) -> float:
        u = np.asarray(plan, float).reshape(-1)
        r = self.W * (self.G @ u + self.f - self.w)
        return float(r @ r + self.lam * (u - self.u_ff) @ (u - self.u_ff))

    def minimiser(self) -> np.ndarray:
        m = self.u_ff.size
        a = np.vstack([self.W[:, None] * self.G, np.sqrt(self.lam) * np.eye(m)])
        b = np.concatenate([self.W * (self.w - self.f), np.sqrt(self.lam) * self.u_ff])
        return np.linalg.lstsq(a, b, rcond=None)[0]

    def min_norm_exact(self) -> np.ndarray:
        """The smallest plan with G u + f = w exactly (3N equations, 4N unknowns)."""
        return np.linalg.pinv(self.G, rcond=1e-10) @ (self.w - self.f)


def _far_step(**settings):
    """A step whose unconstrained optimum needs far more than the drive limit."""
    g = gpc(**settings)
    inp = _input([0, 0, 0], [0, 0, 0], [0.03, -0.02, 0.2], ramp=0.03)
    g.reset(inp, np.zeros(4))
    return g, inp, g.step(inp)


# -- settings (the rules are crosshead_controller.settings'; the GPC trusts them) --------------
def test_defaults_and_ros_style_values_make_typed_settings():
    g = gpc()
    assert g.settings.horizon == 10 and isinstance(g.settings.horizon, int) and g.settings.paper_units is False
    # ROS parameters are doubles: integral floats and 0/1 flags are accepted
    g = gpc(horizon=12.0, paper_units=1.0, output_weights=[1, 2, 3], qp_active_set=1.0)
    assert g.settings.horizon == 12 and g.settings.paper_units is True and g.settings.qp_active_set is True
    np.testing.assert_array_equal(g.weights, [1.0, 2.0, 3.0])


@pytest.mark.parametrize("settings, match", [
    ({"horizn": 5}, "unknown gain gains.gpc.horizn; valid: horizon, "),
    ({"horizon": 0}, r"'gains.gpc.horizon' must be an integer in \[1, 60\], got 0"),
    ({"horizon": 2.5}, r"'gains.gpc.horizon' must be an integer in \[1, 60\], got 2.5"),
    ({"penalty": -1.0}, r"'gains.gpc.penalty' must be in \[0, 1e\+12\], got -1"),
    ({"penalty": float("nan")}, r"'gains.gpc.penalty' must be in \[0, 1e\+12\], got nan"),
    ({"paper_units": 2}, r"'gains.gpc.paper_units' must be 0 or 1 \(false or true\), got 2"),
    ({"friction": "coulomb"}, "unknown gains.gpc.friction 'coulomb': gains.gpc.friction must be one of frozen, "),
    ({"qp_active_set": 0.5}, "'gains.gpc.qp_active_set' must be 0 or 1"),
    ({"output_weights": [1, 1]}, "'gains.gpc.output_weights' must have 3 entries, got 2"),
    ({"output_weights": [1, 0, 1]}, r"'gains.gpc.output_weights' entries must be in \[1e-09, "),
    ({"torque_limit": -2.0}, r"'torque_limit' must be in \(0, 10000\], got -2"),
    ({"antibacklash_sign": [1, 0, 1, -1]}, "'antibacklash_sign' entries must be \\+1 or -1"),
    ({"constrained": "yes"}, "'gains.gpc.constrained' must be 0 or 1 \\(false or true\\), got 'yes'"),
])
def test_invalid_settings_are_refused_with_a_reason(settings, match):
    with pytest.raises(SettingsError, match=match):
        gpc(**settings)


def test_antibacklash_minimum_at_the_limit_names_both_fields():
    with pytest.raises(SettingsError, match=r"antibacklash_min \(15 N m\) equals the torque limit \(15 N m, "
                                            r"the robot file's\): under redundancy antibacklash"):
        gpc(redundancy="antibacklash", antibacklash_min=15.0)


def test_registry_and_controller_settings_build_the_strategy():
    assert isinstance(gpc(horizon=5), GpcStrategy)
    cs = ControllerSettings(strategy="gpc").with_gains("gpc", horizon=8.0, penalty=1e-6, paper_units=0.0)
    g = cs.validate(MODEL)
    assert isinstance(g, GpcStrategy) and g.settings.horizon == 8 and g.settings.penalty == 1e-6
    # the controller's common settings reach it
    assert g.settings.bumpless_time == cs.bumpless_time


# -- the result is the minimiser of the stated criterion ------------------------------------------
@pytest.mark.parametrize("friction_mode", ["frozen", "linearised", "none"])
@pytest.mark.parametrize("feedforward", [False, True])
@pytest.mark.parametrize("paper_units", [False, True])
def test_first_move_is_the_minimiser_of_the_stated_cost(friction_mode, feedforward, paper_units):
    inp = _input([0.01, -0.02, 0.1], [0.05, 0.02, 0.1], [0.02, -0.01, 0.2], ramp=0.1)
    last = np.array([0.3, -0.2, 0.1, 0.4])
    penalty = 5e-8 if paper_units else 1e-5
    g = gpc(friction=friction_mode, feedforward=feedforward, paper_units=paper_units, penalty=penalty,
            constrained=False)
    g.reset(inp, last)
    result = g.step(inp)
    crit = Criterion(inp, last, penalty=penalty, paper_units=paper_units, feedforward=feedforward,
                     friction_mode=friction_mode)
    best = crit.minimiser()
    assert np.max(np.abs(best[:4])) > 0.5                      # a move that matters
    np.testing.assert_allclose(result.torques, best[:4], rtol=0, atol=MINIMISER_NM[friction_mode])
    assert result.figures["lambda"] == pytest.approx(crit.lam, rel=1e-6)
    assert result.figures["sigma_max"] == pytest.approx(crit.sigma_max, rel=1e-6)


def test_output_weights_and_horizon_enter_the_criterion_as_stated():
    # lambda in absolute units: with unequal weights the two largest singular values of W G
    # lie close together and the first step's power-iteration estimate of sigma_max is ~1e-4 low
    inp = _input([0.0, 0.01, 0.0], [0.05, 0.0, 0.1], [0.002, 0.012, 0.05], ramp=0.1)
    shape = dict(horizon=6, multiple=3, penalty=5e-12, paper_units=True)
    g = gpc(horizon=6, prediction_multiple=3, output_weights=[1.0, 3.0, 0.2], penalty=5e-12, paper_units=True,
            constrained=False)
    g.reset(inp, np.zeros(4))
    u = g.step(inp).torques
    np.testing.assert_allclose(u, Criterion(inp, np.zeros(4), weights=(1.0, 3.0, 0.2), **shape).minimiser()[:4],
                               rtol=0, atol=1e-8)
    # the unweighted criterion has another minimiser: the weights are not ignored
    assert np.max(np.abs(Criterion(inp, np.zeros(4), **shape).minimiser()[:4] - u)) > 1e-3


@settings(max_examples=20, deadline=None)
@given(pose=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.3, 0.3)),
       velocity=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.3, 0.3)),
       move=st.tuples(st.floats(-0.03, 0.03), st.floats(-0.03, 0.03), st.floats(-0.2, 0.2)),
       limit=st.sampled_from([3.0, 8.0, 15.0]), scale=st.floats(1e-3, 1.0), seed=st.integers(0, 2**16))
def test_no_feasible_perturbation_of_the_plan_costs_less(pose, velocity, move, limit, scale, seed):
    inp = _input(pose, velocity, np.add(pose, move), ramp=0.05)
    g = gpc(torque_limit=limit, penalty=1e-6)
    g.reset(inp, np.zeros(4))
    result = g.step(inp)
    assert result.counts["fallbacks"] == 0
    plan = g.plan.reshape(-1)
    assert np.all(np.abs(plan) <= limit + 1e-6)
    np.testing.assert_allclose(result.torques, plan[:4], rtol=0, atol=1e-6)
    crit = Criterion(inp, np.zeros(4), penalty=1e-6)
    best = crit.cost(plan)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        other = np.clip(plan + rng.normal(0.0, scale, plan.size), -limit, limit)
        assert crit.cost(other) >= best * (1 - 1e-9)


# -- lambda -----------------------------------------------------------------------------------------
def test_lambda_to_zero_approaches_the_minimum_norm_exact_tracking_plan():
    inp = _input([0.02, -0.01, 0.05], [0.03, 0.02, -0.1], [0.025, -0.012, 0.08], ramp=0.1)
    target = Criterion(inp, np.zeros(4), feedforward=False).min_norm_exact()
    distances = []
    for penalty in [1e-3, 1e-5, 1e-7, 1e-9, 1e-11, 0.0]:
        g = gpc(penalty=penalty, feedforward=False, constrained=False)
        g.reset(inp, np.zeros(4))
        distances.append(np.linalg.norm(g.step(inp).torques - target[:4]))
    assert all(b < a for a, b in zip(distances, distances[1:]))
    assert distances[0] > 0.1                  # a large penalty is far from it ...
    assert distances[-1] < 1e-8                # ... and lambda = 0 is the minimum-norm plan itself


def test_a_larger_lambda_gives_a_smaller_planned_effort():
    inp = _input([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.01, -0.005, 0.05], ramp=0.1)
    efforts = []
    for penalty in [0.0, 1e-9, 1e-7, 1e-5, 1e-3, 1e-1, 10.0]:
        g = gpc(penalty=penalty, feedforward=False, constrained=False)
        g.reset(inp, np.zeros(4))
        g.step(inp)
        efforts.append(np.linalg.norm(g.plan))
    assert all(b < a for a, b in zip(efforts, efforts[1:]))
    assert efforts[-1] < 0.1 * efforts[0]


@pytest.mark.parametrize("constrained", [False, True])
def test_zero_penalty_gives_the_finite_min_norm_plan(constrained):
    g = gpc(penalty=0.0, constrained=constrained)
    inp = _input([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.002, 0.001, 0.01], ramp=0.1)
    g.reset(inp, np.zeros(4))
    result = g.step(inp)
    assert result.figures["solver"] == "min_norm"
    assert result.figures["rank"] == 3 * g.settings.horizon
    assert np.all(np.isfinite(g.plan)) and np.all(np.abs(result.torques) <= LIMIT)
    if not result.counts["qp_solves"]:
        crit = Criterion(inp, np.zeros(4))
        # the plan reaches the previewed reference exactly, with the smallest torques
        np.testing.assert_allclose(crit.G @ g.plan.reshape(-1) + crit.f, crit.w, rtol=0, atol=1e-10)
        np.testing.assert_allclose(g.plan.reshape(-1), crit.min_norm_exact(), rtol=0, atol=1e-8)


def test_relative_and_paper_units_give_the_same_law():
    inp = _input([0.0, 0.01, 0.0], [0.05, 0.0, 0.1], [0.002, 0.012, 0.02], ramp=0.1)
    rel = gpc(penalty=1e-6)
    rel.reset(inp, np.zeros(4))
    result = rel.step(inp)
    abs_ = gpc(penalty=result.figures["lambda"], paper_units=True)
    abs_.reset(inp, np.zeros(4))
    np.testing.assert_allclose(abs_.step(inp).torques, result.torques, rtol=1e-6, atol=1e-9)
    # sigma_max from the warm-started power iteration is the 2-norm of W G
    assert result.figures["sigma_max"] == pytest.approx(Criterion(inp, np.zeros(4)).sigma_max, rel=1e-6)


# -- limits ---------------------------------------------------------------------------------------
def test_constrained_plan_respects_the_limits_and_beats_clipping():
    g, inp, result = _far_step(penalty=1e-5)
    free = gpc(penalty=1e-5, constrained=False)
    free.reset(inp, np.zeros(4))
    free_result = free.step(inp)
    unconstrained = free.plan
    assert np.max(np.abs(unconstrained)) > 2 * LIMIT         # the limits bind hard
    assert free_result.counts["clipped_steps"] == 1 and free_result.fell_back
    assert result.counts["qp_solves"] == 1 and result.counts["fallbacks"] == 0 and not result.fell_back
    assert np.all(np.abs(g.plan) <= LIMIT + 1e-6)
    assert np.all(np.abs(result.torques) <= LIMIT) and result.saturated.any()
    assert result.figures["active_constraints"] > 0 and result.figures["qp_last_status"] == "solved"
    crit = Criterion(inp, np.zeros(4), penalty=1e-5)
    assert crit.cost(g.plan) < crit.cost(np.clip(unconstrained, -LIMIT, LIMIT))


def test_active_set_option_gives_the_osqp_plan():
    g_osqp, inp, r_osqp = _far_step(penalty=1e-5)
    g_as, _, r_as = _far_step(penalty=1e-5, qp_active_set=1.0)
    assert r_as.counts["qp_solves"] == 1 and r_as.counts["fallbacks"] == 0
    assert r_as.counts["qp_iterations"] < r_osqp.counts["qp_iterations"]
    assert np.all(np.abs(g_as.plan) <= LIMIT)
    crit = Criterion(inp, np.zeros(4), penalty=1e-5)
    assert crit.cost(g_as.plan) <= crit.cost(g_osqp.plan) * (1 + 1e-6)
    np.testing.assert_allclose(r_as.torques, r_osqp.torques, atol=1e-3)


def test_tighter_torque_limit_and_anti_backlash_signs_hold_over_the_plan():
    signs = np.array([1.0, -1.0, 1.0, -1.0])
    g, _, result = _far_step(penalty=1e-5, torque_limit=8.0, redundancy="antibacklash",
                             antibacklash_sign=signs.tolist(), antibacklash_min=0.5)
    assert result.counts["fallbacks"] == 0 and result.resolution == "antibacklash"
    assert np.all(np.abs(g.plan) <= 8.0 + 1e-6)
    assert np.all(g.plan * signs >= 0.5 - 1e-6)


def test_increment_limits_hold_from_the_last_command():
    g = gpc(penalty=1e-5, increment_limit=0.5)
    inp = _input([0, 0, 0], [0, 0, 0], [0.01, 0.0, 0.0], ramp=0.04)
    last = np.array([1.0, -1.0, 0.5, 0.0])
    g.reset(inp, last)
    result = g.step(inp)
    assert result.counts["qp_solves"] == 1 and result.counts["fallbacks"] == 0
    assert np.all(np.abs(result.torques - last) <= 0.5 + 1e-6)
    assert np.all(np.abs(np.diff(g.plan, axis=0)) <= 0.5 + 1e-6)


@pytest.mark.parametrize("penalty", [1e-4, 1e-6, 1e-8])
def test_qp_agrees_with_qr_and_the_minimiser_when_no_limit_is_active(penalty):
    inp = _input([0.01, 0.0, 0.05], [0.02, 0.0, 0.0], [0.0105, 0.0, 0.05], ramp=0.1)
    plans = []
    for qp in (False, True):
        g = gpc(penalty=penalty, always_solve_qp=qp)
        g.reset(inp, np.zeros(4))
        result = g.step(inp)
        plans.append(g.plan.reshape(-1))
        assert result.counts["qp_solves"] == int(qp) and result.counts["qp_skipped"] == int(not qp)
        assert result.counts["fallbacks"] == 0
    assert np.max(np.abs(plans[0])) < 0.5 * LIMIT
    np.testing.assert_allclose(plans[1], plans[0], atol=AGREEMENT_NM)
    np.testing.assert_allclose(plans[0], Criterion(inp, np.zeros(4), penalty=penalty).minimiser(), atol=1e-6)


def test_solver_failure_falls_back_to_the_saturated_plan_and_says_so():
    g, _, result = _far_step(penalty=1e-7, qp_max_iter=10, qp_polish=False)
    assert result.counts["qp_failures"] == 1 and result.counts["fallbacks"] == 1 and result.fell_back
    assert result.figures["fallback_reason"] == result.figures["qp_last_status"] != "solved"
    assert np.all(np.abs(g.plan) <= LIMIT) and np.all(np.abs(result.torques) <= LIMIT)


# -- the result ---------------------------------------------------------------------------------
def test_every_step_reports_every_count():
    g, _, result = _far_step()
    assert isinstance(result, StrategyResult) and result.resolution == "min_norm" and result.message == ""
    assert set(result.counts) == set(COUNTS)
    assert all(isinstance(v, int) and v >= 0 for v in result.counts.values())
    assert result.torques.shape == (4,) and result.saturated.dtype == bool
    np.testing.assert_array_equal(result.saturated, np.abs(result.torques) >= LIMIT * (1 - 1e-9))


# -- bad input ----------------------------------------------------------------------------------
def test_nan_state_holds_the_last_command():
    g = gpc()
    inp = _input([0, 0, 0], [0, 0, 0], [0.001, 0, 0])
    g.reset(inp, np.array([0.5, 0.1, -0.2, 0.3]))
    inp.pose = np.array([np.nan, 0.0, 0.0])
    result = g.step(inp)
    np.testing.assert_array_equal(result.torques, [0.5, 0.1, -0.2, 0.3])
    assert result.counts["bad_input"] == 1 and sum(result.counts.values()) == 1


@pytest.mark.parametrize("feedforward", [False, True])
def test_a_malformed_preview_holds_the_last_command(feedforward):
    g = gpc(feedforward=feedforward)
    inp = _input([0, 0, 0], [0, 0, 0], [0.001, 0, 0])
    g.reset(inp, np.array([0.5, 0.1, -0.2, 0.3]))
    inp.preview = lambda n, h: (np.zeros((n - 1, 3)), np.zeros((n - 1, 3)), np.zeros((n - 1, 3)))
    first = g.step(inp)
    np.testing.assert_array_equal(first.torques, [0.5, 0.1, -0.2, 0.3])
    inp.preview = lambda n, h: (np.full((n, 3), np.nan),) * 3
    second = g.step(inp)
    np.testing.assert_array_equal(second.torques, [0.5, 0.1, -0.2, 0.3])
    assert first.counts["bad_input"] + second.counts["bad_input"] + second.counts["feedforward_invalid"] >= 2


def test_reset_is_bumpless_when_asked():
    inp = _input([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.003, 0.0, 0.0], ramp=0.1)
    last = np.array([2.0, -1.0, 0.5, 1.0])
    free = gpc()
    free.reset(inp, last)
    u_free = free.step(inp).torques
    g = gpc(bumpless_time=0.01)
    g.reset(inp, last)
    np.testing.assert_allclose(g.step(inp).torques, last, atol=1e-12)       # continues from the last command
    u2 = g.step(inp).torques
    # the offset decays by exp(-Ts / 10 ms) per step towards the optimum
    assert np.linalg.norm(u2 - g.plan[0]) == pytest.approx(np.exp(-0.2) * np.linalg.norm(last - u_free), rel=0.05)
