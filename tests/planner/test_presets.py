"""Every preset: limits, consistency of positions/velocities/accelerations, joins, stops.

The checks use the knots the controller receives, the quintic Hermite reference it
interpolates from them, and the exact time law; limits get a small relative tolerance.
"""
import dataclasses

import numpy as np
import pytest
from dae_torques import dae_torques

from crosshead_model.dynamics import inverse_dynamics_batch
from crosshead_model.geometry import load_robot
from crosshead_planner.errors import PlanningError
from crosshead_planner.planner import PlannerSettings, plan_path
from crosshead_planner.scenarios import get_scenario, scenario_names

TOL = 1e-6          # relative tolerance on limits at the knots (rounding only)
TORQUE_RTOL = 1e-9  # planner's torque figures against the DAE's (see _independent_peak)
PERIOD = 0.002


@pytest.fixture(scope="module")
def model():
    return load_robot()


_cache = {}
MOVING = [name for name in scenario_names() if name != "hold"]


def planned(name, model, knot_period=PERIOD):
    key = (name, knot_period)
    if key not in _cache:
        sc = get_scenario(name)
        settings = PlannerSettings(period=PERIOD, knot_period=knot_period, torque_fraction=sc.torque_fraction)
        _cache[key] = (sc, plan_path(sc.path(), sc.limits, model, settings=settings, start_time=0.5,
                                     hold=sc.hold))
    return _cache[key]


def test_every_design_scenario_exists():
    for name in ("stadium", "stadium_fast", "calibration", "circle", "square", "figure_eight", "hold", "paper"):
        assert name in scenario_names()
    with pytest.raises(KeyError, match="expected one of stadium"):
        get_scenario("nope")


def test_stadium_matches_design(model):
    sc, res = planned("stadium", model)
    assert (sc.laps, sc.hold) == (2, 0.5)
    assert sc.limits.as_dict() == dict(v_max=0.4, a_max=4.0, j_max=100.0, omega_max=3.0, alpha_max=30.0)
    lap = 0.2 + np.pi * 0.1
    assert res.path.length == pytest.approx(np.hypot(0.05, 0.05) + 2 * lap, abs=1e-12)
    s = np.linspace(0.0, lap, 50)
    q, _, _ = res.path.evaluate(np.hypot(0.05, 0.05) + s)
    np.testing.assert_allclose(q[:, 2], 0.3 * np.sin(2 * np.pi * s / lap), atol=1e-12)
    # the lap touches the four extreme points of the stadium
    assert q[:, 0].max() == pytest.approx(0.1, abs=1e-3) and q[:, 0].min() == pytest.approx(-0.1, abs=1e-3)
    assert np.abs(q[:, 1]).max() == pytest.approx(0.05, abs=1e-12)
    # DESIGN: torques stay near 3 N m
    assert 1.0 < res.peak_torque.max() < 5.0


def _knot_kinematics(traj):
    v, a = traj.velocities, traj.accelerations
    speed = np.hypot(v[:, 0], v[:, 1])
    total = np.hypot(a[:, 0], a[:, 1])
    return speed, total, np.abs(v[:, 2]), np.abs(a[:, 2])


@pytest.mark.parametrize("name", scenario_names())
def test_limits_at_the_knots(name, model):
    sc, res = planned(name, model)
    lim = sc.limits.scaled(res.time_scale)
    speed, total, omega, alpha = _knot_kinematics(res.trajectory)
    assert speed.max() <= lim.v_max * (1 + TOL)
    assert total.max() <= lim.a_max * (1 + TOL)
    assert omega.max() <= lim.omega_max * (1 + TOL)
    assert alpha.max() <= lim.alpha_max * (1 + TOL)
    # jerk along the path: tangential acceleration a . v/|v| differenced between knots
    v, a = res.trajectory.velocities[:, :2], res.trajectory.accelerations[:, :2]
    moving = speed > 1e-9
    tangential = np.where(moving, np.einsum("ij,ij->i", a, v) / np.where(moving, speed, 1.0), 0.0)
    both = moving[1:] & moving[:-1]
    jerk = np.diff(tangential)[both] / res.trajectory.knot_period
    if name != "hold":
        assert jerk.size > 0
        assert np.abs(jerk).max() <= lim.j_max * (1 + 1e-3)
        # the law is not needlessly slow: some limit is reached
        assert max(speed.max() / lim.v_max, total.max() / lim.a_max, omega.max() / lim.omega_max,
                   alpha.max() / lim.alpha_max) > 0.95


