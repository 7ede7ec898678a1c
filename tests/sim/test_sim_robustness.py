"""The sim node survives any input: malformed commands, every parameter set wrong (alone and in
batches), reset called over and over during motion, and a bug inside a callback.

ROS-free checks of CommandParser are property-based; the node tests run in-process with
their own Context (fixture ``ros_context``, a domain of this test process alone).
"""
import math
import re
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_ros.conversions import stamp_to_ns
from crosshead_sim import settings as cfg
from crosshead_sim.lockstep import DROP_REASONS, MAX_ABS_TORQUE, CommandError, CommandParser
from crosshead_sim.sim_node import RUNNING, SimNode, StartupError
from crosshead_sim.torque_driver import TorqueDriver
from ros_helpers import executor_for, spin_until

NAMES = ("drive_1", "drive_2", "drive_3", "drive_4")
TS_NS = 2_000_000
BAD_NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308]


def make_sim(ctx, **params):
    params.setdefault("command_timeout", 5.0)
    params.setdefault("diagnostics_period", 60.0)
    return SimNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def command(stamp_ns, efforts, names=NAMES):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.name = list(names)
    msg.effort = [float(v) for v in efforts]
    return msg


def rclpy_node(ctx, name="probe"):
    import rclpy
    return rclpy.create_node(name, context=ctx)


# -- CommandParser without ROS ----------------------------------------------------------------------
names_strategy = st.lists(st.sampled_from([*NAMES, "drive_5", "x", ""]), min_size=0, max_size=6)
value_strategy = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                           st.sampled_from(BAD_NUMBERS + [MAX_ABS_TORQUE, -MAX_ABS_TORQUE, 15.0]))


@settings(max_examples=300, deadline=None)
@given(names=names_strategy, efforts=st.lists(value_strategy, min_size=0, max_size=6))
def test_a_command_is_accepted_exactly_when_well_formed_and_maps_by_name(names, efforts):
    parser = CommandParser()
    well_formed = (sorted(names) == sorted(NAMES) and len(efforts) == 4
                   and all(math.isfinite(v) and abs(v) <= MAX_ABS_TORQUE for v in efforts))
    try:
        torques = parser.joint_state(names, efforts)
    except CommandError as exc:
        assert not well_formed, f"refused a well-formed command: {exc}"
        assert exc.reason in DROP_REASONS and str(exc)
        return
    assert well_formed
    assert torques.shape == (4,)
    for name, value in zip(names, efforts):
        assert torques[NAMES.index(name)] == value


@pytest.mark.parametrize("efforts, reason", [
    ([1e308, 0.0, 0.0, 0.0], "out_of_range"), ([0.0, -1e308, 0.0, 0.0], "out_of_range"),
    ([0.0, 0.0, math.nan, 0.0], "not_finite"), ([], "wrong_length"), ([0.0] * 5, "wrong_length"),
])
def test_forward_commands_are_checked_the_same_way(efforts, reason):
    with pytest.raises(CommandError) as info:
        CommandParser().array(efforts)
    assert info.value.reason == reason


def test_a_huge_command_is_refused_by_its_length_with_a_short_message():
    parser = CommandParser()
    with pytest.raises(CommandError) as info:
        parser.joint_state([f"drive_{k}" for k in range(100_000)], np.zeros(100_000))
    assert info.value.reason == "wrong_names" and "100000 in all" in str(info.value) and len(str(info.value)) < 300
    with pytest.raises(CommandError) as info:
        parser.joint_state(list(NAMES), np.zeros(100_000))
    assert info.value.reason == "wrong_length" and "got 100000" in str(info.value)
    with pytest.raises(CommandError) as info:
        parser.array(np.zeros(100_000))
    assert info.value.reason == "wrong_length"


