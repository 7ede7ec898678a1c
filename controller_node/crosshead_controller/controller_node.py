"""The controller node: a thin ROS 2 shell around ``controller.Controller``.

Topics (relative names; DESIGN §3):
- subscribes ``joint_states`` (sensor_msgs/JointState) and ``trajectory``
  (trajectory_msgs/JointTrajectory, transient local, so a late start still gets the plan);
- publishes ``drive_commands`` (sensor_msgs/JointState: names drive_1..4, effort = torques,
  header.stamp = the answered state's stamp) once per received state, from the state
  callback; ``effort_controller/commands`` (std_msgs/Float64MultiArray) when
  ``publish_effort_commands`` is set; ``estimated_pose`` (geometry_msgs/PoseStamped);
  ``/diagnostics``.
- services ``estop`` and ``reset`` (std_srvs/Trigger).

Time is the stamp of the state being answered; the node's clock is used only for the
wall-time diagnostics and the missing-state watchdog. Parameters are described in
``parameters.py``; changes are validated as a whole (a refused change names the reason)
and applied between two steps, bumpless; the seven ``geometry.*`` set in one atomic call
swap the model between two steps.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from crosshead_model.errors import CrossheadError
from crosshead_model.geometry import DRIVE_NAMES, load_robot

from .controller import Controller
from .errors import InputError
from .messages import joint_state_arrays, trajectory_from_msg
from .parameters import ParameterSpec, geometry_from_values, parameter_specs, settings_from_values


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    d = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None and isinstance(spec.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high))]
    elif spec.low is not None and isinstance(spec.default, int) and not isinstance(spec.default, bool):
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    return d


#: Writer history of the per-step streams (4 s at 500 Hz).
STREAM_DEPTH = 2000


class Throttle:
    """At most one message per key every ``period`` seconds of wall time."""

    def __init__(self, period: float):
        self.period = period
        self._last: dict[str, float] = {}

    def ready(self, key: str) -> bool:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self.period:
            self._last[key] = now
            return True
        return False


class ControllerNode(Node):
    """See the module docstring.

    Raises:
        ValueError: the robot file or an initial parameter is invalid (the message says which).
    """

    def __init__(self, **node_kwargs: Any):
        super().__init__("controller_node", **node_kwargs)
        self.declare_parameter("robot_file", "", ParameterDescriptor(
            description="robot YAML the controller believes in; empty = the default robot", read_only=True))
        robot_file = self.get_parameter("robot_file").value
        self.model = load_robot(robot_file or None)
        self.specs = {s.name: s for s in parameter_specs(self.model.geometry)}
        for spec in self.specs.values():
            if spec.name != "robot_file":
                try:
                    self.declare_parameter(spec.name, spec.default, _descriptor(spec))
                except ParameterException as exc:
                    override = getattr(self, "_parameter_overrides", {}).get(spec.name)
                    got = repr(override.value) if override is not None else str(exc)
                    raise ValueError(f"parameter {spec.name}: expected {spec.expected()}, got {got}") from None
        self.values = {name: self.get_parameter(name).value for name in self.specs}
        settings = settings_from_values(self.values)
        self.model = self.model.with_geometry(geometry_from_values(self.model, self.values))
        self.controller = Controller(self.model, settings, window=int(self.values["compute_window"]))
        self.throttle = Throttle(float(self.values["warn_period"]))
        self.refused = {"joint_states": 0, "trajectory": 0, "parameters": 0}
        self.answered = 0
        self.last_status = "waiting for joint_states"
        self.last_message = ""
        self._last_state_wall: float | None = None
        self._watchdog_active = False
        self.watchdog_events = 0
        self._pending: tuple[dict[str, Any], Any, Any] | None = None

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        # a deep writer history for the streams a recorder keeps: a reliable reader that lags
        # (the recorder never holds the loop up) loses nothing until it is this far behind
        streamed = QoSProfile(depth=STREAM_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        # depth 5: replans published in quick succession are all seen (the latest start wins)
        latched = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_command = self.create_publisher(JointState, "drive_commands", streamed)
        self.pub_effort = (self.create_publisher(Float64MultiArray, "effort_controller/commands", reliable)
                           if self.values["publish_effort_commands"] else None)
        self.pub_pose = self.create_publisher(PoseStamped, "estimated_pose", streamed)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", reliable)
        self.create_subscription(JointState, "joint_states", self._on_joint_state, reliable)
        self.create_subscription(JointTrajectory, "trajectory", self._on_trajectory, latched)
        self.create_service(Trigger, "estop", self._on_estop)
        self.create_service(Trigger, "reset", self._on_reset)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(float(self.values["diagnostics_period"]), self.publish_diagnostics,
                                             clock=steady)
        self._watchdog_timer = self.create_timer(min(0.02, float(self.values["state_timeout"]) / 2),
                                                 self._on_watchdog, clock=steady)
        self._command = JointState()
        self._command.name = list(DRIVE_NAMES)
        self._pose = PoseStamped()
        self._pose.header.frame_id = "world"
        self._effort = Float64MultiArray()
        self.get_logger().info(f"strategy {settings.strategy}, redundancy {settings.redundancy}, "
                               f"Ts = {settings.period} s, robot {robot_file or 'default'}")

    # -- warnings --------------------------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        self.last_message = text
        if self.throttle.ready(key):
            self.get_logger().warning(text)

    # -- inputs ----------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            positions, velocities = joint_state_arrays(msg)
        except InputError as exc:
            self.refused["joint_states"] += 1
            self._warn("joint_states", f"dropped joint_states: {exc}")
            return
        self._last_state_wall = time.monotonic()
        if self._watchdog_active:
            self._watchdog_active = False
            self.get_logger().info("joint_states are back")
        stamp = msg.header.stamp
        out = self.controller.step(stamp.sec + stamp.nanosec * 1e-9, positions, velocities)
        self.last_status = out.status
        if out.message:
            self._warn(out.status if out.status != "ok" else "note", out.message)
        cmd = self._command
        cmd.header.stamp = stamp
        cmd.effort = out.torques.tolist()
        self.pub_command.publish(cmd)
        if self.pub_effort is not None:
            self._effort.data = out.torques.tolist()
            self.pub_effort.publish(self._effort)
        self.answered += 1
        if out.estimate is not None:
            p = self._pose
            p.header.stamp = stamp
            x, y, psi = out.estimate.pose
            p.pose.position.x, p.pose.position.y = float(x), float(y)
            p.pose.orientation.z, p.pose.orientation.w = math.sin(psi / 2), math.cos(psi / 2)
            self.pub_pose.publish(p)

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        try:
            traj = trajectory_from_msg(msg)
        except InputError as exc:
            self.refused["trajectory"] += 1
            self._warn("trajectory", f"dropped trajectory: {exc}")
            return
        self.controller.set_trajectory(traj)
        self.get_logger().info(f"trajectory of {traj.num_knots} knots from t = {traj.start_time:.3f} s "
                               f"to {traj.end_time:.3f} s")

    def _on_watchdog(self) -> None:
        last = self._last_state_wall
        if last is None or time.monotonic() - last < float(self.values["state_timeout"]):
            return
        if not self._watchdog_active:
            self._watchdog_active = True
            self.watchdog_events += 1
            self._warn("stale", f"no joint_states for {self.values['state_timeout']} s: zero torque")
        self.last_status = "stale"
        if self.pub_effort is not None:
            self._effort.data = [0.0] * 4
            self.pub_effort.publish(self._effort)

    # -- services --------------------------------------------------------------------------------
    def _on_estop(self, request, response):
        self.controller.estop()
        self.get_logger().warning("emergency stop: zero torque until reset")
        response.success = True
        response.message = "emergency stop: zero torque until reset"
        return response

    def _on_reset(self, request, response):
        was = self.controller.estopped
        self.controller.reset()
        response.success = True
        response.message = ("estop cleared: holding the current pose, strategy restarts from zero torque"
                            if was else "reset: holding the current pose")
        self.get_logger().info(response.message)
        return response

    # -- parameters --------------------------------------------------------------------------------
    def _check_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in self.specs}
        if not changes:
            return SetParametersResult(successful=True)
        values = {**self.values, **changes}
        try:
            for name, value in changes.items():
                default = self.specs[name].default
                if isinstance(default, list) and (value is None or len(value) == 0):
                    raise ValueError(f"{name} must be a list of numbers, got {value!r}")
            settings = settings_from_values(values)
            geometry = None
            model = self.controller.model
            if any(k.startswith("geometry.") for k in changes):
                geometry = geometry_from_values(model, values)
                model = model.with_geometry(geometry)
            settings.validate(model)
        except (CrossheadError, ValueError, TypeError) as exc:
            self.refused["parameters"] += 1
            reason = str(exc)
            self._warn("parameters", f"refused parameter change: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self._pending = (values, settings, geometry)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        if self._pending is None:
            return
        values, settings, geometry = self._pending
        self._pending = None
        self.values = values
        self.throttle.period = float(values["warn_period"])
        if geometry is not None:
            self.controller.set_geometry(geometry)
        if settings != self.controller.settings:
            self.controller.configure(settings)

    # -- diagnostics -------------------------------------------------------------------------------
    def diagnostics_status(self) -> DiagnosticStatus:
        c = self.controller
        p50, p99 = c.compute_time_percentiles()
        status = DiagnosticStatus(name="crosshead/controller_node", hardware_id="crosshead")
        refused = sum(self.refused.values()) + c.counters["invalid"] + c.counters["stale"]
        if c.estopped:
            status.level, status.message = DiagnosticStatus.ERROR, "emergency stop: zero torque"
        elif self.last_status == "stale":
            status.level, status.message = DiagnosticStatus.WARN, \
                f"no joint_states for more than {self.values['state_timeout']} s: zero torque"
        elif self.last_status in ("fk_failed", "invalid"):
            status.level, status.message = DiagnosticStatus.ERROR, self.last_message
        elif self.answered == 0:
            status.level, status.message = DiagnosticStatus.WARN, "waiting for joint_states"
        else:
            status.level, status.message = DiagnosticStatus.OK, f"running {c.settings.strategy}"
        kv = {
            "strategy": c.settings.strategy, "redundancy": c.settings.redundancy,
            "answered_states": self.answered,
            "compute_us_p50": f"{p50 * 1e6:.1f}", "compute_us_p99": f"{p99 * 1e6:.1f}",
            "saturated_steps": c.counters["saturated_steps"],
            "fk_residual_um": f"{c.last_residual * 1e6:.3f}",
            "refused_inputs": refused,
            "refused_joint_states": self.refused["joint_states"] + c.counters["invalid"],
            "refused_trajectories": self.refused["trajectory"],
            "refused_parameters": self.refused["parameters"],
            "stale_states": c.counters["stale"], "repeated_states": c.counters["repeated"],
            "fk_failures": c.counters["fk_failed"], "watchdog_events": self.watchdog_events,
            "clamped_references": c.counters["clamped"],
            "unreachable_references": c.counters["unreachable_reference"],
            "antibacklash_infeasible": c.counters["resolution_infeasible"],
            "estop": c.estopped, "last_message": self.last_message,
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in kv.items()]
        return status

    def publish_diagnostics(self) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.diagnostics_status()]
        self.pub_diagnostics.publish(msg)


def main(args=None) -> int:
    """Run the controller node until shut down; returns the process exit code."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = ControllerNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (CrossheadError, ValueError) as exc:
        print(f"controller_node: {exc}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
