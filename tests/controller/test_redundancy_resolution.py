"""Redundancy resolution: the 1-D null-space solvers against the general LP formulations."""
import numpy as np
import pytest

from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import jacobian
from crosshead_model.redundancy import min_norm_torques, null_space_direction
from crosshead_model.redundancy_resolution import (
    antibacklash_for_all_forces_lp,
    antibacklash_interval,
    antibacklash_lp,
    antibacklash_margin,
    check_sign_pattern,
    min_peak_lp,
    oriented_null_direction,
    resolve,
)

RNG = np.random.default_rng(4)
GEOMETRY = load_robot().geometry
POSES = [(0.0, 0.0, 0.0), (0.05, -0.03, 0.2), (-0.1, 0.08, -0.4), (0.09, 0.1, 0.5)]
SIGN = np.array([1.0, -1.0, 1.0, -1.0])


@pytest.fixture(params=POSES)
def jac(request):
    return jacobian(GEOMETRY, request.param)


def test_null_direction_is_the_null_space_of_jt(jac):
    n = oriented_null_direction(jac)
    np.testing.assert_allclose(jac.T @ n, 0.0, atol=1e-12)
    assert np.isclose(np.linalg.norm(n), 1.0)
    assert abs(n @ null_space_direction(jac)) == pytest.approx(1.0)
    assert oriented_null_direction(jac, SIGN) @ SIGN > 0
    assert oriented_null_direction(jac, -SIGN) @ SIGN < 0


@pytest.mark.parametrize("method", ["min_norm", "antibacklash", "min_peak", "preload"])
def test_every_method_makes_the_requested_force(jac, method):
    force = RNG.normal(size=3) * np.array([10.0, 10.0, 0.5])
    offset = RNG.normal(size=4) * 0.1
    res = resolve(jac, force, method=method, offset=offset, sign=SIGN, min_magnitude=0.3, preload=1.5)
    np.testing.assert_allclose(jac.T @ (res.torques - offset), force, atol=1e-9)


def test_min_norm_is_the_smallest_solution(jac):
    force = np.array([5.0, -3.0, 0.2])
    res = resolve(jac, force)
    np.testing.assert_allclose(res.torques, min_norm_torques(jac, force), atol=1e-12)
    n = res.direction
    for t in (-0.5, 0.1, 0.7):
        assert np.linalg.norm(res.torques + t * n) > np.linalg.norm(res.torques)


def test_min_peak_agrees_with_the_lp(jac):
    for _ in range(5):
        force = RNG.normal(size=3) * np.array([20.0, 20.0, 1.0])
        offset = RNG.normal(size=4) * 0.2
        res = resolve(jac, force, method="min_peak", offset=offset)
        lp = min_peak_lp(jac, force, offset=offset)
        assert lp.feasible
        assert np.max(np.abs(res.torques)) == pytest.approx(lp.value, abs=1e-7)


def test_antibacklash_agrees_with_the_lp(jac):
    n = oriented_null_direction(jac, SIGN)
    for _ in range(5):
        force = RNG.normal(size=3) * np.array([5.0, 5.0, 0.3])
        res = resolve(jac, force, method="antibacklash", sign=SIGN, min_magnitude=0.4, limit=15.0)
        lp = antibacklash_lp(jac, force, SIGN, min_magnitude=0.4, limit=15.0)
        assert res.feasible == lp.feasible
        if res.feasible:
            assert np.min(SIGN * res.torques) >= 0.4 - 1e-9
            assert np.max(np.abs(res.torques)) <= 15.0 + 1e-9
            # both lie on the same segment of the null line; sum S u is the LP's optimum
            assert SIGN @ res.torques >= lp.value - 1e-7
        else:
            assert "sign pattern" in res.message and res.margin < 0
        lo, hi = antibacklash_interval(jac, force, SIGN, min_magnitude=0.4, limit=15.0)
        assert (lo <= hi) == res.feasible
        assert np.all(np.isfinite([lo, hi])) or np.all(SIGN * n > 0)


def test_antibacklash_is_infeasible_outside_its_region():
    """At home n = (1, -1, 1, -1)/2: the pattern (1, -1, 1, 1) admits no solution for a force
    that needs drive 4 negative, and the result says so (best effort, not feasible)."""
    jac = jacobian(GEOMETRY, (0.0, 0.0, 0.0))
    sign = np.array([1.0, -1.0, 1.0, 1.0])
    assert antibacklash_margin(jac, sign) < 0
    assert not antibacklash_for_all_forces_lp(jac, sign).feasible
    infeasible = 0
    for _ in range(20):
        force = RNG.normal(size=3) * 10.0
        res = resolve(jac, force, method="antibacklash", sign=sign, min_magnitude=0.5)
        lp = antibacklash_lp(jac, force, sign, min_magnitude=0.5)
        assert res.feasible == lp.feasible
        infeasible += not res.feasible
    assert infeasible > 0


