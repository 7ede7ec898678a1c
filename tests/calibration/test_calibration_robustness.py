"""The calibration node survives any input and keeps every sample it took: malformed joint_states
and poses of every kind (huge ones too), stamps that go back or leap ahead, every parameter set
wrong alone and in batches, and a bug inside a callback."""
import math

import numpy as np
import pytest
from calibration_ros import TS_NS, Probe, feed, joint_state, scenario_messages
from geometry_msgs.msg import PoseStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

import ros_helpers
from crosshead_calibration import settings as cfg
from crosshead_calibration.calibration_node import CalibrationNode
from crosshead_calibration.collector import SampleCollector
from crosshead_calibration.sampling import encoder_samples
from crosshead_model.geometry import DRIVE_NAMES
from crosshead_model.plant import load_plant

BAD_NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308]


def malformed_joint_states(stamp_ns):
    """Every kind of broken joint_states, each stamped plausibly (the checks must not rely on it)."""
    good = [0.1, 0.2, 0.3, 0.4]
    out = [joint_state([v, 0.2, 0.3, 0.4], stamp_ns) for v in BAD_NUMBERS[1:]]     # NaN alone is valid
    out += [joint_state([], stamp_ns), joint_state(good[:3], stamp_ns), joint_state(good + [0.5], stamp_ns),
            joint_state(np.zeros(100_000), stamp_ns),
            joint_state(good, stamp_ns, names=("drive_1", "drive_2", "drive_3", "drive_9")),
            joint_state(good, stamp_ns, names=("drive_1",) * 4), joint_state(good, stamp_ns, names=DRIVE_NAMES[:3]),
            joint_state(good, stamp_ns, names=()),
            joint_state(good, stamp_ns, names=[f"d{k}" for k in range(100_000)])]
    wrong_velocity = joint_state(good, stamp_ns)
    wrong_velocity.velocity = [0.0] * 3
    out.append(wrong_velocity)
    for bad_stamp in (-TS_NS, 0, stamp_ns + 10**12):       # negative, going back, leaping 1000 s ahead
        out.append(joint_state(good, bad_stamp))
    bad_nanosec = joint_state(good, stamp_ns)
    bad_nanosec.header.stamp.nanosec = 2_000_000_000
    out.append(bad_nanosec)
    return out


@pytest.mark.timeout(120)
def test_malformed_joint_states_are_dropped_counted_and_every_sample_is_kept(ros_context, scenario_poses):
    readings = encoder_samples(load_plant(), scenario_poses[:1200])
    good = scenario_messages(readings)
    bad = malformed_joint_states(TS_NS * 599)
    node = CalibrationNode(context=ros_context, parameter_overrides=[Parameter("estimate_period", value=0.5)])
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, good[:600] + bad + good[600:])
        ros_helpers.spin_until(executor, lambda: node.session.counters["solves"] >= 4, 20.0)
        status = node.status()
    values = {kv.key: kv.value for kv in status.values}
    assert node.session.counters["malformed_joint_states"] == len(bad)
    assert "joint_states" in values["last_malformed"] and values["internal_errors"] == "0"
    # exactly what the good messages alone give
    reference = SampleCollector(estimate_period_ns=500_000_000, min_step=5e-4)
    for k, r in enumerate(readings):
        reference.add_state(k * TS_NS, r)
    assert node.session.collector.counters == reference.counters
    assert node.session.counters["solves"] == 4 and node.session.state != "collecting"


@pytest.mark.timeout(60)
def test_malformed_poses_are_dropped_and_counted_in_external_mode(ros_context, scenario_poses):
    poses = scenario_poses[:400]
    readings = encoder_samples(load_plant(), poses)
    node = CalibrationNode(context=ros_context, parameter_overrides=[Parameter("mode", value="external")])
    probe = Probe(ros_context)
    pose_pub = probe.node.create_publisher(PoseStamped, "ground_truth/pose",
                                           QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))

    def pose(k, x=None, q=None, stamp_ns=None):
        msg = PoseStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(TS_NS * k if stamp_ns is None else stamp_ns,
                                                                 1_000_000_000)
        msg.pose.position.x = float(poses[k, 0]) if x is None else x
        msg.pose.position.y = float(poses[k, 1])
        qz, qw = (np.sin(poses[k, 2] / 2), np.cos(poses[k, 2] / 2)) if q is None else q[2:]
        msg.pose.orientation.x, msg.pose.orientation.y = (0.0, 0.0) if q is None else q[:2]
        msg.pose.orientation.z, msg.pose.orientation.w = float(qz), float(qw)
        return msg

    bad = [pose(200, x=v) for v in BAD_NUMBERS]
    bad += [pose(200, q=(0.0, 0.0, 0.0, 0.0)), pose(200, q=(0.0, 0.0, 0.5, 0.5)), pose(200, q=(0.6, 0.0, 0.0, 0.8)),
            pose(200, stamp_ns=TS_NS * 100), pose(200, stamp_ns=-1), pose(200, stamp_ns=10**15)]
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: pose_pub.get_subscription_count() > 0, 10.0)
        for k in range(len(poses)):
            if k == 200:
                for msg in bad:
                    pose_pub.publish(msg)
            pose_pub.publish(pose(k))
            probe.pub.publish(joint_state(readings[k], TS_NS * k))
        assert ros_helpers.spin_until(executor, lambda: node.session.counters["poses"] == len(poses) + len(bad)
                                      and node.session.counters["joint_states"] == len(poses), 20.0)
    assert node.session.counters["malformed_poses"] == len(bad)
    assert node.session.counters["samples"] == len(poses) and node.session.counters["unmatched_dropped"] == 0
    assert "ground_truth/pose" in node.session.last_malformed and node.guard.count == 0


