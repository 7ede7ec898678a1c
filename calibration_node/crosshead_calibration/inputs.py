"""The calibration node's input messages as plain values, and what is calibration-specific
about them (no ROS: the readers take any object with the message's fields).

The checks themselves are those of ``crosshead_ros.conversions``, shared by every node:
bounded work whatever the size of a message (lengths before values, at most a few entries
quoted), and an ``InputError`` whose ``reason`` the node counts.

- ``parse_joint_state``: stamp and the encoder readings in drive order (the Crosshead's
  four, or the drive names of the robot's mechanism). A NaN position means "no reading
  from that drive" (an encoder dropout); it is returned as NaN, not refused. Infinite
  readings or ones beyond ``MAX_DRIVE_ANGLE``, wrong lengths and wrong, missing or
  duplicate names are refused.
- ``parse_pose``: stamp and task pose of a measured pose (position and a unit quaternion
  about z): the Crosshead's (x, y, psi), or the mechanism's (``Mechanism.task_from_frame``).
- ``StampClock``: one input stream's stamps must not go back, nor jump ahead by more than
  a limit (a single stray stamp would otherwise move the node's sim time); a repeat of the
  last stamp is a re-publish of the same sample.
- ``tracker_noise``: the simulated pose measurement noise, a function of seed and stamp
  only, so that re-published or late messages never change which noise a sample gets.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from crosshead_model.geometry import DRIVE_NAMES
from crosshead_ros.conversions import MAX_DRIVE_ANGLE, drive_readings, pose_reading, stamp_ns, task_pose_reading
from crosshead_ros.errors import InputError

__all__ = ["MAX_DRIVE_ANGLE", "REASONS", "InputError", "StampClock", "parse_joint_state", "parse_pose",
           "tracker_noise"]

#: What a malformed message can be refused for.
REASONS = ("wrong_names", "wrong_length", "not_finite", "out_of_range", "bad_orientation", "bad_stamp")


def parse_joint_state(msg, names: Sequence[str] = DRIVE_NAMES) -> tuple[int, np.ndarray]:
    """A sensor_msgs/JointState of the drives: (stamp [ns], readings (n,) in the order of
    ``names`` [rad or m]).

    Names are ``names`` (drive_1..drive_4 by default), each once, in any order; velocity and
    effort empty or one per name (their values are checked, not used). NaN = no reading
    from that drive.

    Raises:
        InputError: wrong_names, wrong_length, not_finite, out_of_range or bad_stamp.
    """
    positions, _, _ = drive_readings(msg, names, what="joint_states")
    return stamp_ns(msg.header.stamp, "joint_states header.stamp"), positions


def parse_pose(msg, mechanism=None) -> tuple[int, np.ndarray]:
    """A geometry_msgs/PoseStamped measured pose: (stamp [ns], task pose). Without a
    mechanism the Crosshead's (x, y, psi) (3,) [m, m, rad], psi in [-pi, pi] (q and -q give
    the same psi); with one, its task pose of that frame.

    Raises:
        InputError: not_finite, out_of_range, bad_orientation or bad_stamp.
    """
    if mechanism is None:
        return pose_reading(msg, "ground_truth/pose")
    return task_pose_reading(msg, mechanism, "ground_truth/pose")


class StampClock:
    """The sim time of one input stream: stamps go forward, by at most ``max_jump_ns`` at a time.

    The first stamp is taken as it comes (it anchors the stream). Streams come in stamp
    order (reliable, from one writer); a stamp that goes back, or leaps far ahead, is
    refused so that one stray message cannot move the node's sim time.

    Args:
        topic: the stream's name, for messages.
        max_jump_ns: largest step between successive stamps [ns].
    """

    def __init__(self, topic: str, max_jump_ns: int):
        self.topic = topic
        self.max_jump_ns = int(max_jump_ns)
        self.last_ns: int | None = None

    def advance(self, t_ns: int) -> bool:
        """Take the stamp of the next message; True when it repeats the last one (a re-publish).

        Raises:
            InputError: bad_stamp (negative, before the last stamp, or too far after it).
        """
        if t_ns < 0:
            raise InputError("bad_stamp", f"{self.topic} stamp must be >= 0, got {t_ns * 1e-9:.9f} s")
        last = self.last_ns
        if last is not None:
            if t_ns == last:
                return True
            if t_ns < last:
                raise InputError("bad_stamp", f"{self.topic} stamp {t_ns * 1e-9:.9f} s is before the last one, "
                                 f"{last * 1e-9:.9f} s (stamps must not go back)")
            if t_ns - last > self.max_jump_ns:
                raise InputError("bad_stamp", f"{self.topic} stamp {t_ns * 1e-9:.9f} s is more than "
                                 f"max_stamp_jump = {self.max_jump_ns * 1e-9:g} s after the last one, "
                                 f"{last * 1e-9:.9f} s")
        self.last_ns = t_ns
        return False


def tracker_noise(seed: int, t_ns: int, sigma: np.ndarray) -> np.ndarray:
    """Measurement noise of the simulated pose tracker for the sample stamped t_ns, one
    entry per task coordinate with std ``sigma`` (the Crosshead's (3,) [m, m, rad]).

    A function of (seed, stamp) alone: the same run gets the same noise however its
    messages are timed.
    """
    sigma = np.asarray(sigma, dtype=float)
    return np.random.default_rng([int(seed), int(t_ns)]).normal(size=sigma.shape) * sigma
