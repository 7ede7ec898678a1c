"""The GPC's least-squares and QP solvers against independent solutions.

- QR of the stacked problem against numpy's SVD least squares on the same stacked matrix
  and against the closed form (G^T G + lambda I)^-1 G^T c in a well-conditioned case;
- the minimum-norm solve at lambda = 0 against the pseudo-inverse, and the Tikhonov
  solutions tending to it as lambda -> 0 (no blow-up in between);
- the OSQP solve in z = R u against scipy's bounded least squares (BVLS) on R u ~ c, its
  constraint satisfaction, the increment rows, and the one-time setup.
"""
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from crosshead_controller.gpc_model import PredictionModel, fill_stacked
from crosshead_controller.gpc_qp import BoxActiveSet, TriangularQP, solve_min_norm, solve_qr, triangular_factor
from crosshead_model.geometry import load_robot

MODEL = load_robot()


def _prediction(horizon=6, step=0.01):
    pm = PredictionModel(MODEL.packed, horizon, step, "frozen")
    pm.update(np.array([0.01, 0.02, -0.1]), np.array([0.1, 0.0, 0.2]), np.zeros(4))
    return pm


def _stacked(g, c, lam, rho=0.0, u_prev=np.zeros(4)):
    m3, n = g.shape
    rows = m3 + n + (n if rho > 0 else 0)
    a = np.zeros((rows, n + 1), order="F")
    fill_stacked(g, c, lam, rho, np.zeros(n), False, u_prev, a)
    return a


def test_qr_solution_matches_svd_least_squares_and_closed_form():
    pm = _prediction()
    g = pm.G
    n = g.shape[1]
    rng = np.random.default_rng(0)
    c = rng.normal(size=g.shape[0]) * 1e-3
    sigma = np.linalg.norm(g, 2)
    lam = 1e-3 * sigma ** 2          # well conditioned: the closed form is accurate here
    a = _stacked(g, c, lam)
    ref_ls = np.linalg.lstsq(a[:, :n], a[:, n], rcond=None)[0]
    ref_closed = np.linalg.solve(g.T @ g + lam * np.eye(n), g.T @ c)
    u, qr, info = solve_qr(a, n)
    assert info == 0
    np.testing.assert_allclose(u, ref_ls, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref_ls)))
    np.testing.assert_allclose(u, ref_closed, rtol=1e-7, atol=1e-7 * np.max(np.abs(ref_closed)))
    r, cc = triangular_factor(qr, n)
    assert np.all(np.tril(r, -1) == 0.0)
    np.testing.assert_allclose(r.T @ r, g.T @ g + lam * np.eye(n), rtol=1e-9, atol=1e-12 * sigma ** 2)


def test_increment_rows_penalise_differences():
    pm = _prediction(horizon=4)
    g = pm.G
    n = g.shape[1]
    c = np.full(g.shape[0], 1e-3)
    sigma = np.linalg.norm(g, 2)
    u_prev = np.array([1.0, -1.0, 2.0, 0.5])
    lam, rho = 1e-4 * sigma ** 2, 1e-2 * sigma ** 2
    a = _stacked(g, c, lam, rho, u_prev)
    u, _, _ = solve_qr(a, n)
    d = np.eye(n) - np.eye(n, k=-4)
    e = np.zeros(n)
    e[:4] = u_prev
    ref = np.linalg.solve(g.T @ g + lam * np.eye(n) + rho * d.T @ d, g.T @ c + rho * d.T @ e)
    np.testing.assert_allclose(u, ref, rtol=1e-6, atol=1e-6 * np.max(np.abs(ref)))


def test_min_norm_at_zero_penalty_is_the_pseudo_inverse_and_fits_exactly():
    pm = _prediction()
    g = pm.G
    rng = np.random.default_rng(1)
    c = rng.normal(size=g.shape[0]) * 1e-4
    u, rank = solve_min_norm(g, c, 1e-10)
    assert rank == g.shape[0]                  # rank 3N of 4N columns
    np.testing.assert_allclose(u, np.linalg.pinv(g, rcond=1e-10) @ c, rtol=1e-6,
                               atol=1e-8 * np.max(np.abs(u)))
    np.testing.assert_allclose(g @ u, c, atol=1e-10 * np.max(np.abs(c)) + 1e-16)


def test_tikhonov_solutions_tend_to_the_min_norm_one():
    pm = _prediction()
    g = pm.G
    n = g.shape[1]
    c = np.linspace(-1e-4, 1e-4, g.shape[0])
    u0, _ = solve_min_norm(g, c, 1e-10)
    sigma = np.linalg.norm(g, 2)
    gaps = []
    for rel in (1e-4, 1e-7, 1e-10, 1e-13):
        u, _, info = solve_qr(_stacked(g, c, rel * sigma ** 2), n)
        assert info == 0 and np.all(np.isfinite(u))
        assert np.linalg.norm(u) <= np.linalg.norm(u0) * (1 + 1e-6)    # never larger than min-norm
        gaps.append(np.linalg.norm(u - u0) / np.linalg.norm(u0))
    assert gaps[-1] < 1e-4
    assert all(b <= a * 1.0001 for a, b in zip(gaps, gaps[1:]))


