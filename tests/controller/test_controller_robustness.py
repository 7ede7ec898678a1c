"""The controller node survives any input: malformed joint states, trajectories and parameter
sets thrown at a running node (in-process, its own context and domain) are refused with a
reason and counted, and the node keeps answering states with the trajectory it follows.

The loop: the plant simulator stepped by a probe, one state per command (as the lockstep
sim does), following a 0.2 s move to GOAL sent as a trajectory message.
"""
import math

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Duration, Time
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from crosshead_controller.controller_node import ControllerNode
from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_model.trajectory import Trajectory
from crosshead_ros.conversions import trajectory_to_msg
from ros_helpers import executor_for, spin_until

GOAL = np.array([0.01, -0.005, 0.05])
TS_NS = 2_000_000
LATCHED = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _move(start=0.02, duration=0.2, knots=101):
    t = np.linspace(0.0, 1.0, knots)
    s = 10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5
    sd = (30 * t ** 2 - 60 * t ** 3 + 30 * t ** 4) / duration
    sdd = (60 * t - 180 * t ** 2 + 120 * t ** 3) / duration ** 2
    return Trajectory(start, duration / (knots - 1), s[:, None] * GOAL, sd[:, None] * GOAL, sdd[:, None] * GOAL)


def _state(stamp_ns, positions, velocities=(0.0,) * 4, names=DRIVE_NAMES, effort=()):
    msg = JointState()
    msg.header.stamp = Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    msg.name = list(names)
    msg.position = [float(v) for v in positions]
    msg.velocity = [float(v) for v in velocities]
    msg.effort = [float(v) for v in effort]
    return msg


