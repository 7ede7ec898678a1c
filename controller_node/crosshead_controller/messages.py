"""Message <-> array conversion for the controller node (message packages only, no node code).

Every check that can refuse an incoming message lives here, so the node only counts and
warns, and the rules are testable without a ROS graph. Errors are ``InputError`` and name
the field, what was expected and what came.

What a message must be:
- stamps: ``sec`` >= 0 and ``nanosec`` < 1e9 (sim time starts at 0).
- joint_states: names ``drive_1``..``drive_4`` once each, in any order; ``position`` 4
  entries, ``velocity`` and ``effort`` empty or 4. A NaN entry is "no reading from that
  drive" (encoder dropout) and valid; +-inf and values beyond ``MAX_DRIVE_ANGLE``,
  ``MAX_DRIVE_RATE``, ``MAX_EFFORT`` are not.
- trajectory: joint names ``x``, ``y``, ``psi`` once each; 1 .. ``max_points`` points
  (``MAX_TRAJECTORY_POINTS`` by default, checked before any point is read, so a huge message
  costs nothing); ``time_from_start`` >= 0, strictly increasing and evenly spaced with a knot
  period in ``MIN_KNOT_PERIOD`` .. ``MAX_KNOT_PERIOD``; 3 positions, velocities and
  accelerations per point, finite and within ``KNOT_LIMITS``. The points are read in a
  few vectorised passes (about 0.1 s for 1e5 points).
- a state stamped more than ``max_state_gap`` after the last answered one is refused
  (``check_state_stamp``); an older one is the controller's ``stale``.
- timing (``check_trajectory_timing``): header.stamp is the trajectory's absolute start on
  the sim clock (DESIGN §3). A start before the present takes over at once, at the place it
  has reached by then; a start in the future waits for the sim clock; a trajectory that
  ended before the present is refused (following it would jump to its last knot).
"""
from __future__ import annotations

import itertools
import math

import numpy as np

from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.trajectory import Trajectory, TrajectoryError

from .errors import InputError

AXIS_NAMES = ("x", "y", "psi")

#: Largest |encoder reading| [rad]: no arm of the robot turns anywhere near this far.
MAX_DRIVE_ANGLE = 1e3
#: Largest |drive rate| [rad/s].
MAX_DRIVE_RATE = 1e4
#: Largest |effort| [N m] (the controller does not use it, the message still has to make sense).
MAX_EFFORT = 1e6
#: Default of the node's ``max_trajectory_points``: 400 s of knots at Ts = 2 ms.
MAX_TRAJECTORY_POINTS = 200_000
#: Knot periods a trajectory may have [s].
MIN_KNOT_PERIOD, MAX_KNOT_PERIOD = 1e-4, 3600.0
#: Largest |value| per knot field: positions [m, m, rad], velocities [m/s, m/s, rad/s],
#: accelerations [m/s^2, m/s^2, rad/s^2]. Far beyond the robot, small enough that nothing
#: the controller computes from them overflows.
KNOT_LIMITS = {"positions": 10.0, "velocities": 1e3, "accelerations": 1e6}

_NS = 1_000_000_000


def stamp_seconds(stamp, what: str = "header.stamp") -> float:
    """builtin_interfaces/Time (or Duration) -> seconds.

    Raises:
        InputError: negative ``sec`` or ``nanosec`` of a second or more.
    """
    sec, nanosec = stamp.sec, stamp.nanosec
    if sec < 0 or not 0 <= nanosec < _NS:
        raise InputError(f"{what} must have sec >= 0 and 0 <= nanosec < 1e9, got sec {sec}, nanosec {nanosec}")
    return sec + nanosec * 1e-9


def _index_map(names, expected: tuple[str, ...], what: str) -> np.ndarray:
    names = list(names)
    if sorted(names) != sorted(expected):
        shown = names if len(names) <= 8 else names[:8] + [f"... ({len(names)} names)"]
        raise InputError(f"{what} names must be {', '.join(expected)} once each (any order), got {shown}")
    return np.array([names.index(n) for n in expected])


