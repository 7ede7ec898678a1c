"""The controller's ROS-free input validation, property-based (hypothesis) and by example.

Messages are built with the real ROS message classes (plain Python objects). For every
input the properties are: nothing but the package's ``InputError`` is raised, every
well-formed message is accepted as it is, and what is accepted is finite (or NaN where NaN
means "no reading") and of the right shape. Parameter values: tests/controller/test_parameters.py.
"""
import math

import numpy as np
import pytest
from builtin_interfaces.msg import Duration, Time
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.messages import check_state_stamp, check_trajectory_timing
from crosshead_model.geometry import DRIVE_NAMES, load_robot
from crosshead_model.kinematics import drive_angles
from crosshead_model.trajectory import Trajectory
from crosshead_ros.conversions import (
    KNOT_LIMITS,
    MAX_DRIVE_ANGLE,
    MAX_DRIVE_RATE,
    MAX_KNOT_PERIOD,
    MAX_TRAJECTORY_POINTS,
    MIN_KNOT_PERIOD,
    drive_readings,
    stamp_seconds,
    trajectory_from_msg,
    trajectory_to_msg,
)
from crosshead_ros.errors import InputError

MODEL = load_robot()


def joint_state_arrays(msg):
    """What the controller node takes of a joint state: positions and rates in drive order."""
    positions, velocities, _ = drive_readings(msg)
    return positions, velocities
PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: every kind of number the robustness requirement names, and ordinary ones
NASTY = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 5e-324])
NUMBERS = st.one_of(NASTY, st.floats(allow_nan=True, allow_infinity=True),
                    st.floats(-10.0, 10.0, allow_nan=False))
INT32 = st.integers(-2**31, 2**31 - 1)
UINT32 = st.integers(0, 2**32 - 1)


# -- stamps ----------------------------------------------------------------------------------
@given(sec=INT32, nanosec=UINT32)
@PROPERTY
def test_stamps_are_refused_or_finite_and_not_negative(sec, nanosec):
    try:
        t = stamp_seconds(Time(sec=sec, nanosec=nanosec))
    except InputError as exc:
        assert "sec" in str(exc)
        assert sec < 0 or nanosec >= 10**9
    else:
        assert math.isfinite(t) and t >= 0.0
        assert t == pytest.approx(sec + nanosec * 1e-9)


def test_a_state_far_ahead_of_the_last_one_is_refused_with_the_limit():
    check_state_stamp(1e9, None, 1.0)                  # the first state sets the present
    check_state_stamp(10.5, 10.0, 1.0)
    with pytest.raises(InputError, match=r"1e\+09|more than max_state_gap = 1 s"):
        check_state_stamp(1e9, 10.0, 1.0)


# -- joint_states ------------------------------------------------------------------------------
#: mostly near-valid messages (so that both outcomes occur), with every kind of damage
NAMES = st.one_of(st.permutations(DRIVE_NAMES), st.permutations(DRIVE_NAMES),
                  st.lists(st.sampled_from(DRIVE_NAMES + ("drive_5", "x", "", "DRIVE_1")), max_size=6))
VALUE = st.one_of(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0), st.just(math.nan), NUMBERS)
FIELD = st.one_of(st.lists(VALUE, min_size=4, max_size=4), st.lists(VALUE, min_size=4, max_size=4),
                  st.lists(NUMBERS, max_size=6))


def _joint_state(names, position, velocity=(), effort=()):
    msg = JointState()
    msg.name = list(names)
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


@given(names=NAMES, position=FIELD, velocity=FIELD, effort=FIELD)
@PROPERTY
def test_joint_states_are_refused_or_give_four_readings_each_finite_or_missing(names, position, velocity, effort):
    msg = _joint_state(names, position, velocity, effort)
    try:
        pos, vel = joint_state_arrays(msg)
    except InputError:
        return
    assert pos.shape == (4,) and (vel is None or vel.shape == (4,))
    assert sorted(names) == sorted(DRIVE_NAMES)
    for arr, limit in ((pos, MAX_DRIVE_ANGLE), (vel, MAX_DRIVE_RATE)):
        if arr is not None:
            assert not np.isinf(arr).any()
            assert np.all(np.isnan(arr) | (np.abs(arr) <= limit))


