"""Re-timing the rest of a trajectory for the drives left after a drive fault.

Checked against the old trajectory (same path, continuous at the switch), against finite
differences of its own knots (the clock's derivatives), and against an independent effort
check of the result on the drives in use.
"""
from __future__ import annotations

import numpy as np
import pytest

from crosshead_model import load_robot
from crosshead_planner.feasibility import torque_check
from crosshead_planner.retime import MIN_SCALE, new_time, retime, retime_after_fault, switch_knot
from crosshead_planner.scenarios import plan_scenario

MODEL = load_robot()
PERIOD = 0.002
FAST = plan_scenario("stadium_fast", model=MODEL).trajectory
SLOW = plan_scenario("stadium", model=MODEL).trajectory


def _without(drive):
    use = np.ones(4, dtype=bool)
    use[drive] = False
    return use


@pytest.mark.parametrize("drive", range(4))
def test_fast_rest_fits_the_three_drives_after_the_transition(drive):
    use = _without(drive)
    switch = switch_knot(FAST, 1.03)
    assert torque_check(MODEL, FAST, PERIOD, in_use=use).peak_fraction > 1.1     # the old timing does not fit
    res = retime(FAST, MODEL, use, switch, period=PERIOD, torque_fraction=0.8)
    assert not res.stopped and MIN_SCALE < res.time_scale < 0.95
    new = res.trajectory
    n = int(round(res.transition / new.knot_period))
    after = type(new)(new.start_time + n * new.knot_period, new.knot_period, new.positions[n:],
                      new.velocities[n:], new.accelerations[n:])
    assert torque_check(MODEL, after, PERIOD, in_use=use).peak_fraction <= 0.8 * (1 + 1e-3)
    # continuous at the switch: the old reference there, to rounding
    for a, b in zip(FAST.sample(switch), new.sample(switch)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    # the same path to its end, later
    np.testing.assert_allclose(new.positions[-1], FAST.positions[-1], atol=1e-12)
    assert new.end_time > FAST.end_time


def test_the_knots_rates_are_the_derivatives_of_its_positions():
    res = retime(FAST, MODEL, _without(1), switch_knot(FAST, 0.9), period=PERIOD, torque_fraction=0.8)
    new = res.trajectory
    h = new.knot_period

    def mismatch(traj):
        q, v, a = traj.positions, traj.velocities, traj.accelerations
        return (np.max(np.abs((q[2:] - q[:-2]) / (2 * h) - v[1:-1])),
                np.max(np.abs((v[2:] - v[:-2]) / (2 * h) - a[1:-1])))

    # central differences are off by h^2/6 times the next derivative, as on the old
    # trajectory's own knots (its jerk is large at its corners); slower, the new one is smoother
    new_v, new_a = mismatch(new)
    old_v, old_a = mismatch(FAST)
    assert new_v <= old_v and new_a <= old_a
    assert new_v < 1e-2 * np.max(np.abs(new.velocities)) and new_a < 0.2 * np.max(np.abs(new.accelerations))


def test_every_point_of_the_new_reference_is_on_the_old_path():
    res = retime(FAST, MODEL, _without(3), switch_knot(FAST, 1.2), period=PERIOD, torque_fraction=0.8)
    new = res.trajectory
    # the old reference at its knot times is where the new one is at new_time (the inverse of
    # its clock; between the new knots the interpolation is good to well below a micrometre)
    olds = FAST.start_time + FAST.knot_period * np.arange(FAST.num_knots)
    olds = olds[olds >= res.switch_time]
    times = np.array([new_time(t, res.switch_time, res.time_scale, res.transition) for t in olds])
    np.testing.assert_allclose(new.sample_many(times)[0], FAST.sample_many(olds)[0], atol=5e-7)


def test_no_slowing_when_the_drives_left_suffice():
    switch = switch_knot(SLOW, 1.5)
    res = retime(SLOW, MODEL, _without(0), switch, period=PERIOD, torque_fraction=0.8)
    assert res.time_scale == 1.0 and not res.stopped
    k = int(round((switch - SLOW.start_time) / SLOW.knot_period))
    np.testing.assert_allclose(res.trajectory.positions, SLOW.positions[k:], atol=1e-12)
    np.testing.assert_allclose(res.trajectory.velocities, SLOW.velocities[k:], atol=1e-12)


def test_nothing_fits_stops_on_the_path():
    res = retime(FAST, MODEL, _without(2), switch_knot(FAST, 1.0), period=PERIOD, torque_fraction=1e-4)
    assert res.stopped and res.time_scale == 0.0
    new = res.trajectory
    assert np.max(np.abs(new.velocities[-1])) < 1e-12 and np.max(np.abs(new.accelerations[-1])) < 1e-9
    # it stops where the old reference was half a transition after the switch
    np.testing.assert_allclose(new.positions[-1], FAST.sample(res.switch_time + 0.5 * res.transition)[0],
                               atol=1e-9)


def test_after_the_end_nothing_is_retimed_and_bad_input_is_refused():
    assert retime_after_fault(FAST, MODEL, _without(0), FAST.end_time + 0.1, period=PERIOD) is None
    with pytest.raises(ValueError, match="cannot carry"):
        retime(FAST, MODEL, np.array([True, False, False, True]), switch_knot(FAST, 1.0), period=PERIOD,
               torque_fraction=0.8)
    with pytest.raises(ValueError, match="not a knot"):
        retime(FAST, MODEL, _without(0), 1.0001, period=PERIOD, torque_fraction=0.8)
