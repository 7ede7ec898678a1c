"""Read a suite bag into time series keyed by message stamps (for ``crosshead report``).

Only stamped data is used: every series is ordered and aligned by ``header.stamp`` (sim
time), never by the time the recorder received a message, so a report from a bag equals one
computed from the run itself. The bag is read with the ``rosbags`` library, which decodes
with the message definitions stored in the bag.

The messages are read with the conversions the nodes use (``crosshead_ros.conversions``), so
the report takes exactly what the nodes take. Whatever else was on the domain was recorded
too, so a message the report cannot use is skipped and counted per topic and reason
(:class:`SkippedMessages`), never fatal. The reasons are the ``reason`` codes of
``crosshead_ros.errors.InputError``: ``wrong_names``, ``wrong_length``, ``not_finite``,
``out_of_range``, ``bad_stamp``, ``bad_orientation`` (a quaternion that is not a unit
rotation about z), ``no_points``, ``too_many_points``, ``bad_times``, ``uneven_knots``,
``bad_trajectory``; and the bag reader's own: ``undecodable`` (bytes that do not decode as
the topic's type), ``wrong_type`` (a message of another type), ``too_large`` (above
:data:`MAX_MESSAGE_BYTES`), ``bad_field`` (a field of the wrong kind, which a decoded message
never has). A NaN position, velocity or effort in joint_states is valid: "no reading from
that drive" (DESIGN §10); it stays NaN in the series. The readers
(:func:`joint_state_reading`, :func:`drive_command`, :func:`pose_reading`,
:func:`trajectory_from_message`, :func:`calibration_estimate`, :func:`diagnostic_statuses`)
take any object with the message's field names and raise only ``InputError``.

An unfinished bag (its recorder was killed) is read from a recovered copy in a temporary
folder (:mod:`crosshead_bringup.bag_recover`); the bag itself is left as it is, and
:attr:`SuiteBag.recovery` says what was read.
"""
from __future__ import annotations

import functools
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crosshead_model.trajectory import Trajectory
from crosshead_ros import conversions
from crosshead_ros.conversions import MAX_TRAJECTORY_POINTS, preview
from crosshead_ros.drive_health import health_of
from crosshead_ros.errors import InputError

NAMESPACE = "/crosshead"
#: A serialized message above this size is skipped undecoded [bytes].
MAX_MESSAGE_BYTES = 64 << 20
#: Number of values of a calibration estimate: 28 parameters, then their 28 std devs.
CALIBRATION_VALUES = 56

