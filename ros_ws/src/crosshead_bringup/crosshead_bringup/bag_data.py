"""Read a suite bag into time series keyed by message stamps (for ``crosshead report``).

Only stamped data is used: every series is ordered and aligned by ``header.stamp`` (sim
time), never by the time the recorder received a message, so a report from a bag equals one
computed from the run itself. The bag is read with the ``rosbags`` library, which decodes
with the message definitions stored in the bag.

Whatever else was on the domain was recorded too, so a message the report cannot use is
skipped and counted per topic and reason (:class:`SkippedMessages`), never fatal: wrong,
missing or duplicate names, wrong array lengths, infinity (or NaN where a number is needed),
a malformed stamp, a trajectory without points, with too many or with unequally spaced
knots, bytes that do not decode as the topic's type, a message of another type, or one
larger than :data:`MAX_MESSAGE_BYTES`. A NaN position, velocity or effort in joint_states is
valid: "no reading from that drive" (DESIGN §10); it stays NaN in the series. The readers
(:func:`joint_state_reading`, :func:`drive_command`, :func:`pose_reading`,
:func:`trajectory_from_message`, :func:`calibration_estimate`, :func:`diagnostic_statuses`)
take any object with the message's field names and raise only :class:`MalformedMessage`.

An unfinished bag (its recorder was killed) is read from a recovered copy in a temporary
folder (:mod:`crosshead_bringup.bag_recover`); the bag itself is left as it is, and
:attr:`SuiteBag.recovery` says what was read.
"""
from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crosshead_controller.messages import KNOT_LIMITS, MAX_DRIVE_ANGLE, MAX_DRIVE_RATE, MAX_EFFORT
from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.trajectory import Trajectory, TrajectoryError

NAMESPACE = "/crosshead"
#: Trajectory axis names (DESIGN §3), any order in a message.
AXIS_NAMES = ("x", "y", "psi")
#: A serialized message above this size is skipped undecoded [bytes].
MAX_MESSAGE_BYTES = 64 << 20
#: A trajectory with more knots is skipped (400 s at the default 2 ms knots).
MAX_TRAJECTORY_POINTS = 200_000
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

_MAX_STAMP_SEC = 2**63


class BagDataError(ValueError):
    """The bag cannot be read or lacks a topic the report needs."""


class MalformedMessage(BagDataError):
    """One message the report cannot use.

    Attributes:
        reason: a short label the skip is counted under, e.g. 'joint names'.
    """

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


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


# ------------------------------------------------------------------ field checks