READING = st.one_of(st.just(math.nan), st.floats(-50.0, 50.0))


@given(names=st.permutations(DRIVE_NAMES), position=st.lists(READING, min_size=4, max_size=4),
       velocity=st.one_of(st.just([]), st.lists(READING, min_size=4, max_size=4)),
       effort=st.one_of(st.just([]), st.lists(READING, min_size=4, max_size=4)))
@PROPERTY
def test_every_well_formed_joint_state_is_accepted_in_drive_order(names, position, velocity, effort):
    pos, vel = joint_state_arrays(_joint_state(names, position, velocity, effort))
    for i, name in enumerate(DRIVE_NAMES):
        k = names.index(name)
        np.testing.assert_array_equal(pos[i], position[k])         # NaN stays NaN: no reading
        if velocity:
            np.testing.assert_array_equal(vel[i], velocity[k])
    assert (vel is None) == (not velocity)


@pytest.mark.parametrize("msg, words", [
    (_joint_state(DRIVE_NAMES[:3], [0.0] * 3), "names must be drive_1, drive_2, drive_3, drive_4 once each"),
    (_joint_state(DRIVE_NAMES + ("drive_1",), [0.0] * 5), "once each"),
    (_joint_state(("drive_1", "drive_1", "drive_3", "drive_4"), [0.0] * 4), "once each"),
    (_joint_state(DRIVE_NAMES, [0.0] * 3), "position must have 4 entries, got 3"),
    (_joint_state(DRIVE_NAMES, [0.0] * 4, [0.0] * 2), "velocity must have empty or 4 entries, got 2"),
    (_joint_state(DRIVE_NAMES, [math.inf, 0.0, 0.0, 0.0]), "position must be NaN .no reading. or within"),
    (_joint_state(DRIVE_NAMES, [1e308, 0.0, 0.0, 0.0]), "position must be NaN"),
    (_joint_state(DRIVE_NAMES, [0.0] * 4, [0.0, -math.inf, 0.0, 0.0]), "velocity must be NaN"),
    (_joint_state(DRIVE_NAMES, [0.0] * 4, [], [1e308, 0.0, 0.0, 0.0]), "effort must be NaN"),
])
def test_malformed_joint_states_say_why(msg, words):
    with pytest.raises(InputError, match=words):
        joint_state_arrays(msg)


@given(names=st.permutations(DRIVE_NAMES), position=st.lists(READING, min_size=4, max_size=4),
       velocity=st.lists(READING, min_size=4, max_size=4))
@settings(max_examples=60, deadline=None)
def test_the_controller_answers_any_accepted_state_with_finite_torques(names, position, velocity):
    ctrl = Controller(MODEL, ControllerSettings(strategy="idc"))
    home = drive_angles(MODEL.geometry, (0.0, 0.0, 0.0))
    ctrl.step(0.0, home)
    pos, vel = joint_state_arrays(_joint_state(names, position, velocity))
    out = ctrl.step(0.002, pos, vel)
    assert np.all(np.isfinite(out.torques))
    assert np.all(np.abs(out.torques) <= MODEL.drives.torque_limit)
    assert ctrl.step(0.004, home).status == "ok"                      # and it goes on


# -- trajectories --------------------------------------------------------------------------------
def _point(positions, velocities, accelerations, sec, nanosec):
    return JointTrajectoryPoint(positions=[float(v) for v in positions], velocities=[float(v) for v in velocities],
                                accelerations=[float(v) for v in accelerations],
                                time_from_start=Duration(sec=sec, nanosec=nanosec))


