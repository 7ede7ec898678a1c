"""Messages <-> arrays for the suite's topics, and the checks that refuse malformed ones.

One place for every conversion the nodes and the bag reader share: stamps, drive readings
(sensor_msgs/JointState), trajectories (trajectory_msgs/JointTrajectory) and planar poses
(geometry_msgs/Pose). The readers take any object with the message's fields (a message of
rclpy, or one decoded from a bag), never import a node, and raise :class:`InputError` with a
``reason`` a node counts and a message that says what was expected and what came.

What a message must be:
- stamps: ``sec`` >= 0 and 0 <= ``nanosec`` < 1e9 (sim time starts at 0);
- drive readings: the robot's drive names (``drive_1``..``drive_4`` on the Crosshead) once
  each, in any order; ``position`` one entry per name, ``velocity`` and ``effort`` empty or one per name.
  A NaN entry is "no reading from that drive" (DESIGN §10) and valid; +-inf and values
  beyond ``MAX_DRIVE_ANGLE``, ``MAX_DRIVE_RATE``, ``MAX_EFFORT`` are not;
- trajectories: the task coordinates as joint names (``x``, ``y``, ``psi`` on the Crosshead,
  ``x``, ``y``, ``z`` on the Delta 3-PRS) once each; 1 .. ``max_points`` points
  (checked before any point is read, so a huge message costs nothing); ``time_from_start``
  >= 0, strictly increasing and evenly spaced with a knot period in ``MIN_KNOT_PERIOD`` ..
  ``MAX_KNOT_PERIOD``; one position, velocity and acceleration per coordinate and point, finite and
  within ``KNOT_LIMITS`` (read in a few vectorised passes: about 0.1 s for 1e5 points);
- poses: finite coordinates within ``MAX_POSITION``, a unit quaternion (norm within
  ``QUATERNION_TOLERANCE`` of 1) that turns about z only (|x|, |y| within it); the mechanism
  says what its task pose is in that frame (``Mechanism.frame_pose``): the Crosshead's
  (x, y, yaw), the Delta's (x, y, z).

The defaults of the names are the Crosshead's; a node passes its mechanism's.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.trajectory import Trajectory, TrajectoryError

from .errors import InputError

#: the Crosshead's task coordinates, the default joint names of a trajectory
AXIS_NAMES = ("x", "y", "psi")

#: Largest |encoder reading| [rad]: no arm of the robot turns anywhere near this far.
MAX_DRIVE_ANGLE = 1e3
#: Largest |drive rate| [rad/s].
MAX_DRIVE_RATE = 1e4
#: Largest |effort| [N m].
MAX_EFFORT = 1e6
#: Default most points of a trajectory message: 400 s of knots at Ts = 2 ms.
MAX_TRAJECTORY_POINTS = 200_000
#: Knot periods a trajectory may have [s].
MIN_KNOT_PERIOD, MAX_KNOT_PERIOD = 1e-4, 3600.0
#: Largest |value| per knot field: positions [m, m, rad], velocities [m/s, m/s, rad/s],
#: accelerations [m/s^2, m/s^2, rad/s^2]. Far beyond the robot, small enough that nothing
#: computed from them overflows.
KNOT_LIMITS = {"positions": 10.0, "velocities": 1e3, "accelerations": 1e6}
#: Largest |coordinate| of a pose [m].
MAX_POSITION = 10.0
#: How far a quaternion's norm may be from 1, and its x and y from 0 (about 2 mrad of tilt).
QUATERNION_TOLERANCE = 1e-3

NS_PER_S = 1_000_000_000


# -- text -------------------------------------------------------------------------------------
def _clip(text: str, limit: int = 40) -> str:
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def preview(values: Sequence, limit: int = 6) -> str:
    """At most ``limit`` entries of a sequence for a message, each clipped, with the total
    when longer: a 10 000-name message is refused with a readable reason."""
    items = [_clip(repr(v)) for v in list(values[:limit])]
    more = f", ... ({len(values)} in all)" if len(values) > limit else ""
    return "[" + ", ".join(items) + more + "]"


# -- stamps -----------------------------------------------------------------------------------
def stamp_to_ns(sec: int, nanosec: int) -> int:
    """A builtin_interfaces/Time as integer nanoseconds (no checks: see ``stamp_ns``)."""
    return sec * NS_PER_S + nanosec


def ns_to_stamp(t_ns: int) -> tuple[int, int]:
    """Integer nanoseconds as (sec, nanosec)."""
    return divmod(int(t_ns), NS_PER_S)


def set_stamp(stamp, t_ns: int) -> None:
    """Write integer nanoseconds into a builtin_interfaces/Time (or Duration) in place."""
    stamp.sec, stamp.nanosec = ns_to_stamp(t_ns)


def seconds_to_ns(seconds: float) -> int:
    """Seconds -> the nearest whole nanosecond."""
    return int(round(seconds * NS_PER_S))


def format_stamp(t_ns: int) -> str:
    """A stamp as "12.346000000 s (sec 12, nanosec 346000000)" for messages."""
    sec, nsec = ns_to_stamp(t_ns)
    return f"{sec}.{nsec:09d} s (sec {sec}, nanosec {nsec})"


def stamp_ns(stamp, what: str = "header.stamp") -> int:
    """A checked builtin_interfaces/Time (or Duration) as integer nanoseconds.

    Raises:
        InputError (bad_stamp): negative ``sec`` or ``nanosec`` outside 0 .. 1e9 - 1.
    """
    sec, nanosec = stamp.sec, stamp.nanosec
    if sec < 0 or not 0 <= nanosec < NS_PER_S:
        raise InputError("bad_stamp", f"{what} must have sec >= 0 and 0 <= nanosec < 1e9, "
                                      f"got sec {sec}, nanosec {nanosec}")
    return sec * NS_PER_S + nanosec


def stamp_seconds(stamp, what: str = "header.stamp") -> float:
    """A checked builtin_interfaces/Time as seconds (see ``stamp_ns``)."""
    sec, nanosec = divmod(stamp_ns(stamp, what), NS_PER_S)
    return sec + nanosec * 1e-9


# -- names ------------------------------------------------------------------------------------
def name_order(names, expected: Sequence[str], what: str) -> np.ndarray | slice:
    """Indices that put ``names`` into the order of ``expected`` (each name exactly once);
    ``slice(None)`` when they are in that order already (the usual case: indexing with it
    copies nothing).

    Raises:
        InputError (wrong_names): missing, unknown or duplicate names.
    """
    try:
        names = list(names)
    except TypeError:
        raise InputError("wrong_names", f"{what} names must be a list, got {_clip(repr(names))}") from None
    if names == list(expected):
        return slice(None)
    if len(names) != len(expected) or sorted(names) != sorted(expected):
        raise InputError("wrong_names", f"{what} names must be {', '.join(expected)} once each (any order), "
                                        f"got {preview(names)}")
    return np.array([names.index(n) for n in expected])


# -- drive readings (JointState) --------------------------------------------------------------
def _drive_field(values, name: str, count: int, limit: float, unit: str, *, optional: bool,
                 what: str) -> np.ndarray | None:
    n = len(values)
    if n == 0 and optional:
        return None
    if n != count:
        expected = f"empty or {count} entries" if optional else f"{count} entries"
        raise InputError("wrong_length", f"{what}.{name} must have {expected}, got {n}")
    arr = np.array(values, dtype=float)
    bad = np.abs(arr) > limit          # NaN compares False: a missing reading is allowed
    if bad.any():
        reason = "not_finite" if np.isinf(arr).any() else "out_of_range"
        raise InputError(reason, f"{what}.{name} must be NaN (no reading) or within +-{limit:g} {unit}, "
                                 f"got {preview(arr.tolist())}")
    return arr


def drive_readings(msg, names: Sequence[str] = DRIVE_NAMES, what: str = "joint_states"
                   ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Positions, velocities and efforts of a sensor_msgs/JointState, in the order of ``names``.

    NaN entries stay NaN (that drive gave no reading); an empty velocity or effort is None.

    Raises:
        InputError: wrong_names, wrong_length, not_finite or out_of_range.
    """
    order = name_order(msg.name, names, what)
    n = len(names)
    pos = _drive_field(msg.position, "position", n, MAX_DRIVE_ANGLE, "rad", optional=False, what=what)
    vel = _drive_field(msg.velocity, "velocity", n, MAX_DRIVE_RATE, "rad/s", optional=True, what=what)
    eff = _drive_field(msg.effort, "effort", n, MAX_EFFORT, "N m", optional=True, what=what)
    return pos[order], (None if vel is None else vel[order]), (None if eff is None else eff[order])


