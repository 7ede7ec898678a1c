"""The suite's QoS profiles, one definition each (README "Topics")."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

#: Writer history of the per-step streams: 4 s at 500 Hz. A reliable reader that lags (a
#: recorder) loses nothing until it is this far behind.
STREAM_DEPTH = 2000


def stream() -> QoSProfile:
    """The per-step streams (joint_states, drive_commands, ground truth, estimated pose)."""
    return QoSProfile(depth=STREAM_DEPTH, reliability=ReliabilityPolicy.RELIABLE)


#: History depth of a free-run loop's inputs (the controller's joint_states, the drive
#: node's commands): only the newest, so that a reader that lags never works through a
#: queue of old states or commands.
FREE_RUN_DEPTH = 2


def reliable(depth: int = 10) -> QoSProfile:
    """Commands, requests, diagnostics, markers; the loop's inputs (depth FREE_RUN_DEPTH in
    free-run)."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def latched(depth: int = 1) -> QoSProfile:
    """What a late subscriber must still get (trajectory, planned path, lockstep horizon)."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def clock() -> QoSProfile:
    """/clock: best effort, the latest only, as ROS' clock subscribers expect."""
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
