"""Checks of the calibration node's input messages, without ROS.

The node hands the fields of each message to these functions and counts what they refuse
(``InputError.reason`` names the kind). They do bounded work whatever the size of a
message: lengths are checked before anything is converted, and error messages show at
most a few entries.

- ``parse_joint_state``: the four encoder readings in drive order. A NaN position means "no
  reading from that drive" (an encoder dropout); it is returned as NaN, not refused.
  Infinite or absurdly large readings, wrong lengths and wrong, missing or duplicate names
  are refused.
- ``parse_pose``: the planar pose (x, y, psi) of a measured pose (position and a unit
  quaternion about z).
- ``stamp_ns``: a header stamp as integer nanoseconds.
- ``StampClock``: one input stream's stamps must not go back, nor jump ahead by more than
  a limit (a single stray stamp would otherwise move the node's sim time); a repeat of the
  last stamp is a re-publish of the same sample.
- ``tracker_noise``: the simulated pose measurement noise, a function of seed and stamp
  only, so that re-published or late messages never change which noise a sample gets.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from crosshead_model.geometry import DRIVE_NAMES, NUM_DRIVES

from .estimator import CalibrationError

#: Largest encoder reading accepted [rad] (continuous angles of a drive that turns a few
#: times at most; beyond this a reading is garbage).
MAX_ABS_ANGLE = 1e4
#: Largest measured position coordinate accepted [m] (the robot spans less than a metre).
MAX_ABS_POSITION = 10.0
#: Tolerance of a unit quaternion's norm, and of its x and y parts for a rotation about z.
QUATERNION_TOLERANCE = 1e-6

#: What a malformed message can be refused for.
REASONS = ("wrong_names", "wrong_length", "not_finite", "out_of_range", "bad_orientation", "bad_stamp")


class InputError(CalibrationError):
    """A malformed input message; ``reason`` is one of REASONS."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _clip(text: str, limit: int = 40) -> str:
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def preview(values: Sequence, limit: int = 6) -> str:
    """At most ``limit`` entries of a sequence for a message, with the total when longer."""
    items = [_clip(repr(v)) for v in list(values[:limit])]
    more = f", ... ({len(values)} in all)" if len(values) > limit else ""
    return "[" + ", ".join(items) + more + "]"


def parse_joint_state(names: Sequence[str], positions: Sequence[float], velocities: Sequence[float] = (),
                      efforts: Sequence[float] = ()) -> np.ndarray:
    """The four encoder readings of a JointState in drive order, (4,) [rad].

    Args:
        names: joint names; exactly drive_1..drive_4, each once, in any order.
        positions: encoder readings in the order of names [rad]; NaN = no reading.
        velocities, efforts: empty or one per name (their values are not used here).

    Returns:
        (4,) readings in drive order; NaN where a drive gave no reading.

    Raises:
        InputError: wrong_names, wrong_length, not_finite (an infinite reading) or
            out_of_range (|reading| > MAX_ABS_ANGLE).
    """
    expected = ", ".join(DRIVE_NAMES)
    if len(names) != NUM_DRIVES or set(names) != set(DRIVE_NAMES):
        raise InputError("wrong_names", f"joint_states name must list {expected} once each, got {preview(names)}")
    if len(positions) != NUM_DRIVES:
        raise InputError("wrong_length", f"joint_states must have {NUM_DRIVES} positions, got {len(positions)}")
    for field, values in (("velocity", velocities), ("effort", efforts)):
        if len(values) not in (0, NUM_DRIVES):
            raise InputError("wrong_length", f"joint_states {field} must be empty or have {NUM_DRIVES} entries, "
                             f"got {len(values)}")
    order = [list(names).index(n) for n in DRIVE_NAMES]
    angles = np.array([float(positions[i]) for i in order])
    present = angles[~np.isnan(angles)]
    if not np.all(np.isfinite(present)):
        raise InputError("not_finite", f"joint_states positions must be finite or NaN (no reading), "
                         f"got {angles.tolist()}")
    if np.any(np.abs(present) > MAX_ABS_ANGLE):
        raise InputError("out_of_range", f"joint_states positions must be within +-{MAX_ABS_ANGLE:g} rad, "
                         f"got {angles.tolist()}")
    return angles


def parse_pose(position: Sequence[float], orientation: Sequence[float]) -> np.ndarray:
    """Planar pose (x, y, psi) of a measured pose, (3,) [m, m, rad], psi in [-pi, pi].

    Args:
        position: (x, y, z) [m]; z is not used but must be finite.
        orientation: quaternion (x, y, z, w), unit norm, a rotation about z (x = y = 0).

    Raises:
        InputError: not_finite, out_of_range (a coordinate beyond MAX_ABS_POSITION) or
            bad_orientation (zero, not normalised or not about z).
    """
    values = [float(v) for v in (*position, *orientation)]
    if len(values) != 7:
        raise InputError("wrong_length", f"ground_truth/pose needs 3 coordinates and 4 quaternion entries, "
                         f"got {len(position)} and {len(orientation)}")
    if not all(math.isfinite(v) for v in values):
        raise InputError("not_finite", f"ground_truth/pose must be finite, got position {values[:3]}, "
                         f"orientation {values[3:]}")
    if max(abs(v) for v in values[:3]) > MAX_ABS_POSITION:
        raise InputError("out_of_range", f"ground_truth/pose position must be within +-{MAX_ABS_POSITION:g} m, "
                         f"got {values[:3]}")
    qx, qy, qz, qw = values[3:]
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise InputError("bad_orientation", f"ground_truth/pose orientation must be a unit quaternion, "
                         f"got norm {norm:.9g} ({values[3:]})")
    if abs(qx) > QUATERNION_TOLERANCE or abs(qy) > QUATERNION_TOLERANCE:
        raise InputError("bad_orientation", f"ground_truth/pose orientation must be a rotation about z "
                         f"(x = y = 0), got {values[3:]}")
    # q and -q are the same rotation: fold psi into [-pi, pi] (exact for |psi| <= pi)
    return np.array([values[0], values[1], math.remainder(2.0 * math.atan2(qz, qw), 2.0 * math.pi)])


def stamp_ns(sec: int, nanosec: int) -> int:
    """A header stamp (builtin_interfaces/Time) as integer nanoseconds.

    Raises:
        InputError: bad_stamp when nanosec is not below one second.
    """
    if not 0 <= nanosec < 1_000_000_000:
        raise InputError("bad_stamp", f"stamp nanosec must be in 0 .. 999999999, got {nanosec}")
    return int(sec) * 1_000_000_000 + int(nanosec)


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
    """Measurement noise (3,) of the simulated pose tracker for the sample stamped t_ns.

    A function of (seed, stamp) alone: the same run gets the same noise however its
    messages are timed.
    """
    return np.random.default_rng([int(seed), int(t_ns)]).normal(size=3) * np.asarray(sigma, dtype=float)
