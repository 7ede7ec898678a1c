"""The sim node in-process: topics on sim time, the lockstep protocol, bad input, free-run watchdog,
parameters, reset and faults. Each test has its own rclpy Context on a domain of its own
(ros_helpers.next_domain_id)."""
import math
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

import crosshead_sim
import ros_helpers
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_ros.conversions import stamp_to_ns
from crosshead_sim.sim_node import FAULTED, FINISHED, RUNNING, SimNode, StartupError
from crosshead_sim.torque_driver import TorqueDriver
from ros_helpers import executor_for, spin_until

TS_NS = 2_000_000
NAMES = ["drive_1", "drive_2", "drive_3", "drive_4"]


@pytest.fixture
def ctx():
    with ros_helpers.ros_context(ros_helpers.next_domain_id()) as context:
        yield context


def make_sim(ctx, **params):
    params.setdefault("command_timeout", 0.05)
    params.setdefault("diagnostics_period", 60.0)    # tests publish diagnostics on demand
    overrides = [Parameter(name, value=value) for name, value in params.items()]
    return SimNode(context=ctx, parameter_overrides=overrides)


class Probe(Node):
    """Listens to everything the sim publishes and sends commands by hand."""

    def __init__(self, ctx):
        super().__init__("probe", context=ctx)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.states, self.clocks, self.poses, self.markers, self.diags = [], [], [], [], []
        self.create_subscription(JointState, "joint_states", self.states.append, qos)
        self.create_subscription(Clock, "/clock", self.clocks.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.create_subscription(PoseStamped, "ground_truth/pose", self.poses.append, qos)
        self.create_subscription(MarkerArray, "robot_markers", self.markers.append, qos)
        self.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, qos)
        self.commands = self.create_publisher(JointState, "drive_commands", qos)
        self.forward = self.create_publisher(Float64MultiArray, "effort_controller/commands", qos)
        self.reset = self.create_client(Trigger, "/sim_node/reset")

    def stamps(self):
        return [stamp_to_ns(m.header.stamp.sec, m.header.stamp.nanosec) for m in self.states]

    def send(self, stamp_ns, efforts, names=NAMES):
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.name = list(names)
        msg.effort = [float(v) for v in efforts]
        self.commands.publish(msg)


def connected(ex, probe, publisher=None):
    """Wait until the probe's command publisher is matched and the first state has arrived."""
    publisher = publisher or probe.commands
    assert spin_until(ex, lambda: publisher.get_subscription_count() > 0 and probe.states, 10.0)


def spin_for(ex, seconds):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.01)


def unique_states(states):
    """States by stamp in order, re-publishes removed."""
    out = {}
    for m in states:
        out.setdefault(stamp_to_ns(m.header.stamp.sec, m.header.stamp.nanosec), m)
    return [out[k] for k in sorted(out)]


def diag_values(msg):
    return {kv.key: kv.value for kv in msg.status[0].values}


# -- lockstep -----------------------------------------------------------------------------------
def test_lockstep_publishes_states_on_sim_time_and_clock_matches(ctx):
    sim = make_sim(ctx)
    probe = Probe(ctx)
    driver = TorqueDriver(context=ctx, max_steps=40)
    with executor_for(ctx, sim, probe, driver) as ex:
        assert spin_until(ex, lambda: sim.step >= 40 and len(unique_states(probe.states)) >= 41, 15.0)
        spin_for(ex, 0.1)
        states = unique_states(probe.states)
        stamps = [stamp_to_ns(m.header.stamp.sec, m.header.stamp.nanosec) for m in states]
        assert stamps == [k * TS_NS for k in range(41)]            # t_k = k Ts exactly
        assert list(states[0].name) == NAMES
        assert all(len(m.position) == len(m.velocity) == len(m.effort) == 4 for m in states)
        clock_ns = {stamp_to_ns(c.clock.sec, c.clock.nanosec) for c in probe.clocks}
        assert clock_ns <= set(stamps) and len(clock_ns) >= 35      # best effort: nearly all arrive
        poses = {stamp_to_ns(p.header.stamp.sec, p.header.stamp.nanosec): p for p in probe.poses}
        last = poses[40 * TS_NS]
        assert last.header.frame_id == "world"
        truth = sim.backend.ground_truth()[0]
        assert (last.pose.position.x, last.pose.position.y) == pytest.approx(truth[:2], abs=1e-15)
        assert 2 * math.atan2(last.pose.orientation.z, last.pose.orientation.w) == pytest.approx(truth[2], abs=1e-12)
        # the state of step k answers the command stamped t_{k-1}: efforts are those torques
        np.testing.assert_allclose(np.array(states[5].effort), driver.sent[4], rtol=0, atol=1e-15)
        assert sim.dropped["wrong_stamp"] == 0 and sim.state == RUNNING