ROW = st.one_of(st.lists(VALUE, min_size=3, max_size=3), st.lists(VALUE, min_size=3, max_size=3),
                st.lists(NUMBERS, max_size=4))


@st.composite
def trajectory_messages(draw):
    """Near-valid trajectories: evenly timed or not, rows of 3 or not, any numbers."""
    msg = JointTrajectory()
    msg.header.stamp = Time(sec=draw(st.one_of(st.integers(0, 100), INT32)),
                            nanosec=draw(st.one_of(st.integers(0, 10**9 - 1), UINT32)))
    msg.joint_names = draw(st.one_of(st.permutations(("x", "y", "psi")), st.permutations(("x", "y", "psi")),
                                     st.lists(st.sampled_from(("x", "y", "psi", "z", "")), max_size=4)))
    n = draw(st.integers(0, 5))
    if draw(st.booleans()):
        step = draw(st.one_of(st.sampled_from([2_000_000, 10_000_000, 10**9, 0, 1]), st.integers(0, 2**40)))
        first = draw(st.integers(0, 10**10))
        times = [divmod(first + k * step, 10**9) for k in range(n)]
        times = [(sec, nsec) if sec < 2**31 else (2**31 - 1, nsec) for sec, nsec in times]
    else:
        times = draw(st.lists(st.tuples(st.one_of(st.integers(0, 3), INT32),
                                        st.one_of(st.integers(0, 10**9), UINT32)), min_size=n, max_size=n))
    rows = ROW if draw(st.booleans()) else st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)
    msg.points = [_point(draw(rows), draw(rows), draw(rows), sec, nsec) for sec, nsec in times]
    return msg


@given(msg=trajectory_messages())
@PROPERTY
def test_trajectories_are_refused_or_finite_with_a_sane_knot_period(msg):
    try:
        traj = trajectory_from_msg(msg)
    except InputError:
        return
    n = len(msg.points)
    assert traj.positions.shape == traj.velocities.shape == traj.accelerations.shape == (n, 3)
    for field, arr in (("positions", traj.positions), ("velocities", traj.velocities),
                       ("accelerations", traj.accelerations)):
        assert np.all(np.abs(arr) <= KNOT_LIMITS[field])
    assert math.isfinite(traj.start_time) and traj.start_time >= 0.0
    assert n == 1 or MIN_KNOT_PERIOD <= traj.knot_period <= MAX_KNOT_PERIOD


@given(order=st.permutations((0, 1, 2)), n=st.integers(1, 30),
       period=st.sampled_from([1e-4, 0.002, 0.01, 0.25, 1.0]), start_ns=st.integers(0, 10**12),
       data=st.data())
@PROPERTY
def test_every_well_formed_trajectory_is_accepted_as_sent(order, n, period, start_ns, data):
    values = st.lists(st.floats(-1.0, 1.0), min_size=3 * n, max_size=3 * n)
    q, v, a = (np.array(data.draw(values)).reshape(n, 3) for _ in range(3))
    traj = Trajectory(start_ns * 1e-9, period, q, v, a)
    msg = trajectory_to_msg(traj)
    # the same message with the joints in another order
    names = [("x", "y", "psi")[i] for i in order]
    msg.joint_names = names
    for p in msg.points:
        p.positions = [p.positions[i] for i in order]
        p.velocities = [p.velocities[i] for i in order]
        p.accelerations = [p.accelerations[i] for i in order]
    got = trajectory_from_msg(msg)
    np.testing.assert_array_equal(got.positions, q)
    np.testing.assert_array_equal(got.velocities, v)
    np.testing.assert_array_equal(got.accelerations, a)
    assert got.start_time == pytest.approx(traj.start_time, abs=1e-9)
    if n > 1:
        assert got.knot_period == pytest.approx(period, rel=1e-6)


