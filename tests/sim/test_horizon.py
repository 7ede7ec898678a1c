"""Lockstep horizons: the sim holds a stepped state until every node of horizon_nodes lets
it go (its lockstep/horizon is past the state's stamp), and stops waiting for a node that
does not move on within horizon_timeout."""
import time

import pytest
from builtin_interfaces.msg import Time
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from crosshead_ros.conversions import stamp_to_ns
from crosshead_sim.lockstep import HorizonGate
from crosshead_sim.sim_node import SimNode
from ros_helpers import executor_for, spin_until

TS_NS = 2_000_000
NAMES = ["drive_1", "drive_2", "drive_3", "drive_4"]


def test_gate_holds_a_stamp_at_or_past_the_smallest_horizon():
    gate = HorizonGate(("a", "b"), timeout=1.0)
    assert gate.blocking(0) == ["a", "b"]                  # nothing heard yet: hold
    gate.update("a", 10)
    gate.update("b", 6)
    assert gate.allows(5, now=0.0)
    assert not gate.allows(6, now=0.0) and gate.blocking(6) == ["b"]
    assert not gate.update("c", 100)                       # not waited for
    gate.update("b", 20)
    assert not gate.allows(10, now=0.5) and gate.blocking(10) == ["a"]
    gate.update("a", 11)
    assert gate.allows(10, now=0.75)
    assert gate.holds == 1 and gate.held_wall == pytest.approx(0.75)     # one hold, from 0 to 0.75 s


def test_gate_stops_waiting_for_a_node_after_the_timeout():
    gate = HorizonGate(("a",), timeout=1.0)
    assert not gate.allows(0, now=5.0)
    assert gate.expire(0, now=5.5) == []
    assert gate.expire(0, now=6.0) == ["a"] and gate.timeouts == 1
    assert gate.allows(10**12, now=6.0)                     # no longer waited for


class Horizons(Node):
    """Plays a horizon node and the controller: answers every state with zero torque."""

    def __init__(self, ctx):
        super().__init__("probe", context=ctx)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.stamps = []
        self.create_subscription(JointState, "joint_states", self._on_state, qos)
        self.commands = self.create_publisher(JointState, "drive_commands", qos)
        self.horizon = self.create_publisher(Header, "lockstep/horizon", QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def _on_state(self, msg):
        stamp = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        if stamp not in self.stamps:
            self.stamps.append(stamp)
        cmd = JointState()
        cmd.header.stamp = msg.header.stamp
        cmd.name = NAMES
        cmd.effort = [0.0] * 4
        self.commands.publish(cmd)

    def let_go_before(self, stamp_ns, name="gatekeeper"):
        self.horizon.publish(Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=name))


def _sim(ctx, **params):
    params = {"command_timeout": 0.05, "diagnostics_period": 60.0, "publish_markers": False,
              "horizon_nodes": ["gatekeeper"], **params}
    return SimNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def _spin_for(ex, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)


def test_the_sim_holds_each_state_until_the_horizon_has_passed_it(ros_context):
    probe = Horizons(ros_context)
    sim = _sim(ros_context)
    with executor_for(ros_context, sim, probe) as ex:
        _spin_for(ex, 1.0)
        assert probe.stamps == []                           # no horizon yet: not even state 0
        probe.let_go_before(10 * TS_NS)
        assert spin_until(ex, lambda: probe.stamps[-1:] == [9 * TS_NS], 10.0)
        _spin_for(ex, 0.5)
        assert probe.stamps == [k * TS_NS for k in range(10)]   # state 10 waits, none re-published twice
        assert sim.step == 10 and sim.horizon.blocking(sim.step * TS_NS) == ["gatekeeper"]
        probe.let_go_before(25 * TS_NS)
        assert spin_until(ex, lambda: probe.stamps[-1:] == [24 * TS_NS], 10.0)
        _spin_for(ex, 0.3)
        assert probe.stamps == [k * TS_NS for k in range(25)]
        assert sim.diagnostic_values()["horizon_holds"] == 3


def test_the_sim_stops_waiting_for_a_silent_horizon_node(ros_context):
    probe = Horizons(ros_context)
    sim = _sim(ros_context, horizon_timeout=0.5)
    with executor_for(ros_context, sim, probe) as ex:
        probe.let_go_before(5 * TS_NS)
        assert spin_until(ex, lambda: len(probe.stamps) >= 5, 10.0)
        assert spin_until(ex, lambda: len(probe.stamps) >= 50, 10.0)     # past the timeout: on it goes
        values = sim.diagnostic_values()
        assert values["horizon_timeouts"] == 1 and values["holding_for"] == ""


def test_other_nodes_horizons_do_not_hold_the_sim(ros_context):
    probe = Horizons(ros_context)
    sim = _sim(ros_context)
    with executor_for(ros_context, sim, probe) as ex:
        probe.let_go_before(3 * TS_NS, name="someone_else")
        probe.let_go_before(8 * TS_NS)
        assert spin_until(ex, lambda: probe.stamps[-1:] == [7 * TS_NS], 10.0)
        _spin_for(ex, 0.3)
        assert len(probe.stamps) == 8


def test_a_horizon_never_goes_back():
    gate = HorizonGate(("a",), timeout=1.0)
    gate.update("a", 100)
    assert not gate.update("a", 50) and gate.refused == 1     # a step back would hold for nothing
    assert gate.allows(99, now=0.0)
