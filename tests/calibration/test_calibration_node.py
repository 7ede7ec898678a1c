"""calibration_node in-process: collects joint_states, publishes estimates, applies atomically with
an apply time in sim time, makes a final solve, and runs as a process that stops on SIGINT.

Fake controller and planner nodes expose geometry.* and geometry_apply_time and record every
set call; the samples are the default plant's quantized encoder readings along the planner's
`calibration` scenario, stamped every 2 ms.
"""

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from calibration_ros import TS_NS, FakeTarget, Probe, feed, joint_state, scenario_messages
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

import ros_helpers
from crosshead_calibration.calibration_node import CalibrationNode
from crosshead_calibration.sampling import encoder_samples
from crosshead_calibration.scoring import parameter_report
from crosshead_model.geometry import GEOMETRY_FIELDS, load_robot
from crosshead_model.plant import load_plant
from crosshead_ros.errors import StartupError

GEOMETRY_KEYS = {f"geometry.{f}" for f in GEOMETRY_FIELDS}


@pytest.mark.timeout(180)
def test_node_calibrates_applies_atomically_at_a_sim_time_and_writes_a_loadable_yaml(ros_context, tmp_path,
                                                                                     scenario_poses):
    plant = load_plant()
    readings = encoder_samples(plant, scenario_poses)
    output = tmp_path / "calibrated.yaml"
    final_time = (len(readings) - 1) * TS_NS * 1e-9
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("estimate_period", value=0.5), Parameter("min_samples", value=1500),
        Parameter("final_time", value=final_time), Parameter("apply_delay", value=0.25),
        Parameter("output_file", value=str(output)), Parameter("diagnostics_period", value=0.2)])
    controller = FakeTarget("controller_node", ros_context)
    planner = FakeTarget("planner_node", ros_context, refuse="geometry.inner_length: leg 2 unreachable at home")
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, controller.node, planner.node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        # malformed input is dropped and counted, never fatal, and moves no sim time
        for msg in (joint_state([0.0, 0.1, 0.2]), joint_state([0.0, 0.1, np.inf, 0.3], stamp_ns=10**18),
                    joint_state([0.0, 0.1, 0.2, 0.3], names=("a", "b", "c", "d"))):
            probe.pub.publish(msg)
        assert feed(executor, node, probe.pub, scenario_messages(readings))
        assert ros_helpers.spin_until(executor, lambda: node.session.final_done and controller.calls and planner.calls
                                      and not node.session.queued_calls(), timeout_sec=60.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.5)
        status, values = probe.status()
    print(f"\nnode status: {status.message}; {values}")
    assert int(values["malformed_joint_states"]) == 3 and values["final"] == "True"
    assert int(values["samples_fit"]) > 1500 and values["rank"] == "21/21"
    assert float(values["condition_number"]) > 1.0 and float(values["observability_O1"]) > 0.0
    assert status.message.startswith(f"final estimate at t = {final_time:.3f} s: converged")
    # estimates: 28 values then 28 std; the last one published is the final solve's
    assert probe.estimates and all(len(m.data) == 56 for m in probe.estimates)
    assert len(probe.estimates) == node.session.counters["estimates_published"]
    np.testing.assert_array_equal(probe.estimates[-1].data[:28], node.session.result.parameters)
    assert np.all(np.array(probe.estimates[-1].data[28:]) >= 0.0)
    # one atomic call per target and adoption: the seven geometry arrays and the apply time,
    # a batch's closing stamp (on the 0.5 s grid) plus apply_delay
    applications = node.session.counters["applied"]
    assert applications >= 1 and len(controller.calls) == len(planner.calls) == applications
    for call in controller.calls:
        assert set(call) == GEOMETRY_KEYS | {"geometry_apply_time"}
        closing = call["geometry_apply_time"] - 0.25
        assert closing == pytest.approx(round(closing / 0.5) * 0.5, abs=1e-9) and 0.5 <= closing <= final_time
    assert controller.node.get_parameter("geometry_apply_time").value == controller.calls[-1]["geometry_apply_time"]
    applied = controller.geometry_vector()
    np.testing.assert_array_equal(applied, node.session.current_parameters)
    assert np.max(np.abs(applied - load_robot().geometry.to_vector())) > 1e-4
    # a refusal is reported with its reason and leaves that node's model untouched (atomic)
    np.testing.assert_array_equal(planner.geometry_vector(), load_robot().geometry.to_vector())
    assert "planner_node refused: geometry.inner_length: leg 2 unreachable" in status.message
    assert "controller_node applied" in status.message
    assert status.level == status.WARN and values["apply_refused"] == str(applications)
    report = parameter_report(applied, plant.model.geometry.to_vector(), plant.nominal.geometry,
                              plant.model.encoder_resolution)
    print(f"applied estimate: {report}")
    assert report["accuracy_ratio"] <= 10.0
    # the YAML is the next run's model, with datum and covariance
    robot = load_robot(output)
    np.testing.assert_allclose(robot.geometry.to_vector(), applied)
    section = yaml.safe_load(output.read_text())["calibration"]
    assert np.array(section["covariance"]).shape == (28, 28)
    assert set(section["datum"]) == {"base_x[1]", "base_y[1]", "base_x[2]", "base_y[2]", "platform_x[1]",
                                     "platform_y[1]", "platform_y[3]"}
    assert section["samples"]["fit"] > 1500