def test_for_all_forces_lp_matches_the_null_space_sign_test():
    """Paper 001 eq. 10 (J_S^T xi = 0, xi > 0 solvable by LP) holds exactly where the null
    direction has the pattern's signs, over a grid of poses and several patterns."""
    patterns = [SIGN, np.array([1.0, -1.0, 1.0, 1.0]), np.array([1.0, 1.0, -1.0, -1.0])]
    for x in np.linspace(-0.12, 0.12, 5):
        for y in np.linspace(-0.12, 0.12, 5):
            for psi in (-0.4, 0.0, 0.4):
                jac = jacobian(GEOMETRY, (x, y, psi))
                for s in patterns:
                    margin = antibacklash_margin(jac, s)
                    if abs(margin) < 1e-6:
                        continue
                    assert antibacklash_for_all_forces_lp(jac, s).feasible == (margin > 0)


def test_preload_sets_the_internal_torque(jac):
    force = np.array([3.0, 1.0, -0.1])
    offset = np.array([0.05, -0.02, 0.03, 0.01])
    res = resolve(jac, force, method="preload", offset=offset, sign=SIGN, preload=2.5)
    assert res.direction @ res.torques == pytest.approx(2.5)


def test_limit_is_kept_through_the_null_space_when_possible():
    jac = jacobian(GEOMETRY, (0.0, 0.0, 0.0))
    force = np.array([20.0, 0.0, 0.0])
    free = resolve(jac, force, method="preload", sign=SIGN, preload=30.0)
    limited = resolve(jac, force, method="preload", sign=SIGN, preload=30.0, limit=15.0)
    assert np.max(np.abs(free.torques)) > 15.0
    assert limited.feasible and np.max(np.abs(limited.torques)) <= 15.0 + 1e-9
    np.testing.assert_allclose(jac.T @ limited.torques, force, atol=1e-9)
    too_much = resolve(jac, np.array([500.0, 0.0, 0.0]), limit=15.0)
    assert not too_much.feasible and "drive limit" in too_much.message


@pytest.mark.parametrize("bad,match", [([1, -1, 1], "4 entries"), ([1, 0, 1, -1], r"\+1 or -1")])
def test_bad_sign_patterns_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        check_sign_pattern(bad)


def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(ValueError, match="min_norm, antibacklash, min_peak, preload"):
        resolve(jacobian(GEOMETRY, (0.0, 0.0, 0.0)), np.zeros(3), method="fastest")


def test_antibacklash_needs_a_pattern():
    with pytest.raises(ValueError, match="sign pattern"):
        resolve(jacobian(GEOMETRY, (0.0, 0.0, 0.0)), np.zeros(3), method="antibacklash")


@pytest.mark.parametrize("method", ["min_norm", "antibacklash", "min_peak", "preload"])
def test_compiled_path_equals_the_numpy_path(jac, method, monkeypatch):
    import crosshead_model.redundancy_resolution as rr
    cases = [(RNG.normal(size=3) * np.array([20.0, 20.0, 1.0]), RNG.normal(size=4) * 0.2) for _ in range(6)]
    cases.append((np.array([400.0, 0.0, 0.0]), np.zeros(4)))        # beyond the limit
    kwargs = dict(method=method, limit=15.0, sign=SIGN, min_magnitude=0.4, preload=1.2)
    fast = [rr.resolve(jac, f, offset=o, **kwargs) for f, o in cases]
    resolver = rr.Resolver(method, limit=15.0, sign=SIGN, min_magnitude=0.4, preload=1.2)
    held = [resolver(jac, f, o) for f, o in cases]
    monkeypatch.setattr(rr, "_compiled", False)
    slow = [rr.resolve(jac, f, offset=o, **kwargs) for f, o in cases]
    for a, b, c in zip(fast, slow, held):
        np.testing.assert_allclose(a.torques, b.torques, atol=1e-9)
        np.testing.assert_allclose(c.torques, b.torques, atol=1e-9)
        assert a.feasible == b.feasible == c.feasible and a.message == b.message
        np.testing.assert_allclose(a.direction, b.direction, atol=1e-12)