@pytest.mark.parametrize("name", MOVING)
def test_limits_of_the_exact_law_between_knots(name, model):
    """The law sampled 20 times finer than the knots (jerk from the law itself)."""
    sc, res = planned(name, model)
    law = res.time_law
    lim = sc.limits.scaled(res.time_scale)
    t = np.arange(0.0, law.motion_end, PERIOD / 20)
    s, sd, sdd, sddd = law.evaluate(t)
    assert np.all(np.diff(s) >= -1e-12), "the path parameter never runs backwards"
    _, dq, ddq = res.path.evaluate(s)
    vel = dq * sd[:, None]
    acc = ddq * (sd * sd)[:, None] + dq * sdd[:, None]
    assert np.hypot(vel[:, 0], vel[:, 1]).max() <= lim.v_max * (1 + TOL)
    assert np.hypot(acc[:, 0], acc[:, 1]).max() <= lim.a_max * (1 + TOL)
    assert np.abs(vel[:, 2]).max() <= lim.omega_max * (1 + TOL)
    assert np.abs(acc[:, 2]).max() <= lim.alpha_max * (1 + TOL)
    assert np.abs(sddd).max() <= lim.j_max * (1 + TOL)
    # the law's derivatives are consistent with each other
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(s, dt)[1:-1], sd[1:-1], atol=lim.a_max * dt)
    np.testing.assert_allclose(np.gradient(sd, dt)[1:-1], sdd[1:-1], atol=lim.j_max * dt)


@pytest.mark.parametrize("name", scenario_names())
def test_knots_consistent_by_finite_differences(name, model):
    sc, res = planned(name, model)
    traj = res.trajectory
    h = traj.knot_period
    lim = sc.limits.scaled(res.time_scale)
    q, v, a = traj.positions, traj.velocities, traj.accelerations
    scale = max(lim.a_max, lim.alpha_max)
    # central differences of positions against velocities: smooth jerk costs j h^2 / 6, an
    # acceleration step (curvature step) inside the stencil at most a fraction of a_max h
    fd_v = (q[2:] - q[:-2]) / (2 * h)
    assert np.abs(fd_v - v[1:-1]).max() <= 0.15 * scale * h
    # second differences against accelerations: tiny almost everywhere; only the few knots
    # next to a curvature or psi'' step (or a jerk step) see more
    fd_a = (q[2:] - 2 * q[1:-1] + q[:-2]) / h ** 2
    err = np.abs(fd_a - a[1:-1]).max(axis=1) / scale
    assert np.percentile(err, 90) <= 1e-3
    assert np.mean(err > 1e-3) <= 0.06
    assert err.max() <= 0.25
    # positions are the integral of the velocities (Hermite-consistent quadrature)
    dq = q[1:] - q[:-1] - 0.5 * h * (v[1:] + v[:-1]) - h * h / 12.0 * (a[:-1] - a[1:])
    assert np.abs(dq).max() <= scale * h * h


@pytest.mark.parametrize("name", scenario_names())
@pytest.mark.parametrize("knot_factor", [1, 5])
def test_hermite_reference_follows_the_path(name, knot_factor, model):
    """The controller's interpolation between knots stays on the planned motion."""
    sc, res = planned(name, model, PERIOD * knot_factor)
    traj, law = res.trajectory, res.time_law
    t = np.arange(0.0, traj.duration, PERIOD / 10)
    qh, vh, ah = traj.sample_many(traj.start_time + t)
    s, sd, sdd, _ = law.evaluate(t)
    q, dq, _ = res.path.evaluate(s)
    h = traj.knot_period
    # position error of a C2 quintic across an acceleration step ~ step h^2 / 100
    assert np.abs(qh - q).max() <= 1e-7 + 0.02 * max(sc.limits.a_max, sc.limits.alpha_max) * h * h
    assert np.abs(vh - dq * sd[:, None]).max() <= 0.2 * max(sc.limits.a_max, sc.limits.alpha_max) * h
    # the interpolated velocity is the derivative of the interpolated position
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(qh, dt, axis=0)[1:-1], vh[1:-1], atol=5 * sc.limits.a_max * dt)
    # and the limits hold on the interpolation too (small overshoot across steps only)
    speed = np.hypot(vh[:, 0], vh[:, 1])
    assert speed.max() <= sc.limits.v_max * res.time_scale * 1.01