def drive_efforts(msg, names: Sequence[str] = DRIVE_NAMES, what: str = "drive_commands") -> np.ndarray:
    """The efforts of a command JointState in the order of ``names``: one finite value per name.

    Raises:
        InputError: wrong_names, wrong_length, not_finite or out_of_range.
    """
    order = name_order(msg.name, names, what)
    eff = _drive_field(msg.effort, "effort", len(names), MAX_EFFORT, "N m", optional=False, what=what)
    if np.isnan(eff).any():
        raise InputError("not_finite", f"{what}.effort must be finite, got {preview(eff.tolist())}")
    return eff[order]


# -- trajectories (JointTrajectory) -----------------------------------------------------------
def _point_times_ns(points) -> np.ndarray:
    n = len(points)
    sec = np.fromiter((p.time_from_start.sec for p in points), np.int64, n)
    nsec = np.fromiter((p.time_from_start.nanosec for p in points), np.int64, n)
    bad = (sec < 0) | (nsec < 0) | (nsec >= NS_PER_S)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError("bad_times", f"trajectory point {k}: time_from_start must have sec >= 0 and "
                                      f"0 <= nanosec < 1e9, got sec {int(sec[k])}, nanosec {int(nsec[k])}")
    return sec * NS_PER_S + nsec


