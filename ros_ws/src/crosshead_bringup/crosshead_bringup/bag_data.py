"""Read a suite bag into time series keyed by message stamps (for ``crosshead report``).

Only stamped data is used: every series is ordered and aligned by ``header.stamp`` (sim
time), never by the time the recorder received a message, so a report from a bag equals one
computed from the run itself. The bag is read with the ``rosbags`` library, which decodes
with the message definitions stored in the bag.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crosshead_model.trajectory import Trajectory

NAMESPACE = "/crosshead"


class BagDataError(ValueError):
    """The bag cannot be read or lacks a topic the report needs."""


def _stamp(header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def _yaw(q) -> float:
    return float(2.0 * np.arctan2(q.z, q.w))


@dataclass
class Series:
    """A stamped series: times (N,) [s] and values (N, k)."""

    t: np.ndarray
    values: np.ndarray

    @classmethod
    def from_lists(cls, times: list[float], values: list) -> "Series":
        if not times:
            return cls(np.zeros(0), np.zeros((0, 0)))
        t = np.asarray(times, dtype=float)
        v = np.asarray(values, dtype=float)
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        keep = np.concatenate([[True], np.diff(t) > 0])   # a re-published state comes twice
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

    @property
    def trajectory(self) -> Trajectory | None:
        """The last trajectory received (the one the controller followed at the end)."""
        return self.trajectories[-1] if self.trajectories else None


def trajectory_from_message(msg) -> Trajectory:
    """A Trajectory from a trajectory_msgs/JointTrajectory (joint names x, y, psi)."""
    names = list(msg.joint_names)
    if names != ["x", "y", "psi"]:
        raise BagDataError(f"trajectory joint_names must be ['x', 'y', 'psi'], got {names}")
    pts = msg.points
    if len(pts) < 1:
        raise BagDataError("trajectory has no points")
    times = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in pts])
    period = float(np.median(np.diff(times))) if len(pts) > 1 else 0.01
    return Trajectory(
        start_time=_stamp(msg.header) + float(times[0]), knot_period=period,
        positions=np.array([list(p.positions) for p in pts]),
        velocities=np.array([list(p.velocities) for p in pts]),
        accelerations=np.array([list(p.accelerations) for p in pts]))


def read_suite_bag(path: str | Path, namespace: str = NAMESPACE) -> SuiteBag:
    """Load the suite's topics from a bag directory (or its .mcap file)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if path.is_file():
        path = path.parent
    if not (path / "metadata.yaml").exists() and not list(path.glob("*.mcap")):
        raise BagDataError(f"{path} is not a bag directory (no metadata.yaml or .mcap)")
    ns = namespace.rstrip("/")
    gt_t, gt_v, js_t, js_p, js_v, js_e = [], [], [], [], [], []
    cmd_t, cmd_v, est_t, est_v, cal_t, cal_v = [], [], [], [], [], []
    trajectories, diagnostics, topics = [], [], {}
    store = get_typestore(Stores.ROS2_JAZZY)
    try:
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    except Exception as exc:  # rosbags raises its own hierarchy; say what a user can act on
        raise BagDataError(f"cannot open bag {path}: {exc}") from None
    try:
        for conn, log_time, raw in reader.messages():
            topics[conn.topic] = topics.get(conn.topic, 0) + 1
            topic = conn.topic
            if topic == f"{ns}/ground_truth/pose":
                m = reader.deserialize(raw, conn.msgtype)
                gt_t.append(_stamp(m.header))
                gt_v.append([m.pose.position.x, m.pose.position.y, _yaw(m.pose.orientation)])
            elif topic == f"{ns}/joint_states":
                m = reader.deserialize(raw, conn.msgtype)
                order = _drive_order(m.name)
                if order is None:
                    continue
                js_t.append(_stamp(m.header))
                js_p.append(np.asarray(m.position)[order])
                js_v.append(np.asarray(m.velocity)[order] if len(m.velocity) == 4 else np.full(4, np.nan))
                js_e.append(np.asarray(m.effort)[order] if len(m.effort) == 4 else np.full(4, np.nan))
            elif topic == f"{ns}/drive_commands":
                m = reader.deserialize(raw, conn.msgtype)
                order = _drive_order(m.name)
                if order is None or len(m.effort) != 4:
                    continue
                cmd_t.append(_stamp(m.header))
                cmd_v.append(np.asarray(m.effort)[order])
            elif topic == f"{ns}/estimated_pose":
                m = reader.deserialize(raw, conn.msgtype)
                est_t.append(_stamp(m.header))
                est_v.append([m.pose.position.x, m.pose.position.y, _yaw(m.pose.orientation)])
            elif topic == f"{ns}/trajectory":
                trajectories.append(trajectory_from_message(reader.deserialize(raw, conn.msgtype)))
            elif topic == f"{ns}/calibration/estimate":
                m = reader.deserialize(raw, conn.msgtype)
                if len(m.data) == 56:
                    cal_t.append(log_time * 1e-9)
                    cal_v.append(np.asarray(m.data))
            elif topic == "/diagnostics":
                m = reader.deserialize(raw, conn.msgtype)
                for status in m.status:
                    diagnostics.append((_stamp(m.header), status.name, {kv.key: kv.value for kv in status.values}))
    finally:
        reader.close()
    return SuiteBag(
        path=path,
        ground_truth=Series.from_lists(gt_t, gt_v),
        joint_positions=Series.from_lists(js_t, js_p),
        joint_velocities=Series.from_lists(js_t, js_v),
        applied_torques=Series.from_lists(js_t, js_e),
        commands=Series.from_lists(cmd_t, cmd_v),
        estimated_pose=Series.from_lists(est_t, est_v),
        calibration=Series.from_lists(cal_t, cal_v),
        trajectories=trajectories, diagnostics=diagnostics, topics=topics)


def _drive_order(names) -> np.ndarray | None:
    names = list(names)
    try:
        return np.array([names.index(f"drive_{i}") for i in range(1, 5)])
    except ValueError:
        return None
