"""The controller's own checks of incoming messages, on top of crosshead_ros.conversions.

The conversions every node shares (joint states, trajectories, stamps, their limits) are in
``crosshead_ros.conversions``; what is the controller's alone lives here, testable without a
ROS graph. Errors are ``InputError`` and name the field, what was expected and what came.

- A state stamped more than ``max_state_gap`` after the last answered one is refused
  (``check_state_stamp``); an older one is the controller's ``stale``.
- Timing (``check_trajectory_timing``): header.stamp is the trajectory's absolute start on
  the sim clock (DESIGN §3). A start before the present takes over at once, at the place it
  has reached by then; a start in the future waits for the sim clock; a trajectory that
  ended before the present is refused (following it would jump to its last knot).
"""
from __future__ import annotations

from crosshead_model.trajectory import Trajectory

from .errors import InputError


def check_state_stamp(stamp: float, last: float | None, max_gap: float) -> None:
    """Refuse a joint state stamped more than ``max_gap`` [s] after ``last`` (the last answered
    state; None: any stamp goes). Answering it would make it the present, and every later
    state of the real timeline would then be older than it.

    Raises:
        InputError (stamp_gap): with both stamps and the limit.
    """
    if last is not None and stamp - last > max_gap:
        raise InputError(f"joint_states stamped {stamp:.6f} s is {stamp - last:.6f} s after the last answered "
                         f"state ({last:.6f} s), more than max_state_gap = {max_gap:g} s", "stamp_gap")


def check_trajectory_timing(trajectory: Trajectory, now: float | None) -> None:
    """Refuse a trajectory that ended before ``now`` (the stamp of the last answered state;
    None before the first state: anything goes).

    Raises:
        InputError (ended): the reason, with both times.
    """
    if now is not None and trajectory.end_time < now:
        raise InputError(f"trajectory ends at {trajectory.end_time:.6f} s, before the present "
                         f"{now:.6f} s (the last answered state): its header.stamp is its absolute start "
                         f"on the sim clock, and following it now would jump to its last knot", "ended")
