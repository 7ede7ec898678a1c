"""calibration_node in-process: collects joint_states, publishes estimates, applies atomically.

A fake controller and planner expose the geometry.* parameters and record every set call;
the samples are the default plant's quantized encoder readings along the planner's
`calibration` scenario.
"""

import os

import numpy as np
import pytest
import yaml

import rclpy
from rclpy.parameter import Parameter  # noqa: E402
from rcl_interfaces.msg import SetParametersResult  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from crosshead_model.geometry import GEOMETRY_FIELDS, load_robot  # noqa: E402
from crosshead_model.plant import load_plant  # noqa: E402
from crosshead_calibration.calibration_node import CalibrationNode  # noqa: E402
from crosshead_calibration.sampling import encoder_samples  # noqa: E402
from crosshead_calibration.scoring import parameter_report  # noqa: E402

import ros_helpers  # noqa: E402

DOMAINS = iter(range(40, 50))


@pytest.fixture
def context():
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    with ros_helpers.ros_context(next(DOMAINS)) as ctx:
        yield ctx


class FakeTarget:
    """A node declaring the geometry.* parameters; records each set call's parameter names."""

    def __init__(self, name, context, *, refuse=None):
        self.refuse = refuse
        self.node = rclpy.create_node(name, context=context)
        for key, value in load_robot().geometry.to_parameters().items():
            self.node.declare_parameter(key, value)
        self.calls = []
        self.node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params):
        self.calls.append(sorted(p.name for p in params))
        if self.refuse:
            return SetParametersResult(successful=False, reason=self.refuse)
        return SetParametersResult(successful=True)

    def geometry_vector(self):
        return np.concatenate([self.node.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS])


def joint_state(angles, names=("drive_1", "drive_2", "drive_3", "drive_4"), stamp_ns=0):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.name = list(names)
    msg.position = [float(a) for a in angles]
    return msg


def feed(executor, node, publisher, readings, *, burst=100):
    """Publish readings in bursts, spinning until the node has taken each burst (or 2 s)."""
    base = node.counters["joint_states"]
    for start in range(0, len(readings), burst):
        chunk = readings[start:start + burst]
        for k, angles in enumerate(chunk):
            publisher.publish(joint_state(angles, stamp_ns=2_000_000 * (start + k)))
        target = base + start + len(chunk)
        ros_helpers.spin_until(executor, lambda: node.counters["joint_states"] >= target, timeout_sec=2.0,
                               step_sec=0.001)