#: The topics the report reads (relative to the namespace unless absolute) and their types.
TOPIC_TYPES = {
    "ground_truth/pose": "geometry_msgs/msg/PoseStamped",
    "estimated_pose": "geometry_msgs/msg/PoseStamped",
    "joint_states": "sensor_msgs/msg/JointState",
    "drive_commands": "sensor_msgs/msg/JointState",
    "trajectory": "trajectory_msgs/msg/JointTrajectory",
    "calibration/estimate": "std_msgs/msg/Float64MultiArray",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


class BagDataError(ValueError):
    """The bag cannot be read or lacks a topic the report needs."""


@dataclass
class SkippedMessages:
    """Messages skipped while reading a bag, counted per topic and reason."""

    by_topic: dict[str, dict[str, int]] = field(default_factory=dict)

    def add(self, topic: str, reason: str) -> None:
        reasons = self.by_topic.setdefault(topic, {})
        reasons[reason] = reasons.get(reason, 0) + 1

    @property
    def total(self) -> int:
        return sum(sum(reasons.values()) for reasons in self.by_topic.values())

    def as_dict(self) -> dict[str, Any]:
        """{'total': N, 'by_topic': {topic: {reason: count}}} (report.json's form)."""
        return {"total": self.total,
                "by_topic": {topic: dict(sorted(reasons.items()))
                             for topic, reasons in sorted(self.by_topic.items())}}


# ------------------------------------------------------------------ message readers

def _only_input_errors(reader: Callable) -> Callable:
    """A reader that raises only InputError: a field of the wrong kind (a string for a
    number, None for a list), which no decoded message has, is ``bad_field``."""
    @functools.wraps(reader)
    def read(msg, *args):
        try:
            return reader(msg, *args)
        except InputError:
            raise
        except (TypeError, ValueError, AttributeError, OverflowError, IndexError) as exc:
            raise InputError("bad_field", f"{reader.__name__}: a field of the wrong kind: "
                                          f"{type(exc).__name__}: {str(exc)[:80]}") from None
    return read


def _stamp_seconds(stamp, what: str) -> float:
    """A checked builtin_interfaces/Time [s]: integer fields (as every decoded message has),
    then the nodes' check (``conversions.stamp_seconds``)."""
    for value in (stamp.sec, stamp.nanosec):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise InputError("bad_stamp", f"{what} must have integer sec and nanosec, "
                                          f"got sec {stamp.sec!r:.40}, nanosec {stamp.nanosec!r:.40}")
    return conversions.stamp_seconds(stamp, what)


@_only_input_errors
def joint_state_reading(msg, mechanism=None) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A sensor_msgs/JointState of the drives, in drive order (``conversions.drive_readings``;
    the drive names of ``mechanism``, None: the Crosshead's).

    Returns:
        (stamp [s], positions (n,), velocities (n,), efforts (n,)); NaN where a drive gave no
        reading; an empty velocity or effort array gives NaN x n.

    Raises:
        InputError: bad_stamp, wrong_names, wrong_length, not_finite, out_of_range, bad_field.
    """
    t = _stamp_seconds(msg.header.stamp, "joint_states header.stamp")
    position, velocity, effort = conversions.drive_readings(msg, *_drive_names(mechanism))
    missing = np.full(position.size, np.nan)
    return (t, position, missing if velocity is None else velocity,
            missing if effort is None else effort)


@_only_input_errors
def drive_command(msg, mechanism=None) -> tuple[float, np.ndarray]:
    """A drive_commands JointState: (stamp [s], efforts (n,) in drive order), read by
    ``conversions.drive_efforts`` (finite, one per drive).

    Raises:
        InputError: bad_stamp, wrong_names, wrong_length, not_finite, out_of_range, bad_field.
    """
    t = _stamp_seconds(msg.header.stamp, "drive_commands header.stamp")
    return t, conversions.drive_efforts(msg, *_drive_names(mechanism))


@_only_input_errors
def pose_reading(msg, mechanism=None) -> tuple[float, np.ndarray]:
    """A geometry_msgs/PoseStamped of the platform: (stamp [s], the task pose), read by
    ``conversions.pose_reading`` (a unit quaternion about z; the Crosshead's (x, y, psi), psi
    in [-pi, pi]) or ``conversions.task_pose_reading`` for another ``mechanism``.

    Raises:
        InputError: bad_stamp, not_finite, out_of_range, bad_orientation, bad_field.
    """
    t = _stamp_seconds(msg.header.stamp, "pose header.stamp")
    if mechanism is None:
        _, pose = conversions.pose_reading(msg)
    else:
        _, pose = conversions.task_pose_reading(msg, mechanism)
    return t, pose


@_only_input_errors
def trajectory_from_message(msg, mechanism=None) -> Trajectory:
    """A Trajectory from a trajectory_msgs/JointTrajectory, read as the controller reads one
    (``conversions.trajectory_from_msg``, at most ``MAX_TRAJECTORY_POINTS`` points).

    Raises:
        InputError: wrong_names, bad_stamp, no_points, too_many_points, bad_times,
            uneven_knots, wrong_length, not_finite, out_of_range, bad_trajectory, bad_field.
    """
    _stamp_seconds(msg.header.stamp, "trajectory header.stamp")
    axes = conversions.AXIS_NAMES if mechanism is None else mechanism.task_names
    return conversions.trajectory_from_msg(msg, max_points=MAX_TRAJECTORY_POINTS,
                                           limit_name="MAX_TRAJECTORY_POINTS of the report", axes=axes)


def _drive_names(mechanism) -> tuple:
    """The drive-name argument of the conversions for a mechanism (none: their default)."""
    return () if mechanism is None else (mechanism.drive_names,)


@_only_input_errors
def calibration_estimate(msg, mechanism=None) -> np.ndarray:
    """A calibration/estimate Float64MultiArray: the geometry parameters, then their std
    devs (56 values on the Crosshead: 28 and 28; twice the mechanism's ``num_parameters``).

    Raises:
        InputError: wrong_length, not_finite, bad_field.
    """
    values = np.asarray(msg.data, dtype=float)
    expected = CALIBRATION_VALUES if mechanism is None else 2 * mechanism.num_parameters
    if values.ndim != 1 or values.size != expected:
        raise InputError("wrong_length", f"calibration/estimate must have {expected} values, "
                                          f"got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise InputError("not_finite", f"calibration/estimate must be finite, got {preview(values.tolist())}")
    return values


@_only_input_errors
def diagnostic_statuses(msg) -> list[tuple[float, str, dict[str, str]]]:
    """The statuses of a diagnostic_msgs/DiagnosticArray: [(stamp [s], name, {key: value})].

    Raises:
        InputError: bad_stamp, bad_field (a name, key or value that is not a string).
    """
    t = _stamp_seconds(msg.header.stamp, "diagnostics header.stamp")
    out = []
    for status in msg.status:
        name = status.name
        values = {kv.key: kv.value for kv in status.values}
        if not isinstance(name, str) or not all(isinstance(k, str) and isinstance(v, str)
                                                for k, v in values.items()):
            raise InputError("bad_field", "diagnostic status name, keys and values must be strings")
        out.append((t, name, values))
    return out


def encoder_faults(diagnostics: list[tuple[float, str, dict[str, str]]],
                   drive_names) -> list[tuple[float, int]]:
    """The encoders the controller left out, from its per-drive statuses (``<controller>:
    <drive name>`` with ``encoder: left out``, the format ``crosshead_ros.drive_health``
    reads): [(time declared [s], drive index 0-based)] in drive order. The time is the
    status's ``time_detected``; a status that says "left out" before it carries the time (its
    kind is still being told) counts from its own stamp when no later one has it.
    """
    names = list(drive_names)
    found: dict[int, float] = {}
    stamped: dict[int, float] = {}
    for stamp, name, values in diagnostics:
        node, _, what = name.partition(": ")
        if "controller" not in node or what not in names:
            continue
        i = names.index(what)
        health = health_of(i, what, values)
        if health.encoder_in_use:
            continue
        detected = health.time_detected
        if np.isfinite(detected):
            found[i] = min(found.get(i, detected), detected)
        else:
            stamped[i] = min(stamped.get(i, stamp), stamp)
    return [(found.get(i, stamped.get(i, 0.0)), i) for i in sorted(set(found) | set(stamped))]


# ------------------------------------------------------------------ series

@dataclass
class Series:
    """A stamped series: times (N,) [s] and values (N, k)."""

    t: np.ndarray
    values: np.ndarray

    @classmethod
    def from_lists(cls, times: list[float], values: list, *, unique_times: bool = True) -> Series:
        """A series sorted by time (ties keep the bag's order).

        Args:
            unique_times: keep the first sample of each time only (a re-published state comes
                twice); False keeps them all (calibration estimates share the log time of the
                last state when they come after the run's end).
        """
        if not times:
            return cls(np.zeros(0), np.zeros((0, 0)))
        t = np.asarray(times, dtype=float)
        v = np.asarray(values, dtype=float)
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        if not unique_times:
            return cls(t, v)
        keep = np.concatenate([[True], np.diff(t) > 0])
        return cls(t[keep], v[keep])

    def __len__(self) -> int:
        return self.t.size


@dataclass
class SuiteBag:
    """What a report needs from a run's bag."""

    path: Path
    ground_truth: Series                     # (N, 3) true pose
    joint_positions: Series                  # (N, 4) encoder readings
    joint_velocities: Series                 # (N, 4)
    applied_torques: Series                  # (N, 4) joint_states effort (what the drives applied)
    commands: Series                         # (N, 4) drive_commands effort
    estimated_pose: Series                   # (N, 3)
    calibration: Series                      # (N, 56) estimates then standard deviations
    trajectories: list[Trajectory] = field(default_factory=list)
    diagnostics: list[tuple[float, str, dict[str, str]]] = field(default_factory=list)
    topics: dict[str, int] = field(default_factory=dict)
    skipped: SkippedMessages = field(default_factory=SkippedMessages)
    recovery: Any = None                     # bag_recover.BagRecovery: read from a recovered copy
    bag_problem: str = ""                    # why the bag was not complete ('' = it was)
    unfinished: bool = False                 # a storage file had no footer: its open chunk is lost

    @property
    def trajectory(self) -> Trajectory | None:
        """The last trajectory received (the one the controller followed at the end)."""
        return self.trajectories[-1] if self.trajectories else None


class SuiteSeriesReader:
    """Collects the report's series from decoded messages; bad ones are skipped and counted.

    Args:
        namespace: the suite's namespace; TOPIC_TYPES' relative names resolve in it.
        mechanism: the robot's (its drive and task names); None: the Crosshead.
    """

    def __init__(self, namespace: str = NAMESPACE, mechanism=None):
        self.mechanism = mechanism
        ns = namespace.rstrip("/")
        self.topic_types = {(name if name.startswith("/") else f"{ns}/{name}"): type_name
                            for name, type_name in TOPIC_TYPES.items()}
        self._handlers = {
            f"{ns}/ground_truth/pose": self._ground_truth,
            f"{ns}/estimated_pose": self._estimated_pose,
            f"{ns}/joint_states": self._joint_states,
            f"{ns}/drive_commands": self._drive_commands,
            f"{ns}/trajectory": self._trajectory,
            f"{ns}/calibration/estimate": self._calibration,
            "/diagnostics": self._diagnostics,
        }
        self.skipped = SkippedMessages()
        self._gt: tuple[list, list] = ([], [])
        self._est: tuple[list, list] = ([], [])
        self._js: tuple[list, list, list, list] = ([], [], [], [])
        self._cmd: tuple[list, list] = ([], [])
        self._cal: tuple[list, list] = ([], [])
        self._trajectories: list[Trajectory] = []
        self._diagnostics: list = []

    def expected_type(self, topic: str) -> str | None:
        """The type the report reads a topic as; None for a topic it does not read."""
        return self.topic_types.get(topic)

    def add(self, topic: str, msg, log_time_ns: int) -> bool:
        """Take one decoded message; returns True if it went into a series.

        A malformed message is counted in :attr:`skipped` and returns False, as does a
        topic the report does not read (not counted).
        """
        handler = self._handlers.get(topic)
        if handler is None:
            return False
        try:
            handler(msg, log_time_ns)
        except InputError as exc:
            self.skipped.add(topic, exc.reason)
            return False
        return True

    def skip(self, topic: str, reason: str) -> None:
        """Count a message skipped before decoding (undecodable, another type, too large)."""
        self.skipped.add(topic, reason)

    # each handler appends only after the whole message was read
    def _ground_truth(self, msg, _log_time_ns):
        t, pose = pose_reading(msg, self.mechanism)
        self._gt[0].append(t)
        self._gt[1].append(pose)

    def _estimated_pose(self, msg, _log_time_ns):
        t, pose = pose_reading(msg, self.mechanism)
        self._est[0].append(t)
        self._est[1].append(pose)

    def _joint_states(self, msg, _log_time_ns):
        for series, value in zip(self._js, joint_state_reading(msg, self.mechanism)):
            series.append(value)

    def _drive_commands(self, msg, _log_time_ns):
        t, effort = drive_command(msg, self.mechanism)
        self._cmd[0].append(t)
        self._cmd[1].append(effort)

    def _trajectory(self, msg, _log_time_ns):
        self._trajectories.append(trajectory_from_message(msg, self.mechanism))

    def _calibration(self, msg, log_time_ns):
        values = calibration_estimate(msg, self.mechanism)
        self._cal[0].append(log_time_ns * 1e-9)
        self._cal[1].append(values)

    def _diagnostics(self, msg, _log_time_ns):
        self._diagnostics.extend(diagnostic_statuses(msg))

    def suite_bag(self, path: Path, topics: dict[str, int]) -> SuiteBag:
        """The series collected so far as a SuiteBag."""
        js_t, js_p, js_v, js_e = self._js
        return SuiteBag(
            path=path,
            ground_truth=Series.from_lists(*self._gt),
            joint_positions=Series.from_lists(js_t, js_p),
            joint_velocities=Series.from_lists(js_t, js_v),
            applied_torques=Series.from_lists(js_t, js_e),
            commands=Series.from_lists(*self._cmd),
            estimated_pose=Series.from_lists(*self._est),
            calibration=Series.from_lists(*self._cal, unique_times=False),
            trajectories=list(self._trajectories), diagnostics=list(self._diagnostics),
            topics=dict(topics), skipped=self.skipped)


# ------------------------------------------------------------------ bags

def read_suite_bag(path: str | Path, namespace: str = NAMESPACE, mechanism=None) -> SuiteBag:
    """Load the suite's topics from a bag directory (or its .mcap file), read with the
    names and sizes of ``mechanism`` (None: the Crosshead).

    An unfinished bag is read from a recovered copy of its complete chunks in a temporary
    folder (so is a bag whose metadata.yaml does not match its files); the bag is not
    modified. The result's ``bag_problem``, ``unfinished`` and ``recovery`` say so.

    Raises:
        BagDataError: not a bag, or a bag that cannot be opened or read.
    """
    from .bag_recover import BagRecoveryError, inspect_bag, recover_bag

    path = Path(path)
    bag_dir = path.parent if path.is_file() else path
    if not (bag_dir / "metadata.yaml").exists() and not list(bag_dir.glob("*.mcap")):
        raise BagDataError(f"{bag_dir} is not a bag directory (no metadata.yaml or .mcap)")
    try:
        inspection = inspect_bag(path)
        if inspection.complete:
            return _read_bag(bag_dir, bag_dir, namespace, mechanism)
        with tempfile.TemporaryDirectory(prefix="crosshead-report-") as tmp:
            recovery = recover_bag(path, output=Path(tmp) / bag_dir.name)
            bag = _read_bag(recovery.output_dir, bag_dir, namespace, mechanism)
    except BagRecoveryError as exc:
        raise BagDataError(f"cannot read bag {bag_dir}: {exc}") from None
    bag.recovery = recovery
    bag.bag_problem = inspection.describe()
    bag.unfinished = bool(inspection.unfinished_files)
    return bag


def _read_bag(source: Path, path: Path, namespace: str, mechanism=None) -> SuiteBag:
    """Read the complete bag at ``source``; the result names ``path``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    series = SuiteSeriesReader(namespace, mechanism)
    topics: dict[str, int] = {}
    store = get_typestore(Stores.ROS2_JAZZY)
    try:
        reader = AnyReader([source], default_typestore=store)
        reader.open()
    except Exception as exc:  # rosbags raises its own hierarchy; say what a user can act on
        raise BagDataError(f"cannot open bag {path}: {exc}") from None
    try:
        for conn, log_time, raw in reader.messages():
            topic = conn.topic
            topics[topic] = topics.get(topic, 0) + 1
            expected = series.expected_type(topic)
            if expected is None:
                continue
            if conn.msgtype != expected:
                series.skip(topic, "wrong_type")
                continue
            if len(raw) > MAX_MESSAGE_BYTES:
                series.skip(topic, "too_large")
                continue
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception:  # noqa: BLE001 - any decoder failure means these bytes are unusable
                series.skip(topic, "undecodable")
                continue
            series.add(topic, msg, log_time)
    except BagDataError:
        raise
    except Exception as exc:  # a damaged chunk inside an indexed bag
        raise BagDataError(f"bag {path} is damaged after {sum(topics.values())} message(s): "
                           f"{exc}") from None
    finally:
        reader.close()
    return series.suite_bag(path, topics)