def test_lockstep_waits_for_the_matching_stamp_and_drops_others(ctx):
    sim = make_sim(ctx, command_timeout=5.0)
    probe = Probe(ctx)
    with executor_for(ctx, sim, probe) as ex:
        connected(ex, probe)
        probe.send(TS_NS, [0.1, 0.2, 0.3, 0.4])          # the stamp of a future state
        probe.send(7, [0.1, 0.2, 0.3, 0.4])
        assert spin_until(ex, lambda: sim.dropped["wrong_stamp"] == 2, 5.0)
        spin_for(ex, 0.1)
        assert sim.step == 0 and set(probe.stamps()) == {0}
        probe.send(0, [0.1, 0.2, 0.3, 0.4])
        assert spin_until(ex, lambda: TS_NS in probe.stamps(), 5.0)
        assert sim.step == 1
        np.testing.assert_array_equal(np.array(probe.states[-1].effort), [0.1, 0.2, 0.3, 0.4])
        probe.send(0, [0.1, 0.2, 0.3, 0.4])              # a late duplicate of the old answer
        assert spin_until(ex, lambda: sim.dropped["wrong_stamp"] == 3, 5.0)
        assert sim.step == 1


def test_bad_commands_are_counted_and_do_not_step(ctx):
    sim = make_sim(ctx, command_timeout=5.0)
    probe = Probe(ctx)
    with executor_for(ctx, sim, probe) as ex:
        connected(ex, probe)
        probe.send(0, [0.1, 0.2, 0.3])                                      # length 3
        probe.send(0, [0.1, math.nan, 0.3, 0.4])                            # NaN
        probe.send(0, [0.1, math.inf, 0.3, 0.4])                            # inf
        probe.send(0, [0.1, 0.2, 0.3, 0.4], ["drive_1", "drive_2", "drive_3", "drive_9"])
        probe.send(0, [0.1, 0.2, 0.3, 0.4], ["drive_1", "drive_1", "drive_3", "drive_4"])
        assert spin_until(ex, lambda: sum(sim.dropped.values()) == 5, 5.0)
        assert sim.dropped["wrong_length"] == 1 and sim.dropped["not_finite"] == 2
        assert sim.dropped["wrong_names"] == 2
        assert sim.step == 0 and sim.state == RUNNING
        # names in another order are fine: mapped by name
        probe.send(0, [0.4, 0.1, 0.2, 0.3], ["drive_4", "drive_1", "drive_2", "drive_3"])
        assert spin_until(ex, lambda: TS_NS in probe.stamps(), 5.0)
        np.testing.assert_array_equal(np.array(probe.states[-1].effort), [0.1, 0.2, 0.3, 0.4])
        sim.publish_diagnostics()
        assert spin_until(ex, lambda: probe.diags, 5.0)
        values = diag_values(probe.diags[-1])
        assert values["dropped.wrong_length"] == "1" and values["dropped.not_finite"] == "2"
        assert values["dropped.wrong_names"] == "2" and values["dropped_total"] == "5"
        assert values["mode"] == "lockstep" and values["step"] == "1"


def test_over_limit_torque_is_saturated_and_counted(ctx):
    sim = make_sim(ctx, command_timeout=5.0)
    probe = Probe(ctx)
    with executor_for(ctx, sim, probe) as ex:
        connected(ex, probe)
        probe.send(0, [20.0, -30.0, 3.0, 15.0])
        assert spin_until(ex, lambda: TS_NS in probe.stamps(), 5.0)
        np.testing.assert_array_equal(np.array(probe.states[-1].effort), [15.0, -15.0, 3.0, 15.0])
        assert sim.saturated_steps == 1 and sim.saturated_samples == 2