# -- the node: commands --------------------------------------------------------------------------------
def test_every_malformed_command_is_dropped_by_reason_and_the_loop_goes_on(ros_context):
    sim = make_sim(ros_context)
    probe = rclpy_node(ros_context)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pub = probe.create_publisher(JointState, "drive_commands", qos)
    bad = [([v, 0.0, 0.0, 0.0], NAMES) for v in BAD_NUMBERS]
    bad += [([], NAMES), ([0.0] * 3, NAMES), ([0.0] * 5, NAMES), ([0.0] * 100_000, NAMES),
            ([0.0] * 4, ("drive_1", "drive_2", "drive_3", "drive_9")), ([0.0] * 4, ("drive_1",) * 4),
            ([0.0] * 4, NAMES[:3]), ([0.0] * 4, ()), ([0.0] * 4, [f"d{k}" for k in range(100_000)])]
    with executor_for(ros_context, sim, probe) as ex:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
        # far past, future and off the grid, each with the expected stamp's torques
        messages = [command(0, efforts, names) for efforts, names in bad]
        messages += [command(stamp, [0.1] * 4) for stamp in (-TS_NS, TS_NS, 10**18, 7)]
        for k, msg in enumerate(messages, start=1):    # one at a time: the reader keeps the last 10
            pub.publish(msg)
            assert spin_until(ex, lambda: sum(sim.dropped.values()) == k, 10.0), (k, sim.dropped)
        total = len(messages)
        assert sim.step == 0 and sim.state == RUNNING
        assert sim.dropped["not_finite"] == 3 and sim.dropped["out_of_range"] == 2
        assert sim.dropped["wrong_length"] == 4 and sim.dropped["wrong_names"] == 5
        assert sim.dropped["wrong_stamp"] == 4
        pub.publish(command(0, [0.1, 0.2, 0.3, 0.4]))                  # the awaited one still steps
        assert spin_until(ex, lambda: sim.step == 1, 5.0)
        values = sim.diagnostic_values()
        assert values["dropped_total"] == total and values["internal_errors"] == 0


def test_free_run_refuses_future_stamps_and_malformed_forward_commands(ros_context):
    sim = make_sim(ros_context, mode="free_run", real_time_factor=0.5)
    probe = rclpy_node(ros_context)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    stamped = probe.create_publisher(JointState, "drive_commands", qos)
    forward = probe.create_publisher(Float64MultiArray, "effort_controller/commands", qos)
    with executor_for(ros_context, sim, probe) as ex:
        assert spin_until(ex, lambda: forward.get_subscription_count() > 0 and sim.step > 5, 10.0)
        stamped.publish(command(10**15, [0.2] * 4))
        stamped.publish(command(-5, [0.2] * 4))
        for data in ([math.nan, 0.0, 0.0, 0.0], [1e308, 0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 100_000):
            forward.publish(Float64MultiArray(data=data))
        assert spin_until(ex, lambda: sum(sim.dropped.values()) == 6, 10.0), sim.dropped
        assert sim.dropped["wrong_stamp"] == 2 and not sim.watchdog.has_command
        forward.publish(Float64MultiArray(data=[0.1, 0.0, 0.0, 0.0]))
        assert spin_until(ex, lambda: sim.watchdog.has_command, 5.0)
        assert sim.state == RUNNING


# -- the node: parameters ------------------------------------------------------------------------------
def wrong_values(spec):
    """Values of a wrong type and, for numbers, out of range or not finite."""
    if isinstance(spec.default, bool):
        return ["yes", 1, 1.0]
    if isinstance(spec.default, int):
        out = [1.5, "3", True, [1]]
        if spec.low is not None:
            out += [int(spec.low) - 1, int(spec.high) + 1, 2**62]
        return out
    if isinstance(spec.default, float):
        out = ["fast", True, 1, [1.0]] + BAD_NUMBERS
        if spec.low is not None:
            out += [spec.low - abs(spec.low) - 1.0, spec.high * 10.0 + 1.0]
        return out
    if isinstance(spec.default, str):
        return [1, 2.5, False, ["a"]]
    return ["x", [1, 2, 3], [0.0, 0.0], [0.0] * 4, [math.nan, 0.0, 0.0], [1e308, 0.0, 0.0], [0.6, 0.0, 0.0]]


INVALID = [(spec.name, v) for spec in cfg.PARAMETERS for v in wrong_values(spec)]
# read-only ones refuse any value, even a valid one
INVALID += [(spec.name, spec.default) for spec in cfg.PARAMETERS if spec.read_only]
INVALID += [("backend_options.velocity_source", "true"), ("backend_options.velocity_source", 3),
            ("use_sim_time", True), ("use_sim_time", "no")]


def parameter_values(sim):
    return {name: sim.get_parameter(name).value for name in [*cfg.SPECS, "backend_options.velocity_source"]}


@pytest.fixture
def sim_for_parameters(ros_context):
    sim = make_sim(ros_context, mode="free_run", real_time_factor=0.5)
    yield sim
    sim.destroy_node()


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batch=st.lists(st.sampled_from(INVALID), min_size=1, max_size=4, unique_by=lambda c: c[0]),
       valid=st.booleans())
