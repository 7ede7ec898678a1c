"""A scripted lockstep driver: answers every joint_states with torques from a profile.

For tests, benchmarks and the suite's first main job: it plays the controller's part of the
lockstep protocol (DESIGN §3) without any control, answering each state once, from the
state callback, stamped with the state's stamp and using that stamp as "now".
"""
from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from crosshead_model.geometry import DRIVE_NAMES
from crosshead_ros.conversions import stamp_to_ns


def default_profile(t: float) -> np.ndarray:
    """A smooth torque pattern [N m] (cosines: the platform swings about its start)."""
    return np.array([0.8 * np.cos(9.0 * t), 0.6 * np.cos(13.0 * t + 1.0), -0.7 * np.cos(7.0 * t),
                     0.3 * np.cos(17.0 * t)])


class TorqueDriver(Node):
    """Answers ``joint_states`` on ``drive_commands`` with ``profile(t_k)`` plus a drive-space PD.

    The PD (``kp``, ``kd``) about the first encoder readings keeps a long run inside the
    workspace; kp = kd = 0 sends the profile alone.

    Args:
        profile: t [s] -> torques (4,) [N m].
        kp: stiffness [N m/rad]; kd: damping [N m s/rad].
        max_steps: stop answering after this many answers (None: never).
        names: the drive names of the commands (default the Crosshead's).
        node_name, **node_kwargs: passed to rclpy's Node.

    Attributes:
        states: (stamp_ns, positions, velocities, efforts) of every state received, in order.
        answered: stamps answered, in order; sent: the torques sent for each, (4,) each.
        round_trips: wall time [s] from sending an answer to receiving the next state.
    """

    def __init__(self, profile: Callable[[float], np.ndarray] = default_profile, *, kp: float = 20.0,
                 kd: float = 0.5, max_steps: int | None = None, names=DRIVE_NAMES,
                 node_name: str = "torque_driver", **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        self.profile = profile
        self.kp, self.kd = kp, kd
        self.max_steps = max_steps
        self.states: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.answered: list[int] = []
        self.sent: list[np.ndarray] = []
        self.round_trips: list[float] = []
        self._hold: np.ndarray | None = None
        self._sent_at: float | None = None
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._command = JointState()
        self._command.name = list(names)
        self.pub = self.create_publisher(JointState, "drive_commands", qos)
        self.create_subscription(JointState, "joint_states", self._on_state, qos)

    def _on_state(self, msg: JointState) -> None:
        now = time.perf_counter()
        stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        positions, velocities = np.array(msg.position), np.array(msg.velocity)
        self.states.append((stamp_ns, positions, velocities, np.array(msg.effort)))
        if self.answered and stamp_ns == self.answered[-1]:
            return      # a re-publish of a state already answered: answer each state once
        if self.max_steps is not None and len(self.answered) >= self.max_steps:
            return
        if self._sent_at is not None:
            self.round_trips.append(now - self._sent_at)
        if self._hold is None:
            self._hold = positions
        torques = np.asarray(self.profile(stamp_ns * 1e-9), dtype=float) \
            - self.kp * (positions - self._hold) - self.kd * velocities
        self._command.header.stamp = msg.header.stamp
        self._command.effort = [float(v) for v in torques]
        self._sent_at = time.perf_counter()
        self.pub.publish(self._command)
        self.answered.append(stamp_ns)
        self.sent.append(torques)
