"""Message <-> array conversion for the controller node (message packages only, no node code).

Every check that can refuse an incoming message lives here, so the node only counts and
warns, and the rules are testable without a ROS graph. Errors name the field, what was
expected and what came.
"""
from __future__ import annotations

import math

import numpy as np

from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.trajectory import Trajectory, TrajectoryError

from .errors import InputError

AXIS_NAMES = ("x", "y", "psi")


def stamp_seconds(stamp) -> float:
    """builtin_interfaces/Time -> seconds (float)."""
    return stamp.sec + stamp.nanosec * 1e-9


def _index_map(names, expected: tuple[str, ...], what: str) -> np.ndarray:
    names = list(names)
    if sorted(names) != sorted(expected) or len(names) != len(expected):
        raise InputError(f"{what} names must be {', '.join(expected)} (any order), got {names}")
    return np.array([names.index(n) for n in expected])


def joint_state_arrays(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """Encoder positions (4,) and rates (4,) or None from a sensor_msgs/JointState, in drive order.

    Raises:
        InputError: wrong or missing names, wrong lengths, non-finite positions.
    """
    order = _index_map(msg.name, DRIVE_NAMES, "joint_states")
    pos = np.asarray(msg.position, dtype=float)
    if pos.shape != (4,):
        raise InputError(f"joint_states.position must have 4 entries, got {pos.size}")
    pos = pos[order]
    if not np.all(np.isfinite(pos)):
        raise InputError(f"joint_states.position must be finite, got {pos.tolist()}")
    vel = np.asarray(msg.velocity, dtype=float)
    if vel.size == 0:
        return pos, None
    if vel.shape != (4,):
        raise InputError(f"joint_states.velocity must be empty or have 4 entries, got {vel.size}")
    # NaN rates are allowed: the estimator then differences positions
    return pos, vel[order]


def trajectory_from_msg(msg) -> Trajectory:
    """A trajectory_msgs/JointTrajectory (joint_names x, y, psi) -> Trajectory.

    The start time is header.stamp plus the first point's time_from_start; knots must be
    equally spaced (the knot period of DESIGN §3) and carry positions, velocities and
    accelerations for the three axes.

    Raises:
        InputError: names, sizes, spacing or values are wrong (the message says which).
    """
    order = _index_map(msg.joint_names, AXIS_NAMES, "trajectory joint")
    points = list(msg.points)
    if not points:
        raise InputError("trajectory has no points")
    times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in points])
    arrays = []
    for field in ("positions", "velocities", "accelerations"):
        rows = []
        for k, p in enumerate(points):
            row = np.asarray(getattr(p, field), dtype=float)
            if row.shape != (3,):
                raise InputError(f"trajectory point {k} has {row.size} {field}, expected 3 (x, y, psi)")
            rows.append(row[order])
        arrays.append(np.vstack(rows))
    if len(points) > 1:
        steps = np.diff(times)
        h = float(steps[0])
        if h <= 0 or np.max(np.abs(steps - h)) > 1e-6:
            raise InputError(f"trajectory knots must be equally spaced in time_from_start, got spacings from "
                             f"{steps.min():.6f} s to {steps.max():.6f} s")
    else:
        h = 0.01
    start = stamp_seconds(msg.header.stamp) + float(times[0])
    if not math.isfinite(start):
        raise InputError(f"trajectory start time must be finite, got {start}")
    try:
        return Trajectory(start, h, *arrays)
    except TrajectoryError as exc:
        raise InputError(f"trajectory: {exc}") from None


def trajectory_to_msg(trajectory: Trajectory, msg_cls, point_cls, duration_cls, time_cls):
    """Trajectory -> JointTrajectory (used by tests and tools; the message classes are passed in)."""
    msg = msg_cls()
    sec = math.floor(trajectory.start_time)
    msg.header.stamp = time_cls(sec=int(sec), nanosec=int(round((trajectory.start_time - sec) * 1e9)))
    msg.joint_names = list(AXIS_NAMES)
    for k in range(trajectory.num_knots):
        t = k * trajectory.knot_period
        s = math.floor(t)
        pt = point_cls()
        pt.positions = [float(v) for v in trajectory.positions[k]]
        pt.velocities = [float(v) for v in trajectory.velocities[k]]
        pt.accelerations = [float(v) for v in trajectory.accelerations[k]]
        pt.time_from_start = duration_cls(sec=int(s), nanosec=int(round((t - s) * 1e9)))
        msg.points.append(pt)
    return msg