# -- parameters ---------------------------------------------------------------------------------------------
def wrong_values(spec):
    """Values of a wrong type and, for numbers, out of range or not finite."""
    if isinstance(spec.default, bool):
        return ["yes", 1, 0.0]
    if isinstance(spec.default, int):
        return [1.5, "3", True, [1], int(spec.low) - 1, int(spec.high) + 1, 2**62]
    if isinstance(spec.default, float):
        return ["fast", True, 1, [1.0], *BAD_NUMBERS, spec.low - abs(spec.low) - 1.0, spec.high * 10.0 + 1.0]
    if isinstance(spec.default, list):
        return ["controller_node", [1, 2], [""], ["a b"], ["/x//y"], ["n"] * 101, ["dup", "dup"]]
    out = [1, 2.5, False, ["a"]]
    return out + (["/nonexistent/folder/x.yaml", "/tmp"] if spec.name == "output_file" else [])


INVALID = [(spec.name, v) for spec in cfg.PARAMETERS for v in wrong_values(spec)]
INVALID += [(spec.name, spec.default) for spec in cfg.PARAMETERS if spec.read_only]


@pytest.fixture
def calibration_node(ros_context):
    node = CalibrationNode(context=ros_context)
    yield node
    node.destroy_node()


def settings_of(node):
    session = node.session
    pipeline = session.pipeline.settings()       # what the next solve runs with
    return (session.collector.filter.min_step, pipeline["min_samples"], pipeline["change_threshold"],
            pipeline["holdout_tolerance"], pipeline["required"], pipeline["apply_min_improvement"],
            sorted(session.targets))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batch=st.lists(st.sampled_from(INVALID), min_size=1, max_size=4, unique_by=lambda c: c[0]),
       valid=st.booleans())
def test_any_invalid_parameter_alone_or_in_a_batch_is_refused_naming_it_and_changes_nothing(calibration_node,
                                                                                          batch, valid):
    node = calibration_node
    before = ({name: node.get_parameter(name).value for name in cfg.SPECS}, dict(node.values), settings_of(node))
    params = [Parameter(name, value=value) for name, value in batch]
    if valid and all(name != "min_samples" for name, _ in batch):
        params.append(Parameter("min_samples", value=777))           # valid alone: must not apply either
    result = node.set_parameters_atomically(params)
    assert not result.successful
    assert any(name in result.reason for name, _ in batch), result.reason
    for name, value in batch:
        single = node.set_parameters([Parameter(name, value=value)])[0]
        assert not single.successful and name in single.reason, single.reason
    assert ({name: node.get_parameter(name).value for name in cfg.SPECS}, dict(node.values),
            settings_of(node)) == before


def test_valid_run_time_changes_reach_the_filter_monitor_pipeline_and_targets(calibration_node):
    node = calibration_node
    result = node.set_parameters_atomically([
        Parameter("sample.min_step", value=1e-3), Parameter("min_samples", value=700),
        Parameter("convergence.required", value=3), Parameter("apply_min_improvement", value=0.2),
        Parameter("target_nodes", value=["controller_node"]), Parameter("apply_delay", value=0.5)])
    assert result.successful, result.reason
    assert settings_of(node) == (1e-3, 700, 0.5, 0.05, 3, 0.2, ["controller_node"])
    assert node.values["apply_delay"] == 0.5


# -- the last resort ----------------------------------------------------------------------------------------
def test_a_bug_in_a_callback_is_counted_reported_and_the_samples_survive(ros_context, monkeypatch, scenario_poses):
    readings = encoder_samples(load_plant(), scenario_poses[:300])
    node = CalibrationNode(context=ros_context)
    probe = Probe(ros_context)
    real_add = node.session.collector.add_state
    calls = []

    def broken_once(t_ns, angles):
        calls.append(t_ns)
        if len(calls) == 150:
            raise ZeroDivisionError("a bug in the collector")
        return real_add(t_ns, angles)

    monkeypatch.setattr(node.session.collector, "add_state", broken_once)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, scenario_messages(readings))
        monkeypatch.setattr(cfg, "validate", lambda values: 1 / 0)
        result = node.set_parameters([Parameter("min_samples", value=600)])[0]
        status = node.status()
    # a bug in the parameter check refuses the change with a reason, and is counted
    assert not result.successful and "internal error" in result.reason
    assert node.session.pipeline.settings()["min_samples"] == 1000
    assert node.guard.count == 2 and "ZeroDivisionError" in node.guard.last
    assert node.session.counters["samples"] == len(readings) - 1          # only the one sample the bug hit
    values = {kv.key: kv.value for kv in status.values}
    assert values["internal_errors"] == "2" and status.level == status.WARN
