"""The controller node in-process: one answer per joint state with its stamp, bad input
counted, parameters validated, estop and reset, trajectory following through messages.

Every test has its own rclpy Context on a domain of its own (ros_helpers.next_domain_id).
"""
import math

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from crosshead_controller.controller_node import ControllerNode
from crosshead_model.geometry import DRIVE_NAMES, load_robot
from crosshead_model.kinematics import drive_angles
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_model.trajectory import Trajectory
from crosshead_ros.conversions import trajectory_to_msg
from ros_helpers import executor_for, next_domain_id, ros_context, spin_until


@pytest.fixture
def ctx():
    with ros_context(next_domain_id()) as context:
        yield context


@pytest.fixture
def graph(ctx):
    """A controller node and a probe node (publishers of states/trajectory, command sink)."""
    node = ControllerNode(context=ctx, parameter_overrides=[Parameter("diagnostics_period", value=0.1)])
    probe = rclpy.create_node("probe", context=ctx)
    commands = []
    probe.create_subscription(JointState, "drive_commands", commands.append, 50)
    states = probe.create_publisher(JointState, "joint_states", 50)
    with executor_for(ctx, node, probe) as executor:
        # wait for discovery both ways
        assert spin_until(executor, lambda: states.get_subscription_count() > 0
                          and probe.count_publishers("drive_commands") > 0, timeout_sec=10.0)
        yield node, probe, states, commands, executor


def _state(stamp_ns, positions, velocities=(0.0, 0.0, 0.0, 0.0), names=DRIVE_NAMES):
    msg = JointState()
    msg.header.stamp = Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    msg.name = list(names)
    msg.position = [float(v) for v in positions]
    msg.velocity = [float(v) for v in velocities]
    return msg


def test_answers_each_state_once_with_its_stamp(graph):
    node, probe, states, commands, executor = graph
    phi = drive_angles(load_robot().geometry, (0.0, 0.0, 0.0))
    stamps = [2_000_000 * k for k in range(1, 11)]
    for s in stamps:
        states.publish(_state(s, phi))
        assert spin_until(executor, lambda: len(commands) >= stamps.index(s) + 1, timeout_sec=5.0)
    spin_until(executor, lambda: False, timeout_sec=0.2)
    got = [c.header.stamp.sec * 10**9 + c.header.stamp.nanosec for c in commands]
    assert got == stamps
    assert all(list(c.name) == list(DRIVE_NAMES) and len(c.effort) == 4 for c in commands)
    assert node.answered == len(stamps)


def test_bad_input_is_dropped_and_counted(graph):
    node, probe, states, commands, executor = graph
    phi = drive_angles(load_robot().geometry, (0.0, 0.0, 0.0))
    bad = [
        _state(2_000_000, phi[:3]),                                         # wrong length
        _state(4_000_000, [math.inf, *phi[1:]]),                            # inf (NaN is a missing reading)
        _state(6_000_000, phi, names=("a", "b", "c", "d")),                 # wrong names
    ]
    for msg in bad:
        states.publish(msg)
    assert spin_until(executor, lambda: node.refused["joint_states"] >= 3, timeout_sec=5.0)
    states.publish(_state(8_000_000, phi))
    assert spin_until(executor, lambda: len(commands) >= 1, timeout_sec=5.0)
    assert len(commands) == 1     # only the good state was answered
    status = node.diagnostics_status()
    values = {kv.key: kv.value for kv in status.values}
    assert values["refused_joint_states"] == "3"
    # a malformed trajectory is refused too, with the node still running
    traj = JointTrajectory()
    traj.joint_names = ["x", "y"]
    probe_pub = probe.create_publisher(JointTrajectory, "trajectory", rclpy.qos.QoSProfile(
        depth=1, durability=rclpy.qos.DurabilityPolicy.TRANSIENT_LOCAL))
    assert spin_until(executor, lambda: probe_pub.get_subscription_count() > 0, timeout_sec=5.0)
    probe_pub.publish(traj)
    assert spin_until(executor, lambda: node.refused["trajectory"] >= 1, timeout_sec=5.0)


def test_estop_gives_zero_torque_until_reset(graph):
    node, probe, states, commands, executor = graph
    g = load_robot().geometry
    # an off-set reading: the hold pose is the first pose, so push later states away from it
    phi0 = drive_angles(g, (0.0, 0.0, 0.0))
    phi1 = drive_angles(g, (0.002, 0.0, 0.0))
    states.publish(_state(2_000_000, phi0))
    assert spin_until(executor, lambda: len(commands) >= 1, timeout_sec=5.0)
    states.publish(_state(4_000_000, phi1))
    assert spin_until(executor, lambda: len(commands) >= 2, timeout_sec=5.0)
    assert np.max(np.abs(commands[-1].effort)) > 0.1          # the controller pushes back
    client = probe.create_client(Trigger, "estop")
    assert client.wait_for_service(timeout_sec=5.0)
    fut = client.call_async(Trigger.Request())
    assert spin_until(executor, fut.done, timeout_sec=5.0) and fut.result().success
    states.publish(_state(6_000_000, phi1))
    assert spin_until(executor, lambda: len(commands) >= 3, timeout_sec=5.0)
    assert np.all(np.asarray(commands[-1].effort) == 0.0)
    assert node.diagnostics_status().level == DiagnosticStatus.ERROR
    reset = probe.create_client(Trigger, "reset")
    assert reset.wait_for_service(timeout_sec=5.0)
    fut = reset.call_async(Trigger.Request())
    assert spin_until(executor, fut.done, timeout_sec=5.0) and fut.result().success
    states.publish(_state(8_000_000, phi1))
    assert spin_until(executor, lambda: len(commands) >= 4, timeout_sec=5.0)
    # after reset it holds the pose it is at: it starts from zero torque, no jump back
    assert np.max(np.abs(commands[-1].effort)) < 0.05