def test_the_node_only_carries_data(ctx):
    """The joint_states of a driven run equal PlantSimulator stepped directly with the same torques."""
    sim = make_sim(ctx, seed=5, initial_pose=[0.01, -0.02, 0.05])
    driver = TorqueDriver(context=ctx, max_steps=150)
    with executor_for(ctx, sim, driver) as ex:
        assert spin_until(ex, lambda: sim.step >= 150 and len({s[0] for s in driver.states}) >= 151, 20.0)
    states = {}
    for stamp, pos, vel, eff in driver.states:
        states.setdefault(stamp, (pos, vel, eff))
    ref = PlantSimulator(load_plant(seed=5), period=0.002, initial_pose=[0.01, -0.02, 0.05])
    np.testing.assert_array_equal(states[0][0], ref.read().positions)
    for k, torques in enumerate(driver.sent):
        ref.step(torques)
        pos, vel, eff = states[(k + 1) * TS_NS]
        r = ref.read()
        np.testing.assert_array_equal(pos, r.positions)
        np.testing.assert_array_equal(vel, r.velocities)
        np.testing.assert_array_equal(eff, r.efforts)
    assert np.abs(ref.pose - [0.01, -0.02, 0.05]).max() > 1e-4           # it really moved


def test_lockstep_republishes_then_gives_up_naming_the_stamp(ctx):
    sim = make_sim(ctx, command_timeout=0.05, stop_timeout=0.4)
    probe = Probe(ctx)
    driver = TorqueDriver(context=ctx, max_steps=3)
    with executor_for(ctx, sim, probe, driver) as ex:
        assert spin_until(ex, lambda: sim.state == FAULTED, 10.0)
        assert sim.step == 3
        assert "6000000" in sim.fault_message and "stop_timeout" in sim.fault_message
        assert probe.stamps().count(3 * TS_NS) >= 3          # first publish and re-publishes
        assert sim.gate.republishes >= 2
        assert spin_until(ex, lambda: probe.diags, 5.0)      # the fault is published at once
        status = probe.diags[-1].status[0]
        assert status.level == status.ERROR and "0.006000000 s" in status.message
        count = len(probe.states)
        probe.send(3 * TS_NS, [0.0] * 4)
        assert spin_until(ex, lambda: sim.dropped["not_running"] == 1, 5.0)
        spin_for(ex, 0.2)
        assert len(probe.states) == count                    # publishing stopped


def test_plant_leaving_the_workspace_stops_the_loop_and_reset_recovers(ctx):
    sim = make_sim(ctx)
    probe = Probe(ctx)
    driver = TorqueDriver(lambda t: np.array([15.0, 15.0, -15.0, 15.0]), kp=0.0, kd=0.0, context=ctx)
    with executor_for(ctx, sim, probe, driver) as ex:
        assert spin_until(ex, lambda: sim.state == FAULTED, 10.0)
        assert "left the workspace" in sim.fault_message
        assert spin_until(ex, lambda: probe.diags and probe.diags[-1].status[0].level == DiagnosticStatus.ERROR, 5.0)
        assert "left the workspace" in diag_values(probe.diags[-1])["fault"]
        count = len(probe.states)
        spin_for(ex, 0.2)
        assert len(probe.states) == count
        driver.max_steps = len(driver.answered)              # stop driving
        assert spin_until(ex, lambda: probe.reset.service_is_ready(), 5.0)
        future = probe.reset.call_async(Trigger.Request())
        assert spin_until(ex, future.done, 5.0)
        assert future.result().success and "cleared fault" in future.result().message
        assert sim.state == RUNNING


def test_reset_returns_to_the_initial_pose_and_time_continues(ctx):
    pose0 = [0.02, 0.01, 0.1]
    sim = make_sim(ctx, initial_pose=pose0)
    probe = Probe(ctx)
    driver = TorqueDriver(context=ctx, max_steps=30)
    with executor_for(ctx, sim, probe, driver) as ex:
        assert spin_until(ex, lambda: sim.step == 30 and 30 * TS_NS in probe.stamps(), 15.0)
        first = unique_states(probe.states)[0]
        assert np.abs(sim.backend.ground_truth()[0] - pose0).max() > 1e-5
        assert spin_until(ex, lambda: probe.reset.service_is_ready(), 5.0)
        future = probe.reset.call_async(Trigger.Request())
        assert spin_until(ex, future.done, 5.0)
        assert future.result().success, future.result().message
        assert spin_until(ex, lambda: 31 * TS_NS in probe.stamps(), 5.0)
        state = [m for m in probe.states if stamp_to_ns(m.header.stamp.sec, m.header.stamp.nanosec) == 31 * TS_NS][0]
        np.testing.assert_array_equal(np.array(state.position), np.array(first.position))
        np.testing.assert_array_equal(np.array(state.effort), np.zeros(4))
        np.testing.assert_array_equal(sim.backend.ground_truth()[0], pose0)
        np.testing.assert_array_equal(sim.backend.ground_truth()[1], np.zeros(3))
        # the lockstep waits for the new stamp: an answer to the old state is dropped
        probe.send(30 * TS_NS, [0.0] * 4)
        assert spin_until(ex, lambda: sim.dropped["wrong_stamp"] >= 1, 5.0)
        probe.send(31 * TS_NS, [0.0] * 4)
        assert spin_until(ex, lambda: sim.step == 32, 5.0)