def _drive_field(values, name: str, limit: float, unit: str, *, optional: bool) -> np.ndarray | None:
    n = len(values)
    if n == 0 and optional:
        return None
    if n != 4:
        expected = "empty or 4 entries" if optional else "4 entries"
        raise InputError(f"joint_states.{name} must have {expected}, got {n}")
    arr = np.array(values, dtype=float)
    bad = np.abs(arr) > limit          # NaN compares False: a missing reading is allowed
    if bad.any():
        raise InputError(f"joint_states.{name} must be NaN (no reading) or within +-{limit:g} {unit}, "
                         f"got {arr.tolist()}")
    return arr


def joint_state_arrays(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """Encoder positions (4,) and rates (4,) or None from a sensor_msgs/JointState, in drive order.

    NaN entries stay NaN: that drive reported no reading (the controller estimates without
    it). The effort is checked but not returned (the controller does not use it).

    Raises:
        InputError: wrong, missing or duplicate names, wrong lengths, +-inf or absurd values.
    """
    order = _index_map(msg.name, DRIVE_NAMES, "joint_states")
    pos = _drive_field(msg.position, "position", MAX_DRIVE_ANGLE, "rad", optional=False)
    vel = _drive_field(msg.velocity, "velocity", MAX_DRIVE_RATE, "rad/s", optional=True)
    _drive_field(msg.effort, "effort", MAX_EFFORT, "N m", optional=True)
    return pos[order], (None if vel is None else vel[order])


def check_state_stamp(stamp: float, last: float | None, max_gap: float) -> None:
    """Refuse a joint state stamped more than ``max_gap`` [s] after ``last`` (the last answered
    state; None: any stamp goes). Answering it would make it the present, and every later
    state of the real timeline would then be older than it.

    Raises:
        InputError: with both stamps and the limit.
    """
    if last is not None and stamp - last > max_gap:
        raise InputError(f"joint_states stamped {stamp:.6f} s is {stamp - last:.6f} s after the last answered "
                         f"state ({last:.6f} s), more than max_state_gap = {max_gap:g} s")


def _point_times_ns(points) -> np.ndarray:
    n = len(points)
    sec = np.fromiter((p.time_from_start.sec for p in points), np.int64, n)
    nsec = np.fromiter((p.time_from_start.nanosec for p in points), np.int64, n)
    bad = (sec < 0) | (nsec < 0) | (nsec >= _NS)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(f"trajectory point {k}: time_from_start must have sec >= 0 and 0 <= nanosec < 1e9, "
                         f"got sec {int(sec[k])}, nanosec {int(nsec[k])}")
    return sec, nsec


def _knot_field(points, field: str, order: np.ndarray) -> np.ndarray:
    n = len(points)
    sizes = np.fromiter((len(getattr(p, field)) for p in points), np.int64, n)
    if np.any(sizes != 3):
        k = int(np.argmax(sizes != 3))
        raise InputError(f"trajectory point {k} has {int(sizes[k])} {field}, expected 3 (x, y, psi)")
    flat = np.fromiter(itertools.chain.from_iterable(getattr(p, field) for p in points), float, 3 * n)
    values = flat.reshape(n, 3)[:, order]
    limit = KNOT_LIMITS[field]
    ok = np.abs(values) <= limit         # False for NaN and inf too
    if not ok.all():
        k = int(np.argmax(~ok.all(axis=1)))
        raise InputError(f"trajectory point {k}: {field} must be finite and within +-{limit:g}, "
                         f"got {values[k].tolist()}")
    return values


def trajectory_from_msg(msg, *, max_points: int = MAX_TRAJECTORY_POINTS) -> Trajectory:
    """A trajectory_msgs/JointTrajectory (joint_names x, y, psi) -> Trajectory.

    The start time is header.stamp plus the first point's time_from_start; knots must be
    equally spaced (the knot period of DESIGN §3) and carry positions, velocities and
    accelerations for the three axes.

    Args:
        msg: the message (any object with its fields).
        max_points: most points accepted; more are refused before any point is read.

    Raises:
        InputError: names, sizes, times, spacing or values are wrong (the message says which).
    """
    order = _index_map(msg.joint_names, AXIS_NAMES, "trajectory joint")
    stamp = stamp_seconds(msg.header.stamp, "trajectory header.stamp")
    points = msg.points
    n = len(points)
    if n == 0:
        raise InputError("trajectory has no points")
    if n > max_points:
        raise InputError(f"trajectory has {n} points, more than the limit of {max_points} "
                         f"(parameter max_trajectory_points)")
    sec, nsec = _point_times_ns(points)
    if n > 1:
        steps_ns = np.diff(sec * _NS + nsec)
        if np.any(steps_ns <= 0):
            k = int(np.argmax(steps_ns <= 0)) + 1
            raise InputError(f"trajectory time_from_start must increase strictly: point {k} "
                             f"({(sec[k] * _NS + nsec[k]) * 1e-9:.9f} s) is not after point {k - 1} "
                             f"({(sec[k - 1] * _NS + nsec[k - 1]) * 1e-9:.9f} s)")
        times = sec.astype(float) + nsec * 1e-9
        steps = np.diff(times)
        h = float(steps[0])
        if np.max(np.abs(steps - h)) > 1e-6:
            raise InputError(f"trajectory knots must be equally spaced in time_from_start, got spacings from "
                             f"{steps.min():.6f} s to {steps.max():.6f} s")
        if not MIN_KNOT_PERIOD <= h <= MAX_KNOT_PERIOD:
            raise InputError(f"trajectory knot period must be in {MIN_KNOT_PERIOD:g} .. {MAX_KNOT_PERIOD:g} s, "
                             f"got {h:g} s")
        first = float(times[0])
    else:
        h = 0.01
        first = float(sec[0]) + nsec[0] * 1e-9
    arrays = [_knot_field(points, field, order) for field in ("positions", "velocities", "accelerations")]
    try:
        return Trajectory(stamp + first, h, *arrays)
    except TrajectoryError as exc:
        raise InputError(f"trajectory: {exc}") from None


def check_trajectory_timing(trajectory: Trajectory, now: float | None) -> None:
    """Refuse a trajectory that ended before ``now`` (the stamp of the last answered state;
    None before the first state: anything goes).

    Raises:
        InputError: the reason, with both times.
    """
    if now is not None and trajectory.end_time < now:
        raise InputError(f"trajectory ends at {trajectory.end_time:.6f} s, before the present "
                         f"{now:.6f} s (the last answered state): its header.stamp is its absolute start "
                         f"on the sim clock, and following it now would jump to its last knot")


def trajectory_to_msg(trajectory: Trajectory, msg_cls, point_cls, duration_cls, time_cls):
    """Trajectory -> JointTrajectory (used by tests and tools; the message classes are passed in)."""
    msg = msg_cls()
    sec = math.floor(trajectory.start_time)
    ns = int(round((trajectory.start_time - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, 0
    msg.header.stamp = time_cls(sec=int(sec), nanosec=ns)
    msg.joint_names = list(AXIS_NAMES)
    for k in range(trajectory.num_knots):
        t = k * trajectory.knot_period
        s = math.floor(t)
        pt = point_cls()
        pt.positions = [float(v) for v in trajectory.positions[k]]
        pt.velocities = [float(v) for v in trajectory.velocities[k]]
        pt.accelerations = [float(v) for v in trajectory.accelerations[k]]
        ns = int(round((t - s) * 1e9))
        if ns >= 1_000_000_000:         # t just below a whole second
            s, ns = s + 1, 0
        pt.time_from_start = duration_cls(sec=int(s), nanosec=ns)
        msg.points.append(pt)
    return msg