def _bounded_problem(seed, lam_rel=1e-4, limit=None):
    pm = _prediction(horizon=5)
    g = pm.G
    n = g.shape[1]
    rng = np.random.default_rng(seed)
    sigma = np.linalg.norm(g, 2)
    c = rng.normal(size=g.shape[0]) * 2e-3
    a = _stacked(g, c, lam_rel * sigma ** 2)
    u, qr, _ = solve_qr(a, n)
    r, cc = triangular_factor(qr, n)
    if limit is None:
        limit = 0.5 * np.max(np.abs(u))
    lo, hi = np.full(n, -limit), np.full(n, limit)
    return u, r, cc, lo, hi


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qp_matches_bounded_least_squares(seed):
    u_free, r, c, lo, hi = _bounded_problem(seed)
    n = r.shape[0]
    qp = TriangularQP(n, increments=False, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000)
    res = qp.solve(r, c, lo, hi, None)
    assert res.ok, res.status
    ref = lsq_linear(r, c, bounds=(lo, hi), method="bvls", tol=1e-14).x
    cost = lambda v: float(np.sum((r @ v - c) ** 2))
    assert np.all(res.u >= lo - 1e-6) and np.all(res.u <= hi + 1e-6)
    assert cost(res.u) <= cost(ref) * (1 + 1e-6) + 1e-18
    np.testing.assert_allclose(res.u, ref, atol=1e-4 * hi[0])
    # the limits bind: the answer is not the clipped unconstrained one, and it is better
    clipped = np.clip(u_free, lo, hi)
    assert cost(res.u) < cost(clipped)


def test_qp_is_set_up_once_and_tracks_new_numbers():
    n = 20
    qp = TriangularQP(n, increments=True, eps_abs=1e-8, eps_rel=1e-8, max_iter=20000)
    guess = None
    for seed in range(4):
        u_free, r, c, lo, hi = _bounded_problem(seed)
        inc = 0.3 * hi[0]
        lo2 = np.concatenate([lo, np.full(n, -inc)])
        hi2 = np.concatenate([hi, np.full(n, inc)])
        res = qp.solve(r, c, lo2, hi2, guess)
        assert res.ok, res.status
        du = np.concatenate([res.u[:4], res.u[4:] - res.u[:-4]])
        assert np.all(np.abs(res.u) <= hi[0] + 1e-6)
        assert np.all(np.abs(du) <= inc + 1e-6)
        guess = res.u
    assert qp.setups == 1


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("lam_rel", [1e-4, 1e-8])
def test_active_set_matches_the_osqp_solution(seed, lam_rel):
    u_free, r, c, lo, hi = _bounded_problem(seed, lam_rel=lam_rel)
    n = r.shape[0]
    exact = BoxActiveSet(n).solve(r, c, lo, hi, None)
    assert exact.ok, exact.status
    qp = TriangularQP(n, increments=False, eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)
    ref = qp.solve(r, c, lo, hi, None)
    assert ref.ok, ref.status
    cost = lambda v: float(np.sum((r @ v - c) ** 2))
    assert np.all(exact.u >= lo) and np.all(exact.u <= hi)
    # the exact solve is at least as good as OSQP's, and they are the same point
    assert cost(exact.u) <= cost(ref.u) * (1 + 1e-9) + 1e-20
    np.testing.assert_allclose(exact.u, ref.u, atol=1e-5 * hi[0])
    # KKT: free torques have zero gradient, bound ones push outwards
    g = r.T @ (r @ exact.u - c)
    free = (exact.u > lo + 1e-9) & (exact.u < hi - 1e-9)
    assert np.max(np.abs(g[free])) <= 1e-9 * np.max(np.abs(r.T @ c))
    assert np.all(g[np.isclose(exact.u, lo)] >= -1e-9 * np.max(np.abs(r.T @ c)))
    assert np.all(g[np.isclose(exact.u, hi)] <= 1e-9 * np.max(np.abs(r.T @ c)))


def test_active_set_warm_start_needs_few_iterations():
    u_free, r, c, lo, hi = _bounded_problem(5)
    solver = BoxActiveSet(r.shape[0])
    cold = solver.solve(r, c, lo, hi, None)
    warm = solver.solve(r, c * (1 + 1e-3), lo, hi, cold.u)   # nearly the same problem, same active set
    assert cold.ok and warm.ok
    assert warm.iterations <= 2 < cold.iterations