@pytest.mark.timeout(120)
def test_low_excitation_is_reported_and_never_applied(ros_context, tmp_path):
    plant = load_plant()
    rng = np.random.default_rng(3)
    poses = np.array([0.03, -0.02, 0.1]) + rng.uniform(-1.0, 1.0, (1500, 3)) * [1e-3, 1e-3, 1e-2]
    readings = encoder_samples(plant, poses)
    output = tmp_path / "calibrated.yaml"
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("estimate_period", value=0.2), Parameter("min_samples", value=200),
        Parameter("sample.min_step", value=0.0), Parameter("output_file", value=str(output)),
        Parameter("final_time", value=(len(readings) - 1) * TS_NS * 1e-9), Parameter("diagnostics_period", value=0.2)])
    controller = FakeTarget("controller_node", ros_context)
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, controller.node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, scenario_messages(readings))
        assert ros_helpers.spin_until(executor, lambda: node.session.final_done, timeout_sec=60.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
        status, values = probe.status()
    print(f"\nlow excitation status: {status.message}")
    assert status.level == status.WARN and "insufficient excitation" in status.message
    assert values["converged"] == "False" and len(probe.estimates) >= 4
    assert controller.calls == [] and not output.exists()
    # the published std stays at the manufacturing tolerance for what the data cannot see
    std = np.array(probe.estimates[-1].data[28:52])
    assert np.max(std) >= 1.5e-4


@pytest.mark.timeout(120)
def test_with_eccentricity_terms_each_estimate_is_36_values_then_36_stds(ros_context, scenario_poses):
    readings = encoder_samples(load_plant(), scenario_poses[:1500])
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("eccentricity_terms", value=True), Parameter("estimate_period", value=1.0),
        Parameter("final_time", value=(len(readings) - 1) * TS_NS * 1e-9), Parameter("apply", value=False)])
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, scenario_messages(readings))
        assert ros_helpers.spin_until(executor, lambda: node.session.final_done and probe.estimates, timeout_sec=60.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
    assert len(probe.estimates) == node.session.counters["estimates_published"]
    assert all(len(m.data) == 72 for m in probe.estimates)
    dims = probe.estimates[-1].layout.dim
    assert [(d.label, d.size, d.stride) for d in dims] == [("value_then_std", 2, 72), ("parameter", 36, 36)]
    np.testing.assert_array_equal(probe.estimates[-1].data[:36], node.session.result.parameters)
    assert node.session.parameter_names[28] == "eccentricity_sin[1]"


@pytest.mark.timeout(180)
def test_external_mode_pairs_poses_by_stamp_in_either_order_and_counts_glitches(ros_context, scenario_poses):
    plant = load_plant()
    poses = scenario_poses[::2]
    readings = encoder_samples(plant, poses)
    rng = np.random.default_rng(5)
    glitched = rng.choice(len(readings), 40, replace=False)
    readings[glitched, rng.integers(0, 4, 40)] += 500 * plant.model.encoder_resolution
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="external"), Parameter("external.add_noise", value=True),
        Parameter("external.noise_seed", value=9), Parameter("estimate_period", value=0.5),
        Parameter("min_samples", value=1000), Parameter("apply", value=False),
        Parameter("final_time", value=(len(readings) - 1) * TS_NS * 1e-9), Parameter("diagnostics_period", value=0.2)])
    probe = Probe(ros_context)
    pose_pub = probe.node.create_publisher(PoseStamped, "ground_truth/pose",
                                           QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: pose_pub.get_subscription_count() > 0, 10.0)
        bad = PoseStamped()
        bad.pose.position.x = float("nan")
        pose_pub.publish(bad)
        for start in range(0, len(readings), 100):
            for k in range(start, min(start + 100, len(readings))):
                msg = PoseStamped()
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(TS_NS * k, 1_000_000_000)
                msg.pose.position.x, msg.pose.position.y = float(poses[k, 0]), float(poses[k, 1])
                msg.pose.orientation.z, msg.pose.orientation.w = np.sin(poses[k, 2] / 2), np.cos(poses[k, 2] / 2)
                if k % 2:                     # either may come first
                    pose_pub.publish(msg)
                    probe.pub.publish(joint_state(readings[k], stamp_ns=TS_NS * k))
                else:
                    probe.pub.publish(joint_state(readings[k], stamp_ns=TS_NS * k))
                    pose_pub.publish(msg)
            target = min(start + 100, len(readings))
            ros_helpers.spin_until(executor, lambda: node.session.counters["joint_states"] >= target
                                   and node.session.counters["poses"] >= target + 1, 5.0, step_sec=0.001)
        assert ros_helpers.spin_until(executor, lambda: node.session.final_done, timeout_sec=60.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
        status, values = probe.status()
    print(f"\nexternal mode: {status.message}; outliers {values['outliers']}")
    assert int(values["malformed_poses"]) == 1 and int(values["unmatched_dropped"]) == 0
    assert node.session.counters["samples"] == len(readings) and node.session.counters["kept"] > 1500
    assert 20 <= int(values["outliers"]) <= 40          # the fit share of the 40 glitches
    assert values["converged"] == "True"
    report = parameter_report(np.array(probe.estimates[-1].data[:28]), plant.model.geometry.to_vector(),
                              plant.nominal.geometry, plant.model.encoder_resolution)
    print(f"external estimate: {report}")
    assert report["param_abs_rms_um_after"] < 30.0


def test_diagnostics_keep_coming_on_sim_time_without_a_clock(ros_context):
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("diagnostics_period", value=0.1)])
    probe = Probe(ros_context)
    with ros_helpers.executor_for(ros_context, node, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: len(probe.diagnostics) >= 2, timeout_sec=10.0)
    status, values = probe.status()
    assert status.name == "calibration_node: calibration" and "collecting" in status.message