def make_probe(context):
    probe = rclpy.create_node("probe", context=context)
    estimates, diagnostics = [], []
    probe.create_subscription(Float64MultiArray, "calibration/estimate", estimates.append, 10)
    probe.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    pub = probe.create_publisher(JointState, "joint_states", QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
    return probe, pub, estimates, diagnostics


def status_values(diagnostics):
    """The calibration node's latest status (other nodes on the domain publish /diagnostics too)."""
    mine = [st for msg in diagnostics for st in msg.status if st.name.startswith("calibration_node")]
    status = mine[-1] if mine else diagnostics[-1].status[0]
    return status, {kv.key: kv.value for kv in status.values}


@pytest.mark.timeout(180)
def test_node_calibrates_applies_atomically_and_writes_a_loadable_yaml(context, tmp_path, scenario_poses):
    plant = load_plant()
    readings = encoder_samples(plant, scenario_poses)
    output = tmp_path / "calibrated.yaml"
    node = CalibrationNode(context=context, parameter_overrides=[
        Parameter("estimate_period", value=0.3), Parameter("min_samples", value=1500),
        Parameter("output_file", value=str(output)), Parameter("diagnostics_period", value=0.2)])
    controller = FakeTarget("controller_node", context)
    planner = FakeTarget("planner_node", context, refuse="geometry.inner_length: leg 2 unreachable at home")
    probe, pub, estimates, diagnostics = make_probe(context)
    with ros_helpers.executor_for(context, node, controller.node, planner.node, probe) as executor:
        assert ros_helpers.spin_until(executor, lambda: pub.get_subscription_count() > 0, 10.0)
        # malformed input is dropped and counted, never fatal
        pub.publish(joint_state([0.0, 0.1, 0.2]))
        pub.publish(joint_state([0.0, 0.1, np.nan, 0.3]))
        pub.publish(joint_state([0.0, 0.1, 0.2, 0.3], names=("a", "b", "c", "d")))
        assert ros_helpers.spin_until(executor, lambda: node.counters["joint_states"] == 3, 5.0)
        feed(executor, node, pub, readings)
        done = ros_helpers.spin_until(executor, lambda: controller.calls and planner.calls and output.exists(),
                                      timeout_sec=90.0)
        # let it digest the rest of the samples and settle again
        ros_helpers.spin_until(executor, lambda: node.converged and node.counters["kept"] == node.estimator.fit_count
                               + node.estimator.holdout_count + node.estimator.rejected_input, timeout_sec=30.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.5)
        status, values = status_values(diagnostics)
        assert done, f"not applied: {status.message}; {values}"
    print(f"\nnode status: {status.message}; {values}")
    assert int(values["malformed_joint_states"]) == 3
    assert int(values["samples_fit"]) > 1500
    assert values["rank"] == "21/21"
    assert float(values["condition_number"]) > 1.0 and float(values["observability_O1"]) > 0.0
    assert "converged" in status.message
    # estimates: 28 values then 28 std
    assert estimates and all(len(m.data) == 56 for m in estimates)
    final = np.array(estimates[-1].data)
    assert np.all(final[28:] >= 0.0)
    # one atomic call per target carrying all seven geometry parameters
    expected = sorted(f"geometry.{f}" for f in GEOMETRY_FIELDS)
    applications = node.counters["applied"]
    assert applications >= 1
    assert controller.calls == [expected] * applications and planner.calls == [expected] * applications
    applied = controller.geometry_vector()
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
def test_low_excitation_is_reported_and_never_applied(context, tmp_path):
    plant = load_plant()
    rng = np.random.default_rng(3)
    poses = np.array([0.03, -0.02, 0.1]) + rng.uniform(-1.0, 1.0, (1500, 3)) * [1e-3, 1e-3, 1e-2]
    readings = encoder_samples(plant, poses)
    output = tmp_path / "calibrated.yaml"
    node = CalibrationNode(context=context, parameter_overrides=[
        Parameter("estimate_period", value=0.2), Parameter("min_samples", value=200),
        Parameter("sample.min_step", value=0.0), Parameter("output_file", value=str(output)),
        Parameter("diagnostics_period", value=0.2)])
    controller = FakeTarget("controller_node", context)
    probe, pub, estimates, diagnostics = make_probe(context)
    with ros_helpers.executor_for(context, node, controller.node, probe) as executor:
        assert ros_helpers.spin_until(executor, lambda: pub.get_subscription_count() > 0, 10.0)
        feed(executor, node, pub, readings)
        assert ros_helpers.spin_until(
            executor, lambda: len(estimates) >= 4 and diagnostics
            and "insufficient excitation" in diagnostics[-1].status[0].message, timeout_sec=60.0)
        status, values = status_values(diagnostics)
    print(f"\nlow excitation status: {status.message}")
    assert status.level == status.WARN
    assert values["converged"] == "False"
    assert controller.calls == [] and not output.exists()
    # the published std stays at the manufacturing tolerance for what the data cannot see
    std = np.array(estimates[-1].data[28:52])
    assert np.max(std) >= 1.5e-4


def test_invalid_parameter_changes_are_refused_with_a_reason(context, tmp_path):
    node = CalibrationNode(context=context)
    try:
        result = node.set_parameters([Parameter("output_file", value=str(tmp_path / "missing" / "x.yaml"))])
        assert not result[0].successful and "output_file" in result[0].reason
        result = node.set_parameters([Parameter("target_nodes", value=["controller_node", ""])])
        assert not result[0].successful and "target_nodes" in result[0].reason
        result = node.set_parameters([Parameter("sample.min_step", value=-1.0)])
        assert not result[0].successful
        assert node.set_parameters([Parameter("min_samples", value=700)])[0].successful
        assert node.monitor.min_samples == 700
    finally:
        node.destroy_node()


@pytest.mark.timeout(180)
def test_external_mode_matches_poses_by_stamp_and_counts_glitches(context, scenario_poses):
    from geometry_msgs.msg import PoseStamped
    plant = load_plant()
    poses = scenario_poses[::2]
    readings = encoder_samples(plant, poses)
    rng = np.random.default_rng(5)
    glitched = rng.choice(len(readings), 40, replace=False)
    readings[glitched, rng.integers(0, 4, 40)] += 500 * plant.model.encoder_resolution
    node = CalibrationNode(context=context, parameter_overrides=[
        Parameter("mode", value="external"), Parameter("external.add_noise", value=True),
        Parameter("estimate_period", value=0.3), Parameter("min_samples", value=1000),
        Parameter("apply", value=False), Parameter("diagnostics_period", value=0.2)])
    probe, pub, estimates, diagnostics = make_probe(context)
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    pose_pub = probe.create_publisher(PoseStamped, "ground_truth/pose",
                                      QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
    with ros_helpers.executor_for(context, node, probe) as executor:
        assert ros_helpers.spin_until(executor, lambda: pose_pub.get_subscription_count() > 0, 10.0)
        bad = PoseStamped()
        bad.pose.position.x = float("nan")
        pose_pub.publish(bad)
        for start in range(0, len(readings), 100):
            for k in range(start, min(start + 100, len(readings))):
                stamp = 2_000_000 * k
                msg = PoseStamped()
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
                msg.pose.position.x, msg.pose.position.y = float(poses[k, 0]), float(poses[k, 1])
                msg.pose.orientation.z, msg.pose.orientation.w = np.sin(poses[k, 2] / 2), np.cos(poses[k, 2] / 2)
                if k % 2:                     # either may come first
                    pose_pub.publish(msg)
                    pub.publish(joint_state(readings[k], stamp_ns=stamp))
                else:
                    pub.publish(joint_state(readings[k], stamp_ns=stamp))
                    pose_pub.publish(msg)
            target = min(start + 100, len(readings))
            ros_helpers.spin_until(executor, lambda: node.counters["joint_states"] >= target, 2.0, step_sec=0.001)
        assert ros_helpers.spin_until(executor, lambda: node.converged, timeout_sec=60.0)
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.5)
        status, values = status_values(diagnostics)
    print(f"\nexternal mode: {status.message}; outliers {values['outliers']}")
    assert int(values["malformed_poses"]) == 1
    assert node.counters["kept"] > 1500
    assert 20 <= int(values["outliers"]) <= 40          # the fit share of the 40 glitches
    report = parameter_report(np.array(estimates[-1].data[:28]), plant.model.geometry.to_vector(),
                              plant.nominal.geometry, plant.model.encoder_resolution)
    print(f"external estimate: {report}")
    assert report["param_abs_rms_um_after"] < 30.0


def test_diagnostics_keep_coming_on_sim_time_without_a_clock(context):
    node = CalibrationNode(context=context, parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("diagnostics_period", value=0.1)])
    probe, _, _, diagnostics = make_probe(context)
    with ros_helpers.executor_for(context, node, probe) as executor:
        assert ros_helpers.spin_until(executor, lambda: len(diagnostics) >= 2, timeout_sec=10.0)
    status, values = status_values(diagnostics)
    assert status.name == "calibration_node: calibration" and "collecting" in status.message