def test_duration_ends_the_run_and_use_sim_time_does_not_stall_the_node(ctx):
    # use_sim_time as a launch file may set it for every node: the sim is the clock's source
    # and its timers (here the re-publish of state 0 to the late driver) run on the steady clock
    sim = make_sim(ctx, duration=0.02, use_sim_time=True)
    assert sim.get_parameter("use_sim_time").value is False
    driver = TorqueDriver(context=ctx)
    with executor_for(ctx, sim, driver) as ex:
        assert spin_until(ex, sim.done.done, 10.0)
        assert sim.done.result() == 0 and sim.state == FINISHED and sim.step == 10
        spin_for(ex, 0.1)
        assert max(s[0] for s in driver.states) == 10 * TS_NS


def test_markers_at_30_hz_of_sim_time(ctx):
    sim = make_sim(ctx)
    probe = Probe(ctx)
    driver = TorqueDriver(context=ctx, max_steps=120)
    with executor_for(ctx, sim, probe, driver) as ex:
        assert spin_until(ex, lambda: sim.step == 120, 15.0)
        spin_for(ex, 0.2)
    stamps = [stamp_to_ns(m.markers[0].header.stamp.sec, m.markers[0].header.stamp.nanosec) for m in probe.markers]
    # every 1/30 s of sim time, on the first state at or after it (the one at t = 0 went out
    # before the probe subscribed)
    assert stamps == [t * 1_000_000 for t in (34, 68, 100, 134, 168, 200, 234)]
    last = probe.markers[-1]
    # four legs (pivot, elbow, platform point), the platform cross (two lines), the joints
    assert [m.id for m in last.markers] == [0, 1, 2, 3, 4, 5, 6]
    assert all(m.header.frame_id == "world" for m in last.markers)
    geometry = sim.backend.plant.model.geometry
    for i, leg in enumerate(last.markers[:4]):
        pivot, elbow, platform = leg.points
        assert (pivot.x, pivot.y) == (geometry.base_x[i], geometry.base_y[i])
        assert math.hypot(elbow.x - pivot.x, elbow.y - pivot.y) == pytest.approx(geometry.outer_length[i], abs=1e-12)
        assert math.hypot(platform.x - elbow.x, platform.y - elbow.y) == pytest.approx(geometry.inner_length[i],
                                                                                      abs=1e-12)
    assert len(last.markers[6].points) == 4 * 3 + 2 * 2


# -- free run ------------------------------------------------------------------------------------
def test_free_run_holds_the_command_and_the_watchdog_zeroes_it(ctx):
    # half real time: the probe in the same executor keeps up even on a loaded machine
    sim = make_sim(ctx, mode="free_run", watchdog_timeout=0.02, real_time_factor=0.5)
    probe = Probe(ctx)
    with executor_for(ctx, sim, probe) as ex:
        connected(ex, probe, probe.forward)
        assert all(np.all(np.array(m.effort) == 0.0) for m in probe.states)     # no command yet: zero
        probe.forward.publish(Float64MultiArray(data=[1.0, -1.0, 0.5, 0.25]))
        assert spin_until(ex, lambda: sim.watchdog.trips == 1, 10.0)
        spin_for(ex, 0.1)
        efforts = [tuple(m.effort) for m in unique_states(probe.states)]
        held = [i for i, e in enumerate(efforts) if e == (1.0, -1.0, 0.5, 0.25)]
        assert len(held) == 11            # applied while its age <= 20 ms: 11 periods of 2 ms
        assert held == list(range(held[0], held[0] + 11))
        assert all(e == (0.0,) * 4 for e in efforts[held[-1] + 1:])
        sim.publish_diagnostics()
        assert spin_until(ex, lambda: probe.diags, 5.0)
        status = probe.diags[-1].status[0]
        assert status.level == status.WARN and "watchdog" in status.message
        assert diag_values(probe.diags[-1])["watchdog_trips"] == "1"
        # stamped commands work in free-run too, and bad ones are dropped
        probe.forward.publish(Float64MultiArray(data=[1.0, 2.0]))
        probe.send(0, [0.3, 0.3, 0.3, 0.3])
        assert spin_until(ex, lambda: any(tuple(m.effort) == (0.3,) * 4 for m in probe.states), 5.0)
        assert sim.dropped["wrong_length"] == 1
        stamps = probe.stamps()
        assert all(s % TS_NS == 0 for s in stamps) and sorted(set(stamps)) == stamps