def calibration_process(domain, *params):
    env = ros_helpers.ros_env(domain)
    root = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = os.pathsep.join([str(root / "crosshead_model"), str(root / "calibration_node"),
                                         env.get("PYTHONPATH", "")])
    args = [a for p in params for a in ("-p", p)]
    program = "from crosshead_calibration.calibration_node import main; raise SystemExit(main())"
    return subprocess.Popen([sys.executable, "-c", program,
                             "--ros-args", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


@pytest.mark.timeout(120)
def test_sigint_makes_the_final_solve_with_every_sample_and_a_recorder_gets_it(ros_context, scenario_poses):
    readings = encoder_samples(load_plant(), scenario_poses[:1500])
    proc = calibration_process(ros_context.get_domain_id(), "diagnostics_period:=0.2", "estimate_period:=1.0")
    try:
        probe = Probe(ros_context)
        with ros_helpers.executor_for(ros_context, probe.node) as executor:
            def status_values():
                return probe.status()[1] if any(s.name.startswith("calibration_node") for m in probe.diagnostics
                                                for s in m.status) else {}

            assert ros_helpers.spin_until(executor, lambda: status_values() and probe.pub.get_subscription_count(),
                                          timeout_sec=60.0)
            for msg in scenario_messages(readings):
                probe.pub.publish(msg)
            assert ros_helpers.spin_until(
                executor, lambda: status_values().get("joint_states_received") == str(len(readings))
                and status_values().get("solves") == "2" and len(probe.estimates) == 2, timeout_sec=30.0), \
                status_values()
            before = len(probe.estimates)
            assert status_values()["final"] == "False" and before == 2
            proc.send_signal(signal.SIGINT)
            assert ros_helpers.spin_until(executor, lambda: status_values().get("final") == "True"
                                          and len(probe.estimates) == before + 1, timeout_sec=30.0)
            out, _ = proc.communicate(timeout=30)
            assert proc.returncode == 0, out
            values = status_values()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # the final solve used every sample kept: all of them are fit or held out
    assert int(values["samples_fit"]) + int(values["samples_held_out"]) == int(values["samples_kept"])
    assert int(values["samples_kept"]) > 1000 and values["solves"] == "3"
    assert "final solve at t = 2.998 s" in out


@pytest.mark.parametrize("name, value, match", [
    ("mode", "laser", "parameter 'mode': expected one of self, external, got 'laser'"),
    ("robot_file", "/nonexistent/robot.yaml", "parameter 'robot_file'"),
    ("estimate_period", "fast", "parameter 'estimate_period': expected a double in 0.01 .. 3600.0, got 'fast'"),
    ("estimate_period", 0.0, "parameter 'estimate_period': expected a double in 0.01 .. 3600.0, got 0.0"),
    ("final_time", -1.0, "parameter 'final_time'"),
    ("apply_delay", float("nan"), "parameter 'apply_delay'"),
    ("external.noise_seed", 1.5, "parameter 'external.noise_seed': expected an integer"),
    ("reject_threshold", 2.0, "parameter 'reject_threshold': expected more than huber_threshold"),
    ("target_nodes", ["controller node"], "parameter 'target_nodes'"),
    ("output_file", "/nonexistent/folder/out.yaml", "parameter 'output_file'.*does not exist"),
    ("eccentricity_terms", "yes", "parameter 'eccentricity_terms': expected a bool, got 'yes'"),
    ("eccentricity_sigma", 0.0, "parameter 'eccentricity_sigma': expected a double in 1e-06 .. 0.1, got 0.0"),
])
def test_bad_start_configuration_is_refused_with_the_parameter_named(ros_context, name, value, match):
    with pytest.raises(StartupError, match=match):
        CalibrationNode(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


@pytest.mark.timeout(180)
def test_the_real_controller_and_planner_nodes_take_the_calibrated_geometry(ros_context, scenario_poses):
    """Interface check against the suite's own nodes: they accept the one atomic call."""
    from crosshead_controller import controller_node
    from crosshead_planner import planner_node
    readings = encoder_samples(load_plant(), scenario_poses)
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("estimate_period", value=0.5), Parameter("min_samples", value=1500),
        Parameter("final_time", value=(len(readings) - 1) * TS_NS * 1e-9)])
    controller = controller_node.ControllerNode(context=ros_context)
    planner = planner_node.PlannerNode(context=ros_context)
    probe = Probe(ros_context)
    nominal = load_robot().geometry.to_vector()

    def geometry_of(target):
        return np.concatenate([target.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS])

    with ros_helpers.executor_for(ros_context, node, controller, planner, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: probe.pub.get_subscription_count() > 0, 10.0)
        assert feed(executor, node, probe.pub, scenario_messages(readings))
        done = ros_helpers.spin_until(
            executor, lambda: node.session.final_done and node.session.apply_status
            and all(v.startswith("applied") for v in node.session.apply_status.values()), timeout_sec=60.0)
        assert done, node.status().message
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
    applied = node.session.current_parameters
    assert np.max(np.abs(applied - nominal)) > 1e-4
    np.testing.assert_allclose(geometry_of(controller), applied)
    np.testing.assert_allclose(geometry_of(planner), applied)
    assert controller.get_parameter("geometry_apply_time").value > 0.0
