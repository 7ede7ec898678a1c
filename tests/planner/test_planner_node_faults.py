"""The planner node follows the controller's per-drive statuses: a drive torque fault re-times
the rest of the running trajectory for the drives left; an encoder fault or another node's
diagnostics change nothing."""
from __future__ import annotations

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from trajectory_msgs.msg import JointTrajectory

from crosshead_model import load_robot
from crosshead_planner.planner_node import PlannerNode
from crosshead_planner.retime import retime_after_fault
from crosshead_ros import diagnostics as diag
from crosshead_ros.conversions import time_msg
from ros_helpers import executor_for, next_domain_id, ros_context, spin_until

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
NAMES = ("drive_1", "drive_2", "drive_3", "drive_4")
NOW = 1.1


@pytest.fixture
def context():
    with ros_context(next_domain_id()) as ctx:
        yield ctx


def _statuses(node, failed=None, kind="torque_loss", encoder=None):
    out = [diag.status(node, "control", "ok", "running", {})]
    for i, name in enumerate(NAMES):
        values = {"encoder": "left out" if i == encoder else "in use",
                  "drive": "commanded zero" if i == failed else "in use"}
        if i in (failed, encoder):
            values.update({"kind": kind, "time_detected": f"{NOW - 0.02:.6f}"})
        out.append(diag.status(node, name, "error" if i in (failed, encoder) else "ok", "", values))
    msg = DiagnosticArray()
    msg.status = out
    return msg


def _stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _probe(context, executor):
    """A node beside the planner that keeps its trajectories and publishes on /diagnostics."""
    probe = rclpy.create_node("probe", context=context)
    executor.add_node(probe)
    trajectories = []
    probe.create_subscription(JointTrajectory, "trajectory", trajectories.append, LATCHED)
    diagnostics = probe.create_publisher(DiagnosticArray, "/diagnostics", 10)
    assert spin_until(executor, lambda: trajectories, timeout_sec=10.0)
    return probe, trajectories, diagnostics


def test_a_drive_fault_retimes_the_rest_and_other_news_does_not(context):
    planner = PlannerNode(context=context, parameter_overrides=[
        Parameter("scenario", value="stadium_fast"), Parameter("use_sim_time", value=True)])
    with executor_for(context, planner) as executor:
        probe, trajectories, diagnostics = _probe(context, executor)
        clock = probe.create_publisher(Clock, "/clock", 10)
        old = planner.result.trajectory
        tick = Clock(clock=time_msg(NOW))

        def clock_is_set():
            clock.publish(tick)
            return planner.get_clock().now().nanoseconds == int(round(NOW * 1e9))
        assert spin_until(executor, clock_is_set, timeout_sec=10.0)

        # news that is no drive torque fault: another node's statuses, an encoder fault
        diagnostics.publish(_statuses("sim_node", failed=1))
        diagnostics.publish(_statuses("controller_node", encoder=2, kind="encoder_jump"))
        spin_until(executor, lambda: len(trajectories) > 1, timeout_sec=0.5)
        assert len(trajectories) == 1

        # stamped with the state that showed it, 10 ms before the planner's clock: the switch
        # follows that stamp
        shown = NOW - 0.01
        fault = _statuses("controller_node", failed=1)
        fault.header.stamp = time_msg(shown)
        diagnostics.publish(fault)
        assert spin_until(executor, lambda: len(trajectories) == 2, timeout_sec=10.0)
        msg = trajectories[1]
        expected = retime_after_fault(old, load_robot(), np.array([True, False, True, True]), shown, period=0.002)
        assert expected is not None
        assert abs(_stamp(msg) - expected.switch_time) < 1e-9
        assert shown + 0.04 - 1e-9 <= _stamp(msg) < shown + 0.04 + old.knot_period
        np.testing.assert_allclose(np.array([p.positions for p in msg.points]), expected.trajectory.positions,
                                   atol=1e-12)
        np.testing.assert_allclose(np.array([p.velocities for p in msg.points]), expected.trajectory.velocities,
                                   atol=1e-12)
        # the same statuses again change nothing
        diagnostics.publish(_statuses("controller_node", failed=1))
        spin_until(executor, lambda: len(trajectories) > 2, timeout_sec=0.5)
        assert len(trajectories) == 2
        assert planner.retimed is not None and 0.3 < planner.retimed.time_scale < 0.95
        probe.destroy_node()
    planner.destroy_node()


def test_retime_on_fault_off_leaves_the_trajectory(context):
    planner = PlannerNode(context=context, parameter_overrides=[
        Parameter("scenario", value="stadium_fast"), Parameter("retime_on_fault", value=False)])
    with executor_for(context, planner) as executor:
        probe, trajectories, diagnostics = _probe(context, executor)
        diagnostics.publish(_statuses("controller_node", failed=0))
        spin_until(executor, lambda: planner.in_use is not None, timeout_sec=5.0)
        assert planner.in_use is not None and not planner.in_use[0]
        assert len(trajectories) == 1 and planner.retimed is None
        probe.destroy_node()
    planner.destroy_node()
