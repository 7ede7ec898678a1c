"""crosshead_ros.conversions: every message reader refuses malformed input with its reason and
accepts every well-formed message; writers and readers agree."""
import math

import numpy as np
import pytest
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Pose, PoseStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from crosshead_model.trajectory import Trajectory
from crosshead_ros import conversions as c
from crosshead_ros.errors import InputError

DRIVES = ["drive_1", "drive_2", "drive_3", "drive_4"]
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 0.0]))


def _state(names=DRIVES, position=(0.1, 0.2, 0.3, 0.4), velocity=(), effort=()):
    return JointState(name=list(names), position=[float(v) for v in position],
                      velocity=[float(v) for v in velocity], effort=[float(v) for v in effort])


def test_drive_readings_put_the_values_in_drive_order_and_keep_nan_as_no_reading():
    msg = _state(names=["drive_3", "drive_1", "drive_4", "drive_2"], position=[3.0, 1.0, math.nan, 2.0],
                 velocity=[30.0, 10.0, 40.0, 20.0])
    pos, vel, eff = c.drive_readings(msg)
    np.testing.assert_array_equal(pos, [1.0, 2.0, 3.0, math.nan])
    np.testing.assert_array_equal(vel, [10.0, 20.0, 30.0, 40.0])
    assert eff is None


@pytest.mark.parametrize("msg, reason, match", [
    (_state(names=DRIVES[:3], position=(0.1, 0.2, 0.3)), "wrong_names", "drive_1, drive_2, drive_3, drive_4"),
    (_state(names=["drive_1", "drive_1", "drive_3", "drive_4"]), "wrong_names", "once each"),
    (_state(position=(0.1, 0.2, 0.3)), "wrong_length", "position must have 4 entries, got 3"),
    (_state(velocity=(1.0, 2.0)), "wrong_length", "velocity must have empty or 4 entries, got 2"),
    (_state(position=(0.1, math.inf, 0.3, 0.4)), "not_finite", "position"),
    (_state(position=(0.1, 1e308, 0.3, 0.4)), "out_of_range", "within"),
    (_state(names=["d" * 10_000] + DRIVES[1:]), "wrong_names", r"\(10002 characters\)"),
])
def test_malformed_drive_readings_are_refused_with_a_reason(msg, reason, match):
    with pytest.raises(InputError, match=match) as info:
        c.drive_readings(msg)
    assert info.value.reason == reason


@settings(max_examples=150, deadline=None)
@given(names=st.lists(st.sampled_from(DRIVES + ["x", ""]), max_size=6),
       position=st.lists(numbers, max_size=6), velocity=st.lists(numbers, max_size=6),
       effort=st.lists(numbers, max_size=6))
def test_drive_readings_return_checked_arrays_or_refuse(names, position, velocity, effort):
    msg = _state(names, position, velocity, effort)
    try:
        pos, vel, eff = c.drive_readings(msg)
    except InputError as exc:
        assert exc.reason in {"wrong_names", "wrong_length", "not_finite", "out_of_range"}
        return
    assert sorted(names) == sorted(DRIVES)
    for arr, limit in ((pos, c.MAX_DRIVE_ANGLE), (vel, c.MAX_DRIVE_RATE), (eff, c.MAX_EFFORT)):
        if arr is not None:
            assert arr.shape == (4,) and np.all(np.isnan(arr) | (np.abs(arr) <= limit))


def test_drive_efforts_need_a_finite_value_per_drive():
    np.testing.assert_array_equal(c.drive_efforts(_state(effort=(1.0, 2.0, 3.0, 4.0))), [1.0, 2.0, 3.0, 4.0])
    with pytest.raises(InputError, match="finite") as info:
        c.drive_efforts(_state(effort=(1.0, math.nan, 3.0, 4.0)))
    assert info.value.reason == "not_finite"


def _trajectory(n=5, start=0.2, h=0.002):
    k = np.arange(n)[:, None]
    return Trajectory(start, h, np.hstack([0.01 * k, -0.02 * k, 0.001 * k]), np.ones((n, 3)), np.zeros((n, 3)))