def _knot_field(points, field: str, order: np.ndarray | slice, axes: Sequence[str]) -> np.ndarray:
    n, m = len(points), len(axes)
    sizes = np.fromiter((len(getattr(p, field)) for p in points), np.int64, n)
    if np.any(sizes != m):
        k = int(np.argmax(sizes != m))
        raise InputError("wrong_length", f"trajectory point {k} has {int(sizes[k])} {field}, "
                                         f"expected {m} ({', '.join(axes)})")
    flat = np.fromiter(itertools.chain.from_iterable(getattr(p, field) for p in points), float, m * n)
    values = flat.reshape(n, m)[:, order]
    limit = KNOT_LIMITS[field]
    ok = np.abs(values) <= limit         # False for NaN and inf too
    if not ok.all():
        k = int(np.argmax(~ok.all(axis=1)))
        reason = "not_finite" if not np.isfinite(values[k]).all() else "out_of_range"
        raise InputError(reason, f"trajectory point {k}: {field} must be finite and within +-{limit:g}, "
                                 f"got {values[k].tolist()}")
    return values


def trajectory_from_msg(msg, *, max_points: int = MAX_TRAJECTORY_POINTS,
                        limit_name: str = "max_trajectory_points", axes: Sequence[str] = AXIS_NAMES) -> Trajectory:
    """A trajectory_msgs/JointTrajectory (joint names ``axes``, the task coordinates) -> Trajectory.

    The start time is header.stamp plus the first point's time_from_start; knots must be
    equally spaced (the knot period of DESIGN §3) and carry positions, velocities and
    accelerations for the three axes.

    Args:
        msg: the message (any object with its fields).
        max_points: most points accepted; more are refused before any point is read.
        limit_name: what sets ``max_points``, for the message.

    Raises:
        InputError: wrong_names, bad_stamp, no_points, too_many_points, bad_times,
            uneven_knots, wrong_length, not_finite or out_of_range (the message says which).
    """
    order = name_order(msg.joint_names, axes, "trajectory joint")
    start_ns = stamp_ns(msg.header.stamp, "trajectory header.stamp")
    points = msg.points
    n = len(points)
    if n == 0:
        raise InputError("no_points", "trajectory has no points")
    if n > max_points:
        raise InputError("too_many_points", f"trajectory has {n} points, more than the limit of {max_points} "
                                            f"({limit_name})")
    times_ns = _point_times_ns(points)
    if n > 1:
        steps_ns = np.diff(times_ns)
        if np.any(steps_ns <= 0):
            k = int(np.argmax(steps_ns <= 0)) + 1
            raise InputError("bad_times", f"trajectory time_from_start must increase strictly: point {k} "
                                          f"({times_ns[k] * 1e-9:.9f} s) is not after point {k - 1} "
                                          f"({times_ns[k - 1] * 1e-9:.9f} s)")
        times = (times_ns // NS_PER_S).astype(float) + (times_ns % NS_PER_S) * 1e-9
        steps = np.diff(times)
        h = float(steps[0])
        if np.max(np.abs(steps - h)) > 1e-6:
            raise InputError("uneven_knots", f"trajectory knots must be equally spaced in time_from_start, "
                                             f"got spacings from {steps.min():.6f} s to {steps.max():.6f} s")
        if not MIN_KNOT_PERIOD <= h <= MAX_KNOT_PERIOD:
            raise InputError("uneven_knots", f"trajectory knot period must be in {MIN_KNOT_PERIOD:g} .. "
                                             f"{MAX_KNOT_PERIOD:g} s, got {h:g} s")
    else:
        h = 0.01
    sec, nsec = divmod(int(times_ns[0]), NS_PER_S)
    first = sec + nsec * 1e-9
    start_sec, start_nsec = divmod(start_ns, NS_PER_S)
    arrays = [_knot_field(points, field, order, axes) for field in ("positions", "velocities", "accelerations")]
    try:
        return Trajectory(start_sec + start_nsec * 1e-9 + first, h, *arrays)
    except TrajectoryError as exc:
        raise InputError("bad_trajectory", f"trajectory: {exc}") from None


def time_msg(seconds: float):
    """Seconds -> builtin_interfaces/Time, to the nearest nanosecond."""
    from builtin_interfaces.msg import Time
    sec, nanosec = ns_to_stamp(seconds_to_ns(seconds))
    return Time(sec=sec, nanosec=nanosec)


def duration_msg(seconds: float):
    """Seconds -> builtin_interfaces/Duration, to the nearest nanosecond."""
    from builtin_interfaces.msg import Duration
    sec, nanosec = ns_to_stamp(seconds_to_ns(seconds))
    return Duration(sec=sec, nanosec=nanosec)


def trajectory_to_msg(trajectory: Trajectory, frame_id: str = "", axes: Sequence[str] = AXIS_NAMES):
    """Trajectory -> trajectory_msgs/JointTrajectory: joint names ``axes``, one point per
    knot with positions, velocities, accelerations and time_from_start; header.stamp = the
    absolute start time on the sim clock (times to the nearest nanosecond)."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory()
    msg.header.stamp = time_msg(trajectory.start_time)
    msg.header.frame_id = frame_id
    msg.joint_names = list(axes)
    pos, vel, acc = (trajectory.positions.tolist(), trajectory.velocities.tolist(),
                     trajectory.accelerations.tolist())
    msg.points = [JointTrajectoryPoint(positions=pos[k], velocities=vel[k], accelerations=acc[k],
                                       time_from_start=duration_msg(k * trajectory.knot_period))
                  for k in range(trajectory.num_knots)]
    return msg


# -- planar poses (geometry_msgs/Pose) ------------------------------------------------------------
def planar_pose(position, orientation, what: str = "pose") -> np.ndarray:
    """(x, y, psi) of a geometry_msgs/Pose's position and orientation, (3,) [m, m, rad],
    psi in [-pi, pi].

    Raises:
        InputError: not_finite, out_of_range (a coordinate beyond MAX_POSITION) or
            bad_orientation (zero, not normalised or not a rotation about z).
    """
    values = [float(position.x), float(position.y), float(position.z),
              float(orientation.x), float(orientation.y), float(orientation.z), float(orientation.w)]
    if not all(math.isfinite(v) for v in values):
        raise InputError("not_finite", f"{what} must be finite, got position {values[:3]}, "
                                       f"orientation {values[3:]}")
    if max(abs(v) for v in values[:3]) > MAX_POSITION:
        raise InputError("out_of_range", f"{what} position must be within +-{MAX_POSITION:g} m, got {values[:3]}")
    qx, qy, qz, qw = values[3:]
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise InputError("bad_orientation", f"{what} orientation must be a unit quaternion (norm within "
                                            f"{QUATERNION_TOLERANCE:g} of 1), got norm {norm:.9g} ({values[3:]})")
    if abs(qx) > QUATERNION_TOLERANCE or abs(qy) > QUATERNION_TOLERANCE:
        raise InputError("bad_orientation", f"{what} orientation must be a rotation about z "
                                            f"(x = y = 0), got {values[3:]}")
    # q and -q are the same rotation: fold psi into [-pi, pi] (exact for |psi| <= pi)
    return np.array([values[0], values[1], math.remainder(2.0 * math.atan2(qz, qw), 2.0 * math.pi)])


def pose_reading(msg, what: str = "pose") -> tuple[int, np.ndarray]:
    """A geometry_msgs/PoseStamped: (stamp [ns], (x, y, psi) [m, m, rad]).

    Raises:
        InputError: bad_stamp and the reasons of ``planar_pose``.
    """
    return stamp_ns(msg.header.stamp, f"{what} header.stamp"), planar_pose(msg.pose.position,
                                                                          msg.pose.orientation, what)


def set_planar_pose(pose, x: float, y: float, psi: float) -> None:
    """Write (x, y, psi) into a geometry_msgs/Pose in place (rotation about z)."""
    pose.position.x, pose.position.y, pose.position.z = float(x), float(y), 0.0
    pose.orientation.x = pose.orientation.y = 0.0
    pose.orientation.z, pose.orientation.w = math.sin(psi / 2.0), math.cos(psi / 2.0)


def set_task_pose(pose, mechanism, q) -> None:
    """Write a task pose of ``mechanism`` into a geometry_msgs/Pose in place (its frame:
    position and a rotation about z, ``Mechanism.frame_pose``)."""
    position, yaw = mechanism.frame_pose(q)
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    pose.orientation.x = pose.orientation.y = 0.0
    pose.orientation.z, pose.orientation.w = math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def task_pose(position, orientation, mechanism, what: str = "pose") -> np.ndarray:
    """The task pose of ``mechanism`` a geometry_msgs/Pose stands for (checked like
    ``planar_pose``; ``Mechanism.task_from_frame`` picks the coordinates)."""
    planar = planar_pose(position, orientation, what)
    return mechanism.task_from_frame(np.array([planar[0], planar[1], float(position.z)]), float(planar[2]))


def task_pose_reading(msg, mechanism, what: str = "pose") -> tuple[int, np.ndarray]:
    """A geometry_msgs/PoseStamped: (stamp [ns], the task pose of ``mechanism``)."""
    return stamp_ns(msg.header.stamp, f"{what} header.stamp"), task_pose(msg.pose.position, msg.pose.orientation,
                                                                        mechanism, what)