@pytest.mark.parametrize("name", scenario_names())
def test_continuous_at_segment_joins(name, model):
    sc, res = planned(name, model)
    law, path = res.time_law, res.path
    t = np.arange(0.0, law.motion_end, 1e-4)
    s, _, _, _ = law.evaluate(t)
    for join in path.joins:
        k = int(np.searchsorted(s, join.s))
        if k == 0 or k >= t.size:
            continue
        # bracket the crossing time finely, then compare the states just before and after
        lo, hi = t[k - 1], t[k]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if law.evaluate([mid])[0][0] < join.s:
                lo = mid
            else:
                hi = mid
        eps = 1e-9
        ss, sd, sdd, _ = law.evaluate([lo - eps, hi + eps])
        q, dq, ddq = path.evaluate(ss)
        pos = q
        vel = dq * sd[:, None]
        acc = ddq * (sd * sd)[:, None] + dq * sdd[:, None]
        assert np.abs(pos[1] - pos[0]).max() < 1e-6
        assert np.abs(vel[1] - vel[0]).max() < 1e-5
        if join.corner:
            assert sd.max() < 1e-6, f"{name}: the platform must stop at the corner of segment {join.index}"
        else:
            # the acceleration may only step by the centripetal (and psi'') change
            expected = abs(join.curvature_step) * sd[0] ** 2
            assert np.hypot(*(acc[1, :2] - acc[0, :2])) <= expected + 1e-4
            assert abs(acc[1, 2] - acc[0, 2]) <= sc.limits.alpha_max + 1e-6


def test_square_stops_at_each_corner(model):
    sc, res = planned("square", model)
    corners = [j for j in res.path.joins if j.corner]
    assert len(corners) == 4
    # every corner is a rest knot
    traj = res.trajectory
    rest_idx = np.round((res.rest_times - traj.start_time) / traj.knot_period).astype(int)
    rest_pos = traj.positions[rest_idx, :2]
    for c in corners:
        p = res.path.evaluate([c.s])[0][0, :2]
        assert np.min(np.hypot(*(rest_pos - p).T)) < 1e-9
        k = rest_idx[np.argmin(np.hypot(*(rest_pos - p).T))]
        assert np.all(traj.velocities[k] == 0.0) and np.all(traj.accelerations[k] == 0.0)


def test_calibration_legacy_covers_the_region(model):
    sc, res = planned("calibration_legacy", model)
    q = res.trajectory.positions
    assert np.abs(q[:, 0]).max() == pytest.approx(0.1, abs=1e-9)
    assert np.abs(q[:, 1]).max() == pytest.approx(0.1, abs=1e-9)
    assert np.abs(q[:, 2]).max() == pytest.approx(0.5, abs=1e-3)
    assert q[:, 0].min() < -0.099 and q[:, 1].min() < -0.099 and q[:, 2].min() < -0.49
    assert 10.0 <= res.duration <= 20.0
    assert res.margins.inverse_condition > 0.3


def test_calibration_goes_to_the_extremes_within_the_margins(model):
    """The designed tour reaches 0.95 of the soft limits in x, y and psi together, further
    than the legacy motion, and stays clear of singular poses."""
    sc, res = planned("calibration", model)
    q = res.trajectory.positions
    assert np.abs(q[:, :2]).max() == pytest.approx(0.114, abs=1e-9)
    assert np.abs(q[:, 2]).max() == pytest.approx(0.570, abs=1e-9)
    corner = (np.abs(q[:, 0]) > 0.11) & (np.abs(q[:, 1]) > 0.11) & (np.abs(q[:, 2]) > 0.55)
    assert corner.any()
    assert res.margins.inverse_condition > 0.2 and res.peak_torque_fraction < 0.3
    assert np.allclose(q[-1], 0.0) and np.all(res.trajectory.velocities[-1] == 0.0)


def test_laps_of_the_calibration_differ_and_the_first_is_the_scenario():
    """More laps go on to poses no earlier lap visited (so that repeated laps add
    information); the first lap of a longer run is the one-lap scenario itself."""
    sc = get_scenario("calibration")
    one, three = sc.path(1), sc.path(3)
    per_lap = len(one.segments)
    assert len(three.segments) == 3 * per_lap
    assert repr(three.segments[:per_lap]) == repr(one.segments)
    stops = three.evaluate(np.cumsum([seg.length for seg in three.segments]) - 1e-12)[0]
    laps = [stops[k * per_lap:(k + 1) * per_lap] for k in range(3)]
    for a in range(3):
        for b in range(a + 1, 3):
            # no stop of a later lap is a stop of an earlier one (home excepted)
            dist = np.abs(laps[b][:, None, :] - laps[a][None, :, :]).max(axis=2).min(axis=1)
            assert np.mean(dist < 1e-6) < 0.05
    assert np.allclose(three.end, 0.0)