def test_a_trajectory_survives_the_round_trip_through_its_message():
    traj = _trajectory(50, start=1.234567891)
    back = c.trajectory_from_msg(c.trajectory_to_msg(traj, "world"))
    assert back.start_time == pytest.approx(traj.start_time, abs=1e-9)
    assert back.knot_period == pytest.approx(traj.knot_period, abs=1e-12)
    np.testing.assert_array_equal(back.positions, traj.positions)
    np.testing.assert_array_equal(back.velocities, traj.velocities)


def _with_points(points, names=("x", "y", "psi"), stamp=Time(sec=1)):
    msg = JointTrajectory(joint_names=list(names), points=points)
    msg.header.stamp = stamp
    return msg


def _point(t, pos=(0.0, 0.0, 0.0)):
    sec = math.floor(t)
    return JointTrajectoryPoint(positions=list(pos), velocities=[0.0] * 3, accelerations=[0.0] * 3,
                                time_from_start=Duration(sec=sec, nanosec=int(round((t - sec) * 1e9))))


@pytest.mark.parametrize("msg, reason", [
    (_with_points([]), "no_points"),
    (_with_points([_point(0.0)], names=("x", "y", "z")), "wrong_names"),
    (_with_points([_point(0.0), _point(0.0)]), "bad_times"),
    (_with_points([_point(0.002), _point(0.0)]), "bad_times"),
    (_with_points([_point(0.0), _point(0.002), _point(0.005)]), "uneven_knots"),
    (_with_points([_point(0.0, (1e308, 0, 0))]), "out_of_range"),
    (_with_points([_point(0.0, (math.nan, 0, 0))]), "not_finite"),
    (_with_points([_point(0.0)], stamp=Time(sec=1, nanosec=1_500_000_000)), "bad_stamp"),
])
def test_malformed_trajectories_are_refused_with_their_reason(msg, reason):
    with pytest.raises(InputError) as info:
        c.trajectory_from_msg(msg)
    assert info.value.reason == reason


def test_a_huge_trajectory_is_refused_before_its_points_are_read():
    class Message:                      # points that cannot be read: reading one would raise
        joint_names = ["x", "y", "psi"]
        header = JointTrajectory().header
        points = [None] * 10
    with pytest.raises(InputError, match="more than the limit of 5 \\(max_trajectory_points\\)") as info:
        c.trajectory_from_msg(Message(), max_points=5)
    assert info.value.reason == "too_many_points"


def _pose(x=0.0, y=0.0, q=(0.0, 0.0, 0.0, 1.0)):
    p = Pose()
    p.position.x, p.position.y = x, y
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = q
    return p


@pytest.mark.parametrize("pose, reason", [
    (_pose(x=math.nan), "not_finite"),
    (_pose(y=1e308), "out_of_range"),
    (_pose(q=(0.0, 0.0, 0.0, 0.0)), "bad_orientation"),
    (_pose(q=(0.0, 0.0, 3.0, 4.0)), "bad_orientation"),
    (_pose(q=(0.7071, 0.0, 0.0, 0.7071)), "bad_orientation"),
])
def test_malformed_poses_are_refused(pose, reason):
    with pytest.raises(InputError) as info:
        c.planar_pose(pose.position, pose.orientation)
    assert info.value.reason == reason


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-1, 1), y=st.floats(-1, 1), psi=st.floats(-math.pi, math.pi))
def test_a_planar_pose_reads_back_what_was_written(x, y, psi):
    msg = PoseStamped()
    c.set_planar_pose(msg.pose, x, y, psi)
    c.set_stamp(msg.header.stamp, 1_234_000_000)
    stamp, pose = c.pose_reading(msg)
    assert stamp == 1_234_000_000
    np.testing.assert_allclose(pose, [x, y, math.remainder(psi, 2 * math.pi)], atol=1e-12)


def test_stamps_are_checked_and_converted_exactly():
    assert c.stamp_ns(Time(sec=3, nanosec=5)) == 3_000_000_005
    with pytest.raises(InputError, match="nanosec < 1e9") as info:
        c.stamp_ns(Time(sec=1, nanosec=1_000_000_000))
    assert info.value.reason == "bad_stamp"
    t = Time()
    c.set_stamp(t, 12_345_678_901)
    assert (t.sec, t.nanosec) == (12, 345_678_901)
    assert c.time_msg(0.2).nanosec == 200_000_000 and c.duration_msg(1.9999999999).sec == 2