def _integer(value, reason: str, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise MalformedMessage(reason, f"{name} must be an integer, got {value!r:.40}")
    return int(value)


def _seconds(time, reason: str) -> float:
    """A builtin_interfaces Time or Duration -> seconds; sec an integer, nanosec 0 .. 1e9 - 1."""
    sec = _integer(time.sec, reason, "sec")
    nanosec = _integer(time.nanosec, reason, "nanosec")
    if not 0 <= nanosec < 1_000_000_000:
        raise MalformedMessage(reason, f"nanosec must be in 0 .. 999999999, got {nanosec}")
    if abs(sec) >= _MAX_STAMP_SEC:
        raise MalformedMessage(reason, f"sec {sec} is out of range")
    return sec + 1e-9 * nanosec


def stamp_seconds(header) -> float:
    """A std_msgs/Header's stamp in seconds.

    Raises:
        MalformedMessage: 'stamp' when sec or nanosec is not an integer or out of range.
    """
    return _seconds(header.stamp, "stamp")


def _numbers(values, name: str, sizes: tuple[int, ...], *, allow_nan: bool = False,
             limit: float = math.inf) -> np.ndarray:
    """A 1-D float array of one of ``sizes`` entries; infinity (and NaN unless allowed) and
    magnitudes above ``limit`` refused."""
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise MalformedMessage(f"{name} not numbers", f"got {values!r:.60}") from None
    if array.ndim != 1 or array.size not in sizes:
        raise MalformedMessage(f"{name} length", f"expected {' or '.join(map(str, sizes))} "
                                                 f"entries, got shape {array.shape}")
    bad = np.isinf(array) if allow_nan else ~np.isfinite(array)
    if np.any(bad):
        raise MalformedMessage(f"non-finite {name}", f"got {array.tolist()!r:.80}")
    if np.any(np.abs(array[np.isfinite(array)]) > limit):
        raise MalformedMessage(f"{name} out of range", f"|value| must be at most {limit:g}, "
                                                       f"got {array.tolist()!r:.80}")
    return array


def _order(names, expected: tuple[str, ...], reason: str) -> np.ndarray:
    """Indices that put ``names`` into the order of ``expected`` (each name exactly once)."""
    try:
        names = list(names)
    except TypeError:
        raise MalformedMessage(reason, f"not a list: {names!r:.40}") from None
    if (len(names) != len(expected) or not all(isinstance(n, str) for n in names)
            or sorted(names) != sorted(expected)):
        raise MalformedMessage(reason, f"must be {', '.join(expected)} once each, "
                                       f"got {names[:8]!r:.80}")
    return np.array([names.index(n) for n in expected])


# ------------------------------------------------------------------ message readers

def joint_state_reading(msg) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A sensor_msgs/JointState of the drives, in drive order.

    Returns:
        (stamp [s], positions (4,) [rad], velocities (4,) [rad/s], efforts (4,) [N m]);
        NaN where a drive gave no reading; an empty velocity or effort array gives NaN x 4.

    Raises:
        MalformedMessage: stamp, names (drive_1..drive_4 once each, any order), lengths
            (position 4, velocity and effort 0 or 4), an infinite value.
    """
    t = stamp_seconds(msg.header)
    order = _order(msg.name, DRIVE_NAMES, "joint names")
    position = _numbers(msg.position, "position", (4,), allow_nan=True, limit=MAX_DRIVE_ANGLE)
    velocity = _numbers(msg.velocity, "velocity", (0, 4), allow_nan=True, limit=MAX_DRIVE_RATE)
    effort = _numbers(msg.effort, "effort", (0, 4), allow_nan=True, limit=MAX_EFFORT)
    missing = np.full(4, np.nan)
    return (t, position[order], velocity[order] if velocity.size else missing,
            effort[order] if effort.size else missing)


def drive_command(msg) -> tuple[float, np.ndarray]:
    """A drive_commands JointState: (stamp [s], torques (4,) [N m] in drive order).

    Raises:
        MalformedMessage: stamp, names, an effort array that is not 4 finite numbers.
    """
    t = stamp_seconds(msg.header)
    order = _order(msg.name, DRIVE_NAMES, "joint names")
    return t, _numbers(msg.effort, "effort", (4,), limit=MAX_EFFORT)[order]


def pose_reading(msg) -> tuple[float, np.ndarray]:
    """A geometry_msgs/PoseStamped of the platform: (stamp [s], (x, y, psi) [m, m, rad]).

    psi = 2 atan2(q_z, q_w), which needs no normalised quaternion.

    Raises:
        MalformedMessage: stamp, a non-finite position or quaternion, a quaternion with
            q_z = q_w = 0 (no rotation about z to read).
    """
    t = stamp_seconds(msg.header)
    position, orientation = msg.pose.position, msg.pose.orientation
    x, y = _numbers([position.x, position.y], "position", (2,), limit=KNOT_LIMITS["positions"])
    q = _numbers([orientation.x, orientation.y, orientation.z, orientation.w],
                 "orientation", (4,))
    if q[2] == 0.0 and q[3] == 0.0:
        raise MalformedMessage("orientation", f"quaternion {q.tolist()} has no rotation about z")
    return t, np.array([x, y, float(2.0 * np.arctan2(q[2], q[3]))])


def _knot_array(points, name: str, order: np.ndarray) -> np.ndarray:
    """(N, 3) values of one field of every trajectory point, in x, y, psi order."""
    rows: list = []
    try:
        rows = [getattr(point, name) for point in points]
        array = np.asarray(rows, dtype=float)
    except (TypeError, ValueError, OverflowError):
        try:
            lengths = sorted({len(row) for row in rows})
        except TypeError:
            lengths = []
        if len(lengths) > 1 or (lengths and lengths[0] != 3):
            raise MalformedMessage(f"{name} length", f"points have {lengths} entries, "
                                                     "expected 3") from None
        raise MalformedMessage(f"{name} not numbers") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise MalformedMessage(f"{name} length", f"expected 3 per point, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise MalformedMessage(f"non-finite {name}")
    if np.any(np.abs(array) > KNOT_LIMITS[name]):
        raise MalformedMessage(f"{name} out of range", f"|value| must be at most {KNOT_LIMITS[name]:g}")
    return array[:, order]


def trajectory_from_message(msg) -> Trajectory:
    """A Trajectory from a trajectory_msgs/JointTrajectory (joint names x, y, psi in any order).

    The start time is header.stamp plus the first point's time_from_start; the knot period
    is the spacing of time_from_start, which must be equal to 1 us.

    Raises:
        MalformedMessage: stamp, names, no points or more than MAX_TRAJECTORY_POINTS,
            positions/velocities/accelerations not 3 finite numbers per point,
            time_from_start malformed, decreasing or unequally spaced.
    """
    start_stamp = stamp_seconds(msg.header)
    order = _order(msg.joint_names, AXIS_NAMES, "axis names")
    try:
        points = list(msg.points)
    except TypeError:
        raise MalformedMessage("points", "not a list") from None
    if not points:
        raise MalformedMessage("no points")
    if len(points) > MAX_TRAJECTORY_POINTS:
        raise MalformedMessage("too many points", f"{len(points)} > {MAX_TRAJECTORY_POINTS}")
    try:
        times = np.array([_seconds(point.time_from_start, "time_from_start") for point in points])
        positions, velocities, accelerations = (_knot_array(points, name, order) for name in
                                                ("positions", "velocities", "accelerations"))
    except AttributeError:
        raise MalformedMessage("points", "not trajectory points") from None
    if len(points) > 1:
        steps = np.diff(times)
        period = float(np.median(steps))
        if np.any(steps <= 0.0) or np.max(np.abs(steps - period)) > 1e-6:
            raise MalformedMessage("knot spacing", f"time_from_start steps from {steps.min():.9f}"
                                                   f" to {steps.max():.9f} s")
    else:
        period = 0.01
    try:
        return Trajectory(start_time=start_stamp + float(times[0]), knot_period=period,
                          positions=positions, velocities=velocities,
                          accelerations=accelerations)
    except TrajectoryError as exc:
        raise MalformedMessage("trajectory", str(exc)) from None


def calibration_estimate(msg) -> np.ndarray:
    """A calibration/estimate Float64MultiArray: (56,) 28 parameters, then their std devs.

    Raises:
        MalformedMessage: not 56 finite numbers.
    """
    return _numbers(msg.data, "data", (CALIBRATION_VALUES,))


def diagnostic_statuses(msg) -> list[tuple[float, str, dict[str, str]]]:
    """The statuses of a diagnostic_msgs/DiagnosticArray: [(stamp [s], name, {key: value})].

    Raises:
        MalformedMessage: stamp, a name, key or value that is not a string.
    """
    t = stamp_seconds(msg.header)
    out = []
    try:
        for status in msg.status:
            name = status.name
            values = {kv.key: kv.value for kv in status.values}
            if not isinstance(name, str) or not all(isinstance(k, str) and isinstance(v, str)
                                                    for k, v in values.items()):
                raise MalformedMessage("status", "name, keys and values must be strings")
            out.append((t, name, values))
    except (TypeError, AttributeError) as exc:  # not statuses, not key-value pairs
        raise MalformedMessage("status", str(exc)) from None
    return out


# ------------------------------------------------------------------ series

@dataclass
class Series:
    """A stamped series: times (N,) [s] and values (N, k)."""

    t: np.ndarray
    values: np.ndarray

    @classmethod
    def from_lists(cls, times: list[float], values: list, *, unique_times: bool = True) -> "Series":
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
    """

    def __init__(self, namespace: str = NAMESPACE):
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
        except MalformedMessage as exc:
            self.skipped.add(topic, exc.reason)
            return False
        return True

    def skip(self, topic: str, reason: str) -> None:
        """Count a message skipped before decoding (undecodable, another type, too large)."""
        self.skipped.add(topic, reason)

    # each handler appends only after the whole message was read
    def _ground_truth(self, msg, _log_time_ns):
        t, pose = pose_reading(msg)
        self._gt[0].append(t)
        self._gt[1].append(pose)

    def _estimated_pose(self, msg, _log_time_ns):
        t, pose = pose_reading(msg)
        self._est[0].append(t)
        self._est[1].append(pose)

    def _joint_states(self, msg, _log_time_ns):
        for series, value in zip(self._js, joint_state_reading(msg)):
            series.append(value)

    def _drive_commands(self, msg, _log_time_ns):
        t, effort = drive_command(msg)
        self._cmd[0].append(t)
        self._cmd[1].append(effort)

    def _trajectory(self, msg, _log_time_ns):
        self._trajectories.append(trajectory_from_message(msg))

    def _calibration(self, msg, log_time_ns):
        values = calibration_estimate(msg)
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

def read_suite_bag(path: str | Path, namespace: str = NAMESPACE) -> SuiteBag:
    """Load the suite's topics from a bag directory (or its .mcap file).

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
            return _read_bag(bag_dir, bag_dir, namespace)
        with tempfile.TemporaryDirectory(prefix="crosshead-report-") as tmp:
            recovery = recover_bag(path, output=Path(tmp) / bag_dir.name)
            bag = _read_bag(recovery.output_dir, bag_dir, namespace)
    except BagRecoveryError as exc:
        raise BagDataError(f"cannot read bag {bag_dir}: {exc}") from None
    bag.recovery = recovery
    bag.bag_problem = inspection.describe()
    bag.unfinished = bool(inspection.unfinished_files)
    return bag


def _read_bag(source: Path, path: Path, namespace: str) -> SuiteBag:
    """Read the complete bag at ``source``; the result names ``path``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    series = SuiteSeriesReader(namespace)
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
                series.skip(topic, f"type {conn.msgtype}")
                continue
            if len(raw) > MAX_MESSAGE_BYTES:
                series.skip(topic, "too large")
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