def test_parameters_are_validated(graph):
    node, probe, states, commands, executor = graph
    bad = node.set_parameters([Parameter("strategy", value="nonsense")])[0]
    assert not bad.successful and "strategy must be one of" in bad.reason
    bad = node.set_parameters([Parameter("antibacklash_sign", value=[1.0, 2.0, 1.0, -1.0])])[0]
    assert not bad.successful and "+1 or -1" in bad.reason
    bad = node.set_parameters([Parameter("gains.idc.kp", value=[1.0, 2.0])])[0]
    assert not bad.successful and "3 entries" in bad.reason
    bad = node.set_parameters([Parameter("geometry.outer_length", value=[0.3, 0.3, -0.3, 0.3])])[0]
    assert not bad.successful and "outer_length" in bad.reason
    good = node.set_parameters([Parameter("strategy", value="pid_cartesian")])[0]
    assert good.successful
    assert node.get_parameter("strategy").value == "pid_cartesian"
    # geometry: all seven at once, atomically
    g = load_plant().model.geometry.to_parameters()
    res = node.set_parameters_atomically([Parameter(k, value=v) for k, v in g.items()])
    assert res.successful
    phi = drive_angles(load_robot().geometry, (0.0, 0.0, 0.0))
    states.publish(_state(2_000_000, phi))
    assert spin_until(executor, lambda: len(commands) >= 1, timeout_sec=5.0)
    assert node.controller.settings.strategy == "pid_cartesian"
    np.testing.assert_allclose(node.controller.model.geometry.to_vector(), load_plant().model.geometry.to_vector())


def test_follows_a_trajectory_through_messages(graph):
    """Closed loop through the node's callbacks (plant stepped by the probe)."""
    node, probe, states, commands, executor = graph
    plant = load_plant()
    sim = PlantSimulator(plant, period=0.002)
    n = 101
    t = np.linspace(0.0, 0.2, n)
    s = 10 * (t / 0.2) ** 3 - 15 * (t / 0.2) ** 4 + 6 * (t / 0.2) ** 5
    sd = (30 * (t / 0.2) ** 2 - 60 * (t / 0.2) ** 3 + 30 * (t / 0.2) ** 4) / 0.2
    sdd = (60 * (t / 0.2) - 180 * (t / 0.2) ** 2 + 120 * (t / 0.2) ** 3) / 0.04
    goal = np.array([0.01, -0.005, 0.05])
    traj = Trajectory(0.02, 0.002, s[:, None] * goal, sd[:, None] * goal, sdd[:, None] * goal)
    pub = probe.create_publisher(JointTrajectory, "trajectory",
                                 rclpy.qos.QoSProfile(depth=1, durability=rclpy.qos.DurabilityPolicy.TRANSIENT_LOCAL))
    pub.publish(trajectory_to_msg(traj))
    assert spin_until(executor, lambda: len(node.controller.follower._trajectories) == 1, timeout_sec=5.0)
    for k in range(200):
        r = sim.read()
        states.publish(_state(2_000_000 * k, r.positions, r.velocities))
        assert spin_until(executor, lambda: len(commands) >= k + 1, timeout_sec=5.0)
        sim.step(np.asarray(commands[k].effort))
    assert np.linalg.norm(sim.pose[:2] - goal[:2]) < 1e-3
    assert abs(sim.pose[2] - goal[2]) < 5e-3


def test_missing_joint_states_give_zero_effort_and_are_said(ctx):
    """Free-run with ros2_control: the forward command goes to zero when states stop."""
    from std_msgs.msg import Float64MultiArray
    node = ControllerNode(context=ctx, parameter_overrides=[
        Parameter("publish_effort_commands", value=True), Parameter("state_timeout", value=0.1)])
    probe = rclpy.create_node("probe", context=ctx)
    efforts = []
    probe.create_subscription(Float64MultiArray, "effort_controller/commands", efforts.append, 50)
    states = probe.create_publisher(JointState, "joint_states", 50)
    g = load_robot().geometry
    with executor_for(ctx, node, probe) as executor:
        assert spin_until(executor, lambda: states.get_subscription_count() > 0
                          and probe.count_publishers("effort_controller/commands") > 0, timeout_sec=10.0)
        states.publish(_state(2_000_000, drive_angles(g, (0.0, 0.0, 0.0))))
        states.publish(_state(4_000_000, drive_angles(g, (0.002, 0.0, 0.0))))
        assert spin_until(executor, lambda: len(efforts) >= 2, timeout_sec=5.0)
        assert np.max(np.abs(efforts[1].data)) > 0.1
        assert spin_until(executor, lambda: node.watchdog_events == 1 and len(efforts) >= 4, timeout_sec=5.0)
        assert np.all(np.asarray(efforts[-1].data) == 0.0)
        status = node.diagnostics_status()
        assert status.level == DiagnosticStatus.WARN and "no joint_states" in status.message
        states.publish(_state(6_000_000, drive_angles(g, (0.002, 0.0, 0.0))))
        assert spin_until(executor, lambda: node.last_status == "ok", timeout_sec=5.0)