def test_any_invalid_parameter_alone_or_in_a_batch_is_refused_naming_it_and_changes_nothing(sim_for_parameters,
                                                                                          batch, valid):
    sim = sim_for_parameters
    before, values_before = parameter_values(sim), dict(sim.values)
    params = [Parameter(name, value=value) for name, value in batch]
    if valid and all(name != "marker_rate" for name, _ in batch):
        params.append(Parameter("marker_rate", value=12.5))          # valid alone: must not apply either
    result = sim.set_parameters_atomically(params)
    assert not result.successful
    assert any(name in result.reason for name, _ in batch), result.reason
    assert parameter_values(sim) == before and sim.values == values_before
    for name, value in batch:                                           # and one at a time
        single = sim.set_parameters([Parameter(name, value=value)])[0]
        assert not single.successful and name in single.reason, single.reason
    assert parameter_values(sim) == before


def test_a_batch_valid_entry_by_entry_but_inconsistent_is_refused_whole(sim_for_parameters):
    sim = sim_for_parameters
    result = sim.set_parameters_atomically([Parameter("command_timeout", value=2.0),
                                            Parameter("stop_timeout", value=1.0)])
    assert not result.successful and "stop_timeout" in result.reason and "command_timeout" in result.reason
    assert sim.values["command_timeout"] == 5.0 and sim.get_parameter("command_timeout").value == 5.0
    assert sim.values["stop_timeout"] == 10.0 and sim.get_parameter("stop_timeout").value == 10.0
    ok = sim.set_parameters_atomically([Parameter("command_timeout", value=0.2), Parameter("marker_rate", value=5.0)])
    assert ok.successful and sim.values["command_timeout"] == 0.2 and sim.values["marker_rate"] == 5.0


@pytest.mark.parametrize("override, text", [
    (5, "expected a string, got 5"), ("sideways", "must be one of"),
])
def test_backend_options_of_a_wrong_type_or_value_name_the_parameter_at_start(ros_context, override, text):
    with pytest.raises(StartupError, match=text) as info:
        make_sim(ros_context, **{"backend_options.velocity_source": override})
    assert info.value.field == "backend_options.velocity_source"


# -- the node: reset during motion -----------------------------------------------------------------------
def reset_stamp(message):
    sec, nsec = re.search(r"\(sec (\d+), nanosec (\d+)\)", message).groups()
    return stamp_to_ns(int(sec), int(nsec))