def test_hold_holds(model):
    sc, res = planned("hold", model)
    traj = res.trajectory
    assert traj.duration == pytest.approx(2.0)
    assert np.all(traj.positions == 0.0) and np.all(traj.velocities == 0.0)


# -- torque-driven time scaling -------------------------------------------------------------------
# The planner's torque figure (feasibility.torque_check: the compiled independent-coordinate
# inverse dynamics) is checked against the body-coordinate DAE (dae_torques.py), another
# formulation of the same robot that shares none of the mass matrix, velocity terms, input map
# or redundancy resolution with it. Both see the same states: the planner samples the reference
# at every control period, and with knots at that period (PERIOD here) the samples are the knots,
# all of them, so the DAE's peak is over the planner's own samples.
def _independent_torques(model, res):
    """DAE torques (N, 4) [N m] at every knot of a plan."""
    traj = res.trajectory
    assert traj.knot_period == PERIOD            # the planner's samples are exactly these knots
    u, residual = dae_torques(model, traj.positions, traj.velocities, traj.accelerations)
    assert residual < 1e-12                      # the bodies fit together: the shared IK is right
    assert np.all(np.isfinite(u))
    return u


_dae = {}


def _preset_torques(name, model):
    """:func:`_independent_torques` of a preset planned at PERIOD (computed once per module)."""
    if name not in _dae:
        _dae[name] = _independent_torques(model, planned(name, model)[1])
    return _dae[name]


def _independent_peak(model, res, torques=None):
    """The DAE's peak fraction of a plan, after checking the planner's figures against it.

    Two exact formulations at the same states differ only by the rounding of their linear
    solves (below 1e-13 N m on these plans); no sampling and no finite differences enter. So
    TORQUE_RTOL (1e-9) is loose for rounding, yet a million times below the modelling errors
    :func:`test_the_dae_check_sees_a_wrong_torque_figure` tries (0.4 % to 0.7 % of the peak).
    """
    u = _independent_torques(model, res) if torques is None else torques
    peak = np.abs(u).max(axis=0)
    fraction = float((peak / model.drives.torque_limit).max())
    np.testing.assert_allclose(res.peak_torque, peak, rtol=TORQUE_RTOL)
    assert res.peak_torque_fraction == pytest.approx(fraction, rel=TORQUE_RTOL)
    return fraction


def _preset_peak(name, model):
    return _independent_peak(model, planned(name, model)[1], _preset_torques(name, model))


def test_documented_torque_figures(model):
    """The figures README and docs/planner.md quote, to their last digit: the peaks from the
    DAE, the slow-down and duration from the plan."""
    fast = planned("stadium_fast", model)[1]
    assert round(100 * _preset_peak("stadium", model), 1) == 12.3
    assert not planned("stadium", model)[1].time_scaled
    assert round(100 * _preset_peak("stadium_fast", model), 1) == 98.4
    assert round(float(np.abs(_preset_torques("stadium_fast", model)).max()), 2) == 14.76
    assert round(1.0 / fast.time_scale, 3) == 1.209 and round(fast.duration, 2) == 1.72


def test_stadium_fast_preset_is_slowed_to_the_drive_limit(model):
    sc, res = planned("stadium_fast", model)
    assert sc.torque_fraction == 1.0
    assert sc.limits.as_dict() == dict(v_max=1.2, a_max=50.0, j_max=5000.0, omega_max=10.0, alpha_max=200.0)
    peak = _preset_peak("stadium_fast", model)
    assert res.time_scaled and res.time_scale < 1.0 and "time-scaled" in res.summary()
    assert 0.97 <= peak <= 1.0                      # the scaled law touches the drive limit
    # the fast stadium asks much more than the stadium
    assert peak > 4 * _preset_peak("stadium", model)