class Loop:
    """Node, probe and plant: ``run(n)`` answers n more states."""

    def __init__(self, context, max_points=1000, **params):
        overrides = [Parameter("diagnostics_period", value=0.1), Parameter("max_trajectory_points", value=max_points)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = ControllerNode(context=context, parameter_overrides=overrides)
        self.probe = rclpy.create_node("probe", context=context)
        self.commands = []
        self.probe.create_subscription(JointState, "drive_commands", self.commands.append, 100)
        self.states = self.probe.create_publisher(JointState, "joint_states", 100)
        self.trajectories = self.probe.create_publisher(JointTrajectory, "trajectory", LATCHED)
        self.sim = PlantSimulator(load_plant(), period=TS_NS * 1e-9)
        self.k = 0

    def start(self, executor):
        self.executor = executor
        assert spin_until(executor, lambda: self.states.get_subscription_count() > 0
                          and self.trajectories.get_subscription_count() > 0
                          and self.probe.count_publishers("drive_commands") > 0, timeout_sec=10.0)
        self.trajectory = _move()
        self.trajectories.publish(trajectory_to_msg(self.trajectory))
        assert spin_until(executor, lambda: len(self.node.controller.follower._trajectories) == 1, timeout_sec=5.0)
        self.followed = self.node.controller.follower._trajectories[0]

    def run(self, steps):
        for _ in range(steps):
            r = self.sim.read()
            answered = len(self.commands)
            self.states.publish(_state(TS_NS * self.k, r.positions, r.velocities))
            assert spin_until(self.executor, lambda: len(self.commands) > answered, timeout_sec=5.0)
            effort = np.asarray(self.commands[-1].effort)
            assert self.commands[-1].header.stamp.nanosec == (TS_NS * self.k) % 10**9
            assert np.all(np.isfinite(effort))
            self.sim.step(effort)
            self.k += 1

    def counters(self):
        return {kv.key: kv.value for kv in self.node.diagnostics_status().values}

    def reaches_the_goal(self):
        return (np.linalg.norm(self.sim.pose[:2] - GOAL[:2]) < 1e-3 and abs(self.sim.pose[2] - GOAL[2]) < 5e-3
                and self.node.controller.follower._trajectories == [self.followed])


@pytest.fixture
def loop(ros_context):
    loop = Loop(ros_context)
    with executor_for(ros_context, loop.node, loop.probe) as executor:
        loop.start(executor)
        yield loop


def test_malformed_joint_states_are_dropped_counted_and_the_loop_goes_on(loop):
    loop.run(40)
    phi = loop.sim.read().positions
    now = TS_NS * loop.k
    bad = [
        _state(now, phi[:3]),                                              # short
        _state(now, list(phi) + [0.0]),                                    # long
        _state(now, []),                                                   # empty
        _state(now, phi, velocities=(0.0, 0.0)),                           # mismatched
        _state(now, phi, effort=(0.0,) * 5),
        _state(now, phi, names=("a", "b", "c", "d")),                      # wrong names
        _state(now, phi, names=DRIVE_NAMES[:3]),                           # missing name
        _state(now, phi, names=("drive_1", "drive_1", "drive_3", "drive_4")),   # duplicate
        _state(now, [math.inf, *phi[1:]]),
        _state(now, [-1e308, *phi[1:]]),
        _state(now, phi, velocities=(math.inf, 0.0, 0.0, 0.0)),
        _state(now, phi, velocities=(1e308, 0.0, 0.0, 0.0)),
        _state(now, phi, effort=(math.nan, -math.inf, 0.0, 0.0)),
        _state(now + 10**9 * 10**6, phi),                                  # far in the future
        _state((2**31 - 1) * 10**9, phi),                                  # the end of time
    ]
    late = _state(now, phi)
    late.header.stamp = Time(sec=0, nanosec=2 * 10**9)                 # nanosec of two seconds
    bad.append(late)
    answered = len(loop.commands)
    for i, msg in enumerate(bad):         # one at a time: the node's reader keeps the last 10
        loop.states.publish(msg)
        assert spin_until(loop.executor, lambda: loop.node.refused["joint_states"] == i + 1, timeout_sec=5.0), i
    spin_until(loop.executor, lambda: False, timeout_sec=0.1)
    assert len(loop.commands) == answered                              # none was answered
    assert loop.node.controller.follower._trajectories == [loop.followed]
    loop.run(110)
    assert loop.reaches_the_goal()
    values = loop.counters()
    assert values["refused_joint_states"] == str(len(bad)) and values["internal_errors"] == "0"
    assert values["answered_states"] == str(loop.k)


def test_a_state_older_than_the_last_is_answered_with_zero_torque_and_the_loop_goes_on(loop):
    loop.run(30)
    answered = len(loop.commands)
    loop.states.publish(_state(TS_NS * 3, loop.sim.read().positions))  # far in the past
    assert spin_until(loop.executor, lambda: loop.node.controller.counters["stale"] == 1
                      and len(loop.commands) > answered, timeout_sec=5.0)
    assert loop.commands[-1].header.stamp.nanosec == TS_NS * 3 and np.all(np.asarray(loop.commands[-1].effort) == 0.0)
    loop.run(120)
    assert loop.reaches_the_goal()


def test_a_missing_reading_is_no_reading_and_the_loop_goes_on(loop):
    loop.run(40)
    for _ in range(20):                   # drive_2 reports nothing for 40 ms
        r = loop.sim.read()
        pos, vel = r.positions.copy(), r.velocities.copy()
        pos[1], vel[1] = math.nan, math.nan
        answered = len(loop.commands)
        loop.states.publish(_state(TS_NS * loop.k, pos, vel))
        assert spin_until(loop.executor, lambda: len(loop.commands) > answered, timeout_sec=5.0)
        loop.sim.step(np.asarray(loop.commands[-1].effort))
        loop.k += 1
        assert np.max(np.abs(loop.commands[-1].effort)) > 0.0
    status = loop.node.diagnostics_status()
    assert status.level == status.WARN and "no reading from drive_2" in status.message
    loop.run(90)
    values = loop.counters()
    assert values["missing_readings"] == "20" and values["refused_joint_states"] == "0"
    assert loop.reaches_the_goal()


def _trajectory_msg(points, names=("x", "y", "psi"), stamp=(0, 0)):
    msg = JointTrajectory()
    msg.header.stamp = Time(sec=stamp[0], nanosec=stamp[1])
    msg.joint_names = list(names)
    msg.points = [JointTrajectoryPoint(positions=list(p), velocities=list(v), accelerations=list(a),
                                       time_from_start=Duration(sec=t // 10**9, nanosec=t % 10**9))
                  for p, v, a, t in points]
    return msg


def _knots(n, h_ns=TS_NS, value=(0.01, 0.0, 0.0)):
    return [(value, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), k * h_ns) for k in range(n)]


def test_malformed_trajectories_are_refused_and_the_running_one_stays(loop):
    loop.run(30)
    z = (0.0, 0.0, 0.0)
    good = _knots(3)
    bad = [
        (_trajectory_msg(good, names=("x", "y")), "names must be x, y, psi"),
        (_trajectory_msg(good, names=("x", "x", "psi")), "names must be x, y, psi"),
        (_trajectory_msg([]), "no points"),
        (_trajectory_msg([((0.0, 0.0), z, z, 0), ((0.0, 0.0), z, z, TS_NS)]), "point 0 has 2 positions"),
        (_trajectory_msg([((math.nan, 0.0, 0.0), z, z, 0)]), "positions must be finite"),
        (_trajectory_msg([(z, (0.0, math.inf, 0.0), z, 0)]), "velocities must be finite"),
        (_trajectory_msg([(z, z, (1e308, 0.0, 0.0), 0)]), "accelerations must be finite and within"),
        (_trajectory_msg([(z, z, z, 0), (z, z, z, 0)]), "increase strictly"),
        (_trajectory_msg([(z, z, z, 2 * TS_NS), (z, z, z, TS_NS)]), "increase strictly"),
        (_trajectory_msg([(z, z, z, 0), (z, z, z, TS_NS), (z, z, z, 3 * TS_NS)]), "equally spaced"),
        (_trajectory_msg(_knots(1001)), "1001 points, more than the limit of 1000"),
        (_trajectory_msg(_knots(3)), "ends at 0.004000 s, before the present"),      # now is 58 ms
        (_trajectory_msg(good, stamp=(0, 1_500_000_000)), "nanosec < 1e9"),
        (_trajectory_msg(good, stamp=(-5, 0)), "sec >= 0"),
    ]
    for i, (msg, words) in enumerate(bad):
        loop.trajectories.publish(msg)
        assert spin_until(loop.executor, lambda: loop.node.refused["trajectory"] == i + 1, timeout_sec=5.0), words
        assert words in loop.node.last_message and "the running one stays" in loop.node.last_message
        assert loop.node.controller.follower._trajectories == [loop.followed], words
        loop.run(2)
    loop.run(100)
    assert loop.reaches_the_goal()
    assert loop.counters()["refused_trajectories"] == str(len(bad))


def test_a_trajectory_of_1e5_points_is_taken_over_by_a_running_node(ros_context):
    loop = Loop(ros_context, max_points=200_000)
    with executor_for(ros_context, loop.node, loop.probe) as executor:
        loop.start(executor)
        loop.run(20)
        n = 100_000                    # 200 s of holding GOAL from t = 0.1 s
        big = Trajectory(0.1, 0.002, np.tile(GOAL, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3)))
        loop.trajectories.publish(trajectory_to_msg(big))
        assert spin_until(executor, lambda: len(loop.node.controller.follower._trajectories) == 2, timeout_sec=30.0)
        taken = loop.node.controller.follower._trajectories[1]
        assert taken.num_knots == n and taken.start_time == pytest.approx(0.1)
        loop.run(60)                   # t = 0.16 s: the new one is in force (a step towards GOAL)
        assert loop.node.controller.follower._trajectories == [taken]
        assert loop.counters()["refused_trajectories"] == "0"


def test_estop_and_reset_called_repeatedly_during_motion(loop):
    loop.run(30)
    estop = loop.probe.create_client(Trigger, "estop")
    reset = loop.probe.create_client(Trigger, "reset")
    assert estop.wait_for_service(timeout_sec=5.0) and reset.wait_for_service(timeout_sec=5.0)

    def call(client):
        fut = client.call_async(Trigger.Request())
        assert spin_until(loop.executor, fut.done, timeout_sec=5.0) and fut.result().success
    for _ in range(5):
        call(estop)
        call(estop)
        loop.run(3)
        assert np.all(np.asarray(loop.commands[-1].effort) == 0.0)
        call(reset)
        call(reset)
        loop.run(3)
    assert not loop.node.controller.estopped
    loop.run(50)
    # reset holds the pose it is at (the started trajectory is dropped by design): it stays put
    assert np.linalg.norm(loop.sim.pose[:2] - loop.node.controller.follower.holding_pose[:2]) < 1e-3
    assert loop.counters()["internal_errors"] == "0"


def _bad_values(spec):
    """Values of a wrong type and out of range for one parameter."""
    d = spec.default
    if isinstance(d, bool):
        return ["true", 1, 0.0, [True]]
    if isinstance(d, int):
        return [float(d), "3", True, [d], int(spec.low) - 1, int(spec.high) + 1]
    if isinstance(d, float):
        return ["0.1", 1, False, [d], math.nan, math.inf, spec.low - 1.0, spec.high * 10.0 + 1.0]
    if isinstance(d, str):
        return [1.0, True, [d]]
    return ["x", 1.0, [1] * len(d), d[:-1], d + [0.0], [math.nan] + d[1:], [math.inf] + d[1:]]


def test_every_parameter_refuses_wrong_types_and_ranges_alone_and_in_a_batch(loop):
    loop.run(20)
    node = loop.node
    before = {name: node.get_parameter(name).value for name in node.specs}
    refused = 0
    for name, spec in node.specs.items():
        for value in _bad_values(spec) + ([spec.default] if spec.read_only else []):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and f"'{name}'" in result.reason, (name, value, result.reason)
            # a batch with a valid change is refused as a whole
            batch = node.set_parameters_atomically([Parameter("strategy", value="pid_cartesian"),
                                                    Parameter(name, value=value)])
            assert not batch.successful and f"'{name}'" in batch.reason, (name, value, batch.reason)
            refused += 2
    # values that pass alone but not together: an antibacklash minimum above the new limit
    cross = node.set_parameters_atomically([Parameter("redundancy", value="antibacklash"),
                                            Parameter("torque_limit", value=2.0),
                                            Parameter("antibacklash_min", value=3.0)])
    assert not cross.successful and "exceeds the torque limit" in cross.reason
    refused += 1
    undeclared = node.set_parameters_atomically([Parameter("gains.idc.kq", value=1.0)])
    assert not undeclared.successful and "'gains.idc.kq' is not declared" in undeclared.reason
    refused += 1
    after = {name: node.get_parameter(name).value for name in node.specs}
    assert after.keys() == before.keys()
    for name in before:
        assert list(np.atleast_1d(after[name])) == list(np.atleast_1d(before[name])), name
    assert node.controller.settings.strategy == "idc"
    assert loop.counters()["refused_parameters"] == str(refused)
    loop.run(130)
    assert loop.reaches_the_goal()


def test_the_parameter_services_give_the_reason(loop):
    atomic = loop.probe.create_client(SetParametersAtomically, "/controller_node/set_parameters_atomically")
    single = loop.probe.create_client(SetParameters, "/controller_node/set_parameters")
    assert atomic.wait_for_service(timeout_sec=5.0) and single.wait_for_service(timeout_sec=5.0)
    req = SetParametersAtomically.Request()
    req.parameters = [Parameter("period", value="fast").to_parameter_msg(),
                      Parameter("state_timeout", value=0.2).to_parameter_msg()]
    fut = atomic.call_async(req)
    assert spin_until(loop.executor, fut.done, timeout_sec=5.0)
    result = fut.result().result
    assert not result.successful
    assert result.reason == "parameter 'period': expected a double in 0.0001 .. 1.0, got 'fast'"
    req = SetParameters.Request()
    req.parameters = [Parameter("compute_window", value=5).to_parameter_msg(),
                      Parameter("robot_file", value="other.yaml").to_parameter_msg()]
    fut = single.call_async(req)
    assert spin_until(loop.executor, fut.done, timeout_sec=5.0)
    reasons = [r.reason for r in fut.result().results]
    assert "parameter 'compute_window'" in reasons[0] and "read-only" in reasons[0]
    assert reasons[1] == "parameter 'robot_file' is read-only: it is fixed once the node runs"
    assert loop.node.get_parameter("state_timeout").value == 0.1
    loop.run(5)


def test_an_unforeseen_exception_answers_zero_torque_and_goes_through_error_processing(loop, monkeypatch):
    """A defect in the control step: that state is answered with zero torque, the node goes
    through error processing (unconfigured, every state answered with zero torque) and says
    why; configured and activated again, it controls again from the measured pose."""
    loop.run(10)
    step = loop.node.controller.step

    def broken(*args):
        raise RuntimeError("simulated defect")
    monkeypatch.setattr(loop.node.controller, "step", broken)
    loop.states.publish(_state(TS_NS * loop.k, loop.sim.read().positions))
    assert spin_until(loop.executor, lambda: loop.node.guard.count == 1, timeout_sec=5.0)
    assert spin_until(loop.executor, lambda: loop.commands and loop.commands[-1].effort.tolist() == [0.0] * 4, 5.0)
    assert loop.node.lifecycle_state == "unconfigured"
    monkeypatch.setattr(loop.node.controller, "step", step)
    values = loop.counters()
    assert values["internal_errors"] == "1" and values["lifecycle"] == "unconfigured"
    assert "simulated defect" in values["last_message"]
    loop.run(20)                                          # unconfigured: zero torque, the platform coasts
    assert all(c.effort.tolist() == [0.0] * 4 for c in loop.commands[-20:])
    assert loop.node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert loop.node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    loop.run(1)
    held = loop.sim.pose.copy()
    loop.run(140)
    # active again: it holds the pose it measured at the start, bumpless (no torque step)
    assert np.linalg.norm(loop.sim.pose[:2] - held[:2]) < 1e-4
    first = np.asarray(loop.commands[-140].effort)
    assert np.max(np.abs(first)) < 1.0
