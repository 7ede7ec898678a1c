"""calibration_node on a robot without redundancy, the Delta 3-PRS, in-process.

Asked for self mode (the default) with the Delta robot file, the node says in one log line
why it calibrates in external mode instead, pairs joint_states of slider_1..slider_3 with
ground_truth/pose (x, y, z) by stamp, publishes the 18 parameters and their 18 std, and
applies the Delta's six geometry.* arrays, atomically with an apply time, to a recording
target and to the real controller node. The samples are the default Delta plant's readings
(1 um counts) at 250 Hz for 20 s along a Lissajous motion through its workspace, the measured pose
with the simulated tracker's 10 um noise.
"""

from importlib import resources

import numpy as np
import pytest
from calibration_ros import FakeTarget, Probe, joint_state
from geometry_msgs.msg import PoseStamped
from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

import ros_helpers
from crosshead_calibration.calibration_node import CalibrationNode
from crosshead_calibration.sampling import plant_readings, workspace_excitation
from crosshead_calibration.scoring import report_section
from crosshead_model import delta_3prs
from crosshead_model.delta_3prs import DELTA_3PRS as D

ROBOT_FILE = str(resources.files("crosshead_model").joinpath(delta_3prs.ROBOT_FILE))
REASON = ("delta_3prs has no redundant drive: encoders alone cannot see its geometry; "
          "calibrating in external mode from ground_truth/pose")
STEP_NS = 4_000_000
GEOMETRY_KEYS = {f"geometry.{f}" for f in D.geometry_fields}


def pose_message(q, stamp_ns):
    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in q)
    msg.pose.orientation.w = 1.0
    return msg


@pytest.mark.timeout(240)
def test_the_delta_in_self_mode_is_calibrated_in_external_mode_and_its_geometry_applied(ros_context, monkeypatch):
    from crosshead_controller.controller_node import ControllerNode
    warnings = []
    warning = RcutilsLogger.warning

    def record(self, message, **kwargs):
        warnings.append(str(message))
        return warning(self, message, **kwargs)

    monkeypatch.setattr(RcutilsLogger, "warning", record)
    plant = D.load_plant()
    poses = workspace_excitation(D, plant.model, 5000, duration=20.0)
    readings = plant_readings(plant, poses)
    final_time = (len(readings) - 1) * STEP_NS * 1e-9
    node = CalibrationNode(context=ros_context, parameter_overrides=[
        Parameter("robot_file", value=ROBOT_FILE), Parameter("external.add_noise", value=True),
        Parameter("external.noise_seed", value=9), Parameter("estimate_period", value=0.5),
        Parameter("min_samples", value=1000), Parameter("apply_delay", value=0.25),
        Parameter("final_time", value=final_time), Parameter("diagnostics_period", value=0.2),
        Parameter("target_nodes", value=["controller_node", "recording_target"])])
    assert node.session.mode == "external" and node.mechanism is D
    assert [w for w in warnings if "redundant" in w] == [REASON]
    target = FakeTarget("recording_target", ros_context, model=plant.nominal)
    controller = ControllerNode(context=ros_context, parameter_overrides=[Parameter("robot_file", value=ROBOT_FILE)])
    probe = Probe(ros_context)
    pose_pub = probe.node.create_publisher(PoseStamped, "ground_truth/pose",
                                           QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))
    with ros_helpers.executor_for(ros_context, node, target.node, controller, probe.node) as executor:
        assert ros_helpers.spin_until(executor, lambda: pose_pub.get_subscription_count() > 0
                                      and probe.pub.get_subscription_count() > 0, 10.0)
        probe.pub.publish(joint_state([0.3, 0.3, 0.3, 0.3]))        # the Crosshead's drive names: refused
        for start in range(0, len(readings), 100):
            stop = min(start + 100, len(readings))
            for k in range(start, stop):
                probe.pub.publish(joint_state(readings[k], STEP_NS * k, names=D.drive_names))
                pose_pub.publish(pose_message(poses[k], STEP_NS * k))
            ros_helpers.spin_until(executor, lambda: node.session.counters["joint_states"] >= stop + 1
                                   and node.session.counters["poses"] >= stop, 5.0, step_sec=0.001)
        done = ros_helpers.spin_until(
            executor, lambda: node.session.final_done and node.session.apply_status
            and not node.session.queued_calls(), timeout_sec=60.0)
        assert done, node.status().message
        ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.5)
        status, values = probe.status()
    print(f"\nDelta node status: {status.message}")
    assert [w for w in warnings if "redundant" in w] == [REASON]         # said once, at start
    assert status.message.startswith(f"final estimate at t = {final_time:.3f} s: converged")
    assert "external mode (no redundant drive)" in status.message
    assert values["rank"] == "12/12" and values["converged"] == "True"
    assert values["malformed_joint_states"] == "1" and values["unmatched_dropped"] == "0"
    assert node.session.counters["samples"] == len(readings)
    # estimates: the 18 parameters, then their 18 std
    assert probe.estimates and all(len(m.data) == 36 for m in probe.estimates)
    assert [(d.size, d.stride) for d in probe.estimates[-1].layout.dim] == [(2, 36), (18, 18)]
    np.testing.assert_array_equal(probe.estimates[-1].data[:18], node.session.result.parameters)
    # one atomic call per adoption with the Delta's six arrays of three and the apply time
    applied = node.session.current_parameters
    assert target.calls and all(set(c) == GEOMETRY_KEYS | {"geometry_apply_time"} for c in target.calls)
    assert all(len(c[k]) == 3 for c in target.calls for k in GEOMETRY_KEYS)
    np.testing.assert_array_equal(
        D.geometry_vector(D.with_geometry_parameters(plant.nominal, {k: target.calls[-1][k] for k in GEOMETRY_KEYS})),
        applied)
    assert node.session.apply_status["controller_node"].startswith("applied")
    controller_geometry = {k: controller.get_parameter(k).value for k in GEOMETRY_KEYS}
    np.testing.assert_allclose(D.geometry_vector(D.with_geometry_parameters(plant.nominal, controller_geometry)),
                               applied)
    assert controller.get_parameter("geometry_apply_time").value == target.calls[-1]["geometry_apply_time"]
    report = report_section(applied, plant, converged=True)
    print(f"applied Delta estimate: {report}")
    assert report["param_rms_um_after"] < 20.0 < 80.0 < report["param_rms_um_before"]
    assert report["fk_err_um_after"] < 3.0 < 100.0 < report["fk_err_um_before"]