def _wrong_torques(error, model, q, qd, qdd):
    """Inverse dynamics with one deliberate error, (N, 4) [N m]."""
    if error == "platform 1 % heavier":
        inertia = dataclasses.replace(model.inertia, platform_mass=1.01 * model.inertia.platform_mass)
        return inverse_dynamics_batch(dataclasses.replace(model, inertia=inertia), q, qd, qdd)
    if error == "friction left out":
        return inverse_dynamics_batch(model, q, qd, qdd, with_friction=False)
    # Coriolis and centripetal forces dropped, friction kept at the true drive rates (the
    # torques are affine in q_ddot: their difference with and without friction is friction)
    rest = np.zeros_like(qdd)
    friction = inverse_dynamics_batch(model, q, qd, rest) - inverse_dynamics_batch(model, q, qd, rest,
                                                                                  with_friction=False)
    return inverse_dynamics_batch(model, q, np.zeros_like(qd), qdd, with_friction=False) + friction


@pytest.mark.parametrize("error", ["platform 1 % heavier", "friction left out", "velocity terms left out"])
def test_the_dae_check_sees_a_wrong_torque_figure(error, model):
    """Peaks from a subtly wrong dynamics, at the same knots, miss the DAE's by a million
    times the tolerance of :func:`_independent_peak`."""
    traj = planned("stadium_fast", model)[1].trajectory
    wrong = np.abs(_wrong_torques(error, model, traj.positions, traj.velocities, traj.accelerations)).max(axis=0)
    peak = np.abs(_preset_torques("stadium_fast", model)).max(axis=0)
    assert np.abs(wrong - peak).max() > 1e6 * TORQUE_RTOL * peak.max()


@pytest.mark.parametrize("fraction", [0.6, 0.3])
def test_stadium_fast_is_slowed_until_the_torques_fit(fraction, model):
    sc = get_scenario("stadium_fast")
    full = planned("stadium_fast", model)[1]
    assert full.peak_torque_fraction > fraction       # at the limits the torque is short
    settings = PlannerSettings(period=PERIOD, knot_period=PERIOD, torque_fraction=fraction)
    res = plan_path(sc.path(), sc.limits, model, settings=settings, start_time=0.5, hold=sc.hold)
    assert res.time_scaled and 0.0 < res.time_scale < 1.0
    assert res.duration > full.duration
    assert "time-scaled" in res.summary()
    peak = _independent_peak(model, res)
    assert peak <= fraction * (1 + 1e-9)
    assert peak >= settings.touch * fraction           # touches the limit, does not crawl
    # the scaled law is the same law, slower: the limits scale with it
    speed, total, _, _ = _knot_kinematics(res.trajectory)
    assert speed.max() <= sc.limits.v_max * res.time_scale * (1 + TOL)
    assert total.max() <= sc.limits.a_max * res.time_scale ** 2 * (1 + TOL)


def test_fixed_duration_refused_when_the_torques_do_not_fit(model):
    sc = get_scenario("stadium_fast")
    settings = PlannerSettings(period=PERIOD, torque_fraction=0.5)
    # the fastest the limits allow: plan with drives that have torque to spare
    strong = dataclasses.replace(model, drives=dataclasses.replace(model.drives, torque_limit=np.full(4, 1e6)))
    fastest = plan_path(sc.path(), sc.limits, strong, settings=PlannerSettings(period=PERIOD), hold=0.5)
    assert not fastest.time_scaled
    with pytest.raises(PlanningError, match="the limits need at least"):
        plan_path(sc.path(), sc.limits, model, settings=settings, hold=0.5, duration=fastest.duration - 0.2)
    with pytest.raises(PlanningError, match="nominal torques reach .* more than the allowed 50%"):
        plan_path(sc.path(), sc.limits, model, settings=settings, hold=0.5, duration=fastest.duration + 0.01)
    res = plan_path(sc.path(), sc.limits, model, settings=PlannerSettings(period=PERIOD), hold=0.5, duration=4.0)
    assert res.duration == pytest.approx(4.0, abs=PERIOD)
    assert res.time_scaled and res.peak_torque_fraction <= 0.8


def test_plan_scenario_is_what_the_node_plans(model):
    from crosshead_planner.scenarios import plan_scenario

    res = plan_scenario("stadium", period=0.01, start_time=0.2)
    assert res.trajectory.knot_period == 0.01 and res.trajectory.start_time == 0.2
    sc = get_scenario("stadium")
    again = plan_path(sc.path(), sc.limits, model, settings=PlannerSettings(period=0.01, knot_period=0.01),
                      start_time=0.2, hold=sc.hold)
    np.testing.assert_array_equal(res.trajectory.positions, again.trajectory.positions)
    assert plan_scenario("circle", laps=1).duration < plan_scenario("circle").duration