# -- parameters -----------------------------------------------------------------------------------
def test_invalid_parameters_at_run_time_are_refused_with_a_reason(ctx):
    sim = make_sim(ctx, mode="free_run", real_time_factor=0.5)
    probe = Probe(ctx)
    with executor_for(ctx, sim, probe) as ex:
        def set_(name, value):
            return sim.set_parameters([Parameter(name, value=value)])[0]

        r = set_("command_timeout", -1.0)
        assert not r.successful and "out of range" in r.reason
        r = set_("stop_timeout", 0.01)
        assert not r.successful and "command_timeout" in r.reason
        r = set_("period", 0.001)
        assert not r.successful and "read-only" in r.reason
        r = set_("initial_pose", [0.6, 0.0, 0.0])
        assert not r.successful and "unreachable" in r.reason
        r = set_("initial_pose", [0.0, 0.0])
        assert not r.successful and "3 finite numbers" in r.reason
        r = set_("real_time_factor", "fast")
        assert not r.successful and "type" in r.reason.lower()
        assert sim.values["real_time_factor"] == 0.5
        assert set_("real_time_factor", 2.0).successful and sim.values["real_time_factor"] == 2.0
        assert set_("watchdog_timeout", 0.1).successful and sim.watchdog.timeout_ns == 100_000_000
        # the same refusal through the ROS parameter service
        client = probe.create_client(SetParameters, "/sim_node/set_parameters")
        assert spin_until(ex, client.service_is_ready, 5.0)
        request = SetParameters.Request(parameters=[Parameter("marker_rate", value=0.0).to_parameter_msg()])
        future = client.call_async(request)
        assert spin_until(ex, future.done, 5.0)
        result = future.result().results[0]
        assert not result.successful and "marker_rate" in result.reason


@pytest.mark.parametrize("params, field, text", [
    ({"period": 0.0}, "period", "0.0001 .. 1.0, got 0.0"),
    ({"period": 1}, "period", "a double"),
    ({"mode": "fast"}, "mode", "lockstep, free_run"),
    ({"backend": "ethercat"}, "backend", "valid backends: cia402, simulated"),
    ({"plant_file": "/no/such/plant.yaml"}, "plant_file", "cannot read"),
    ({"initial_pose": [0.6, 0.0, 0.0]}, "initial_pose", "unreachable"),
    ({"stop_timeout": 0.01}, "stop_timeout", "command_timeout"),
])
def test_invalid_start_up_parameters_name_the_field(ctx, params, field, text):
    with pytest.raises(StartupError, match=text) as info:
        make_sim(ctx, **params)
    assert info.value.field == field and f"'{field}'" in str(info.value)


def test_the_default_parameters_file_matches_the_declared_defaults(ctx, tmp_path):
    import yaml

    from crosshead_sim import settings as cfg
    path = Path(crosshead_sim.__file__).parent / "config" / "sim_node.yaml"
    values = yaml.safe_load(path.read_text())["/**/sim_node"]["ros__parameters"]
    assert values == cfg.defaults()
    # the node reads a file of this form in a namespace, as the bringup runs it
    changed = tmp_path / "sim_node.yaml"
    changed.write_text(path.read_text().replace("period: 0.002 ", "period: 0.004 "))
    sim = SimNode(context=ctx, namespace="/crosshead",
                  cli_args=["--ros-args", "--params-file", str(changed), "-p", "marker_rate:=10.0"])
    try:
        assert sim.values == {**cfg.defaults(), "period": 0.004, "marker_rate": 10.0}
        assert sim.pub_joint_states.topic_name == "/crosshead/joint_states"
        assert sim.pub_clock.topic_name == "/clock" and sim.pub_diagnostics.topic_name == "/diagnostics"
    finally:
        sim.destroy_node()