@pytest.mark.timeout(120)
def test_main_runs_as_a_process_and_stops_cleanly_on_sigint(context):
    import signal
    import subprocess
    import sys
    from pathlib import Path
    domain = context.get_domain_id()
    env = ros_helpers.ros_env(domain)
    root = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = os.pathsep.join([str(root / "crosshead_model"), str(root / "calibration_node"),
                                         env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([sys.executable, "-c", "from crosshead_calibration.calibration_node import main; main()",
                             "--ros-args", "-p", "diagnostics_period:=0.2"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        probe, _, _, diagnostics = make_probe(context)
        with ros_helpers.executor_for(context, probe) as executor:
            assert ros_helpers.spin_until(executor, lambda: any(
                s.name == "calibration_node: calibration" for m in diagnostics for s in m.status), timeout_sec=60.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("name, value, match", [
    ("mode", "laser", "mode must be one of self, external"),
    ("robot_file", "/nonexistent/robot.yaml", "robot_file"),
])
def test_bad_start_configuration_is_refused_with_the_parameter_named(context, name, value, match):
    from crosshead_calibration.estimator import CalibrationError
    with pytest.raises(CalibrationError, match=match):
        CalibrationNode(context=context, parameter_overrides=[Parameter(name, value=value)])


@pytest.mark.timeout(180)
def test_the_real_controller_and_planner_nodes_take_the_calibrated_geometry(context, scenario_poses):
    """Interface check against the suite's own nodes: they accept the one atomic call."""
    from crosshead_controller import controller_node
    from crosshead_planner import planner_node
    plant = load_plant()
    readings = encoder_samples(plant, scenario_poses)
    node = CalibrationNode(context=context, parameter_overrides=[
        Parameter("estimate_period", value=0.3), Parameter("min_samples", value=1500)])
    controller = controller_node.ControllerNode(context=context)
    planner = planner_node.PlannerNode(context=context)
    probe, pub, estimates, diagnostics = make_probe(context)
    nominal = load_robot().geometry.to_vector()

    def geometry_of(target):
        return np.concatenate([target.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS])

    with ros_helpers.executor_for(context, node, controller, planner, probe) as executor:
        assert ros_helpers.spin_until(executor, lambda: pub.get_subscription_count() > 0, 10.0)
        feed(executor, node, pub, readings)
        done = ros_helpers.spin_until(
            executor, lambda: node._apply_status and all(v == "applied" for v in node._apply_status.values()),
            timeout_sec=60.0)
        status = node.status()
        assert done, status.message
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3)
    applied = node.current_parameters
    assert np.max(np.abs(applied - nominal)) > 1e-4
    np.testing.assert_allclose(geometry_of(controller), applied)
    np.testing.assert_allclose(geometry_of(planner), applied)