@pytest.mark.timeout(120)
def test_reset_called_over_and_over_during_motion_leaves_a_consistent_lockstep(ros_context):
    pose0 = [0.01, -0.01, 0.05]
    sim = make_sim(ros_context, initial_pose=pose0, command_timeout=0.05)
    driver = TorqueDriver(context=ros_context)
    probe = rclpy_node(ros_context)
    client = probe.create_client(Trigger, "/sim_node/reset")
    rng = np.random.default_rng(4)
    with executor_for(ros_context, sim, driver, probe) as ex:
        assert spin_until(ex, lambda: client.service_is_ready() and sim.step > 20, 10.0)
        last = None
        for _ in range(12):
            futures = [client.call_async(Trigger.Request()) for _ in range(int(rng.integers(1, 3)))]
            assert spin_until(ex, lambda: all(f.done() for f in futures), 10.0)
            assert all(f.result().success for f in futures), [f.result().message for f in futures]
            last = max(reset_stamp(f.result().message) for f in futures)
            deadline = time.monotonic() + rng.uniform(0.0, 0.03)
            while time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.002)
        assert spin_until(ex, lambda: sim.step * TS_NS >= last + 60 * TS_NS, 20.0)
    assert sim.state == RUNNING and sim.guard.count == 0
    # every stamp once, on the grid, without a gap: sim time went on through the resets
    stamps = sorted({s for s, *_ in driver.states})
    assert stamps == [k * TS_NS for k in range(len(stamps))]
    # after the last reset the loop is the plant's from rest at the initial pose, driven by
    # exactly the answers the sim took
    states = {}
    for stamp, pos, _vel, _eff in driver.states:
        states.setdefault(stamp, pos)
    sent = dict(zip(driver.answered, driver.sent))
    ref = PlantSimulator(load_plant(), period=0.002, initial_pose=pose0)
    np.testing.assert_array_equal(states[last], ref.read().positions)
    for k in range(50):
        ref.step(sent[last + k * TS_NS])
        np.testing.assert_array_equal(states[last + (k + 1) * TS_NS], ref.read().positions)


def test_reset_before_the_first_state_is_refused_with_a_reason(ros_context):
    sim = make_sim(ros_context, wait_for_subscribers=3)
    try:
        response = sim._on_reset(Trigger.Request(), Trigger.Response())
        assert not response.success and "not started" in response.message
        assert sim.step == 0 and sim._wait_timer is not None
    finally:
        sim.destroy_node()


# -- the last resort --------------------------------------------------------------------------------------
def test_an_unexpected_exception_in_a_callback_is_counted_and_the_node_keeps_running(ros_context, monkeypatch):
    sim = make_sim(ros_context)
    probe = rclpy_node(ros_context)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = probe.create_publisher(JointState, "drive_commands", qos)
    client = probe.create_client(Trigger, "/sim_node/reset")
    real_parse = sim.parser.joint_state
    calls = []

    def broken_once(names, efforts):
        calls.append(1)
        if len(calls) == 1:
            raise ZeroDivisionError("a bug in the parser")
        return real_parse(names, efforts)

    monkeypatch.setattr(sim.parser, "joint_state", broken_once)
    monkeypatch.setattr(sim.backend, "reset", lambda pose, t: {}["no such key"])
    monkeypatch.setattr(sim.backend, "check_pose", lambda pose: 1 / 0)
    with executor_for(ros_context, sim, probe) as ex:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0 and client.service_is_ready(), 10.0)
        pub.publish(command(0, [0.1] * 4))
        assert spin_until(ex, lambda: sim.guard.count == 1, 5.0)
        assert sim.step == 0 and sim.gate.expected_ns == 0              # still waiting for stamp 0
        pub.publish(command(0, [0.1] * 4))
        assert spin_until(ex, lambda: sim.step == 1, 5.0)
        future = client.call_async(Trigger.Request())
        assert spin_until(ex, future.done, 5.0)
        assert not future.result().success and "internal error" in future.result().message
        result = sim.set_parameters([Parameter("initial_pose", value=[0.01, 0.0, 0.0])])[0]
        assert not result.successful and "internal error" in result.reason
        assert sim.values["initial_pose"] == [0.0, 0.0, 0.0]
        values = sim.diagnostic_values()
        assert values["internal_errors"] == 3 and "ZeroDivisionError" in values["last_internal_error"]
        pub.publish(command(TS_NS, [0.1] * 4))
        assert spin_until(ex, lambda: sim.step == 2, 5.0) and sim.state == RUNNING