def _msg(times_ns, stamp_ns=0):
    msg = JointTrajectory()
    msg.header.stamp = Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    msg.joint_names = ["x", "y", "psi"]
    msg.points = [_point([0.0] * 3, [0.0] * 3, [0.0] * 3, t // 10**9, t % 10**9) for t in times_ns]
    return msg


@pytest.mark.parametrize("times_ns, words", [
    ([0, 2_000_000, 2_000_000, 4_000_000], r"increase strictly: point 2 \(0.002000000 s\) is not after point 1"),
    ([0, 4_000_000, 2_000_000], r"increase strictly: point 2"),
    ([5_000_000, 5_000_000], r"increase strictly: point 1"),
    ([0, 2_000_000, 5_000_000], "equally spaced"),
    ([0, 10_000], r"knot period must be in 0.0001 .. 3600 s, got 1e-05 s"),
])
def test_bad_time_from_start_is_refused_with_a_reason(times_ns, words):
    with pytest.raises(InputError, match=words):
        trajectory_from_msg(_msg(times_ns))


def test_the_point_limit_is_checked_before_any_point_is_read():
    msg = _msg([0])
    msg.points = [msg.points[0]] * (MAX_TRAJECTORY_POINTS + 1)          # one object, never read
    with pytest.raises(InputError, match=f"{MAX_TRAJECTORY_POINTS + 1} points, more than the limit of "
                                         f"{MAX_TRAJECTORY_POINTS} .max_trajectory_points"):
        trajectory_from_msg(msg)
    with pytest.raises(InputError, match="more than the limit of 10 "):
        trajectory_from_msg(_msg([2_000_000 * k for k in range(11)]), max_points=10)


def test_a_trajectory_of_1e5_points_is_accepted():
    n = 100_000
    traj = Trajectory(0.5, 0.002, np.zeros((n, 3)) + [0.01, 0.0, 0.1], np.zeros((n, 3)), np.zeros((n, 3)))
    got = trajectory_from_msg(trajectory_to_msg(traj))
    assert got.num_knots == n and got.knot_period == pytest.approx(0.002)
    assert got.end_time == pytest.approx(0.5 + 0.002 * (n - 1))


def test_start_times_before_and_after_the_present():
    traj = Trajectory(10.0, 0.01, np.zeros((101, 3)), np.zeros((101, 3)), np.zeros((101, 3)))   # 10 .. 11 s
    check_trajectory_timing(traj, None)        # before the first state: anything goes
    check_trajectory_timing(traj, 10.5)        # started, not ended: takes over at once
    check_trajectory_timing(traj, 1.0)         # in the future: waits for its start
    with pytest.raises(InputError, match="ends at 11.000000 s, before the present 12.000000 s"):
        check_trajectory_timing(traj, 12.0)
    # a start at the far end of the stamp's range stays a finite, usable trajectory
    far = trajectory_from_msg(_msg([0, 2_000_000], stamp_ns=(2**31 - 1) * 10**9 + 999_999_999))
    assert far.start_time == pytest.approx(2**31, rel=1e-12) and far.knot_period == pytest.approx(0.002, rel=1e-6)


def test_a_far_future_trajectory_waits_and_does_not_push_out_the_running_one():
    ctrl = Controller(MODEL, ControllerSettings(strategy="idc"))
    running = Trajectory(0.0, 0.01, np.array([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0]]), np.zeros((2, 3)),
                         np.zeros((2, 3)))
    ctrl.set_trajectory(running)
    ctrl.step(0.0, drive_angles(MODEL.geometry, (0.0, 0.0, 0.0)))
    for k in range(ctrl.follower.keep - 1):
        ctrl.set_trajectory(Trajectory.hold((0.05, 0.0, 0.0), start_time=1e9 + k))
    with pytest.raises(InputError, match="not queued"):
        ctrl.set_trajectory(Trajectory.hold((0.05, 0.0, 0.0), start_time=2e9))
    assert ctrl.follower.active(0.5) is running
    np.testing.assert_allclose(ctrl.follower.sample(0.5).pose, [0.001, 0.0, 0.0])
