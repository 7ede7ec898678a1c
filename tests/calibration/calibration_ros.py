"""Helpers of the calibration node tests: a fake target node, a probe, stamped readings and a
feeder that publishes them (as fast as possible, or with random pauses)."""

import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

import ros_helpers
from crosshead_model.geometry import DRIVE_NAMES, GEOMETRY_FIELDS, load_robot

TS_NS = 2_000_000
#: Published but not yet taken by the node, at most (its reader keeps 2000).
MAX_OUTSTANDING = 1500


class FakeTarget:
    """A node declaring geometry.* and geometry_apply_time, as the controller and planner do;
    records every set call as {name: value}. ``model``: whose geometry.* (default: the
    Crosshead's default robot)."""

    def __init__(self, name, context, *, refuse=None, model=None):
        self.refuse = refuse
        self.node = rclpy.create_node(name, context=context)
        if model is None:
            params = load_robot().geometry.to_parameters()
        else:
            from crosshead_model.mechanism import mechanism_of
            params = mechanism_of(model).geometry_parameters(model)
        for key, value in params.items():
            self.node.declare_parameter(key, value)
        self.node.declare_parameter("geometry_apply_time", 0.0)
        self.calls = []
        self.node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params):
        self.calls.append({p.name: p.value for p in params})
        if self.refuse:
            return SetParametersResult(successful=False, reason=self.refuse)
        return SetParametersResult(successful=True)

    def geometry_vector(self):
        return np.concatenate([self.node.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS])


def joint_state(angles, stamp_ns=0, names=DRIVE_NAMES):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.name = list(names)
    msg.position = [float(a) for a in angles]
    return msg


def scenario_messages(readings, start_ns=0):
    """One JointState per reading, stamped every 2 ms from start_ns."""
    return [joint_state(a, start_ns + TS_NS * k) for k, a in enumerate(readings)]


class Probe:
    """Publishes joint_states (reliable, deep) and records estimates and /diagnostics."""

    def __init__(self, context, name="probe"):
        self.node = rclpy.create_node(name, context=context)
        self.estimates, self.diagnostics = [], []
        deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Float64MultiArray, "calibration/estimate", self.estimates.append, deep)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, deep)
        self.pub = self.node.create_publisher(JointState, "joint_states",
                                              QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))

    def status(self):
        """The calibration node's latest status and its values (other nodes publish /diagnostics too)."""
        mine = [st for msg in self.diagnostics for st in msg.status if st.name.startswith("calibration_node")]
        status = mine[-1]
        return status, {kv.key: kv.value for kv in status.values}


def feed(executor, node, publisher, messages, *, rng=None, timeout=60.0):
    """Publish messages in order, never more than MAX_OUTSTANDING ahead of what the node took.

    Without rng, as fast as possible; with rng, in bursts of random size with random spins
    and sleeps between them. Returns when the node has taken every message (or on timeout).
    """
    base = node.session.counters["joint_states"]
    sent = 0
    deadline = time.monotonic() + timeout
    while sent < len(messages) and time.monotonic() < deadline:
        room = MAX_OUTSTANDING - (sent - (node.session.counters["joint_states"] - base))
        burst = room if rng is None else min(room, int(rng.integers(1, 300)))
        for msg in messages[sent:sent + max(burst, 0)]:
            publisher.publish(msg)
            sent += 1
        if rng is None:
            executor.spin_once(timeout_sec=0.001)
        else:
            for _ in range(int(rng.integers(0, 20))):
                executor.spin_once(timeout_sec=0.001)
            time.sleep(float(rng.uniform(0.0, 0.01)))
    return ros_helpers.spin_until(executor, lambda: node.session.counters["joint_states"] - base >= len(messages),
                                  timeout_sec=max(deadline - time.monotonic(), 1.0), step_sec=0.005)
