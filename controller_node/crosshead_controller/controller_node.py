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
swap the model between two steps, at once or, with ``geometry_apply_time`` in the same
call, at the first state stamped at or after that time.

Bad input (``messages.py`` holds the rules) is refused with the reason, counted in
/diagnostics and warned about (throttled); the node keeps everything it held. Every callback
runs inside a guard: an unexpected exception is logged with its traceback, counted
(``internal_errors``) and never ends the node.
"""
from __future__ import annotations

import math
import sys
import time
import traceback
from typing import Any, Callable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from crosshead_model.errors import CrossheadError
from crosshead_model.geometry import DRIVE_NAMES, load_robot

from .controller import FK_FAILED, INVALID, NO_POSE, NONFINITE, Controller
from .errors import InputError, SettingsError
from .messages import (check_state_stamp, check_trajectory_timing, joint_state_arrays, stamp_seconds,
                       trajectory_from_msg)
from .parameters import (ParameterSpec, check_changes, geometry_from_values, parameter_specs,
                         settings_from_values)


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
        check_changes(self.specs, self.values, running=False)
        settings = settings_from_values(self.values)
        self.model = self.model.with_geometry(geometry_from_values(self.model, self.values))
        self.controller = Controller(self.model, settings, window=int(self.values["compute_window"]))
        self.throttle = Throttle(float(self.values["warn_period"]))
        self.refused = {"joint_states": 0, "trajectory": 0, "parameters": 0}
        self.internal_errors = 0
        self.answered = 0
        self.last_status = "waiting for joint_states"
        self.last_message = ""
        self.last_missing = ""
        self._last_state_wall: float | None = None
        self._watchdog_active = False
        self.watchdog_events = 0
        self._pending: tuple[dict[str, Any], Any, Any, float] | None = None
        self._refusal: str | None = None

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
        guard = self._guarded
        self.create_subscription(JointState, "joint_states", guard("joint_states", self._on_joint_state), reliable)
        self.create_subscription(JointTrajectory, "trajectory", guard("trajectory", self._on_trajectory), latched)
        self.create_service(Trigger, "estop", guard("estop", self._on_estop, self._failed_service))
        self.create_service(Trigger, "reset", guard("reset", self._on_reset, self._failed_service))
        self.add_pre_set_parameters_callback(guard("parameters", self._precheck_parameters,
                                                   lambda exc, params: params))
        self.add_on_set_parameters_callback(guard("parameters", self._check_parameters, self._failed_parameters))
        self.add_post_set_parameters_callback(guard("parameters", self._apply_parameters))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(float(self.values["diagnostics_period"]),
                                             guard("diagnostics", self.publish_diagnostics), clock=steady)
        self._watchdog_timer = self.create_timer(min(0.02, float(self.values["state_timeout"]) / 2),
                                                 guard("watchdog", self._on_watchdog), clock=steady)
        self._command = JointState()
        self._command.name = list(DRIVE_NAMES)
        self._pose = PoseStamped()
        self._pose.header.frame_id = "world"
        self._effort = Float64MultiArray()
        self.get_logger().info(f"strategy {settings.strategy}, redundancy {settings.redundancy}, "
                               f"Ts = {settings.period} s, robot {robot_file or 'default'}")

    # -- warnings and the guard --------------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        self.last_message = text
        if self.throttle.ready(key):
            self.get_logger().warning(text)

    def _guarded(self, what: str, callback: Callable, on_error: Callable | None = None) -> Callable:
        """``callback`` inside the last line of defence: an exception that validation did not
        foresee is logged with its traceback (throttled), counted, and answered by
        ``on_error(exc, *args)`` (None when not given) instead of ending the node."""
        def run(*args):
            try:
                return callback(*args)
            except Exception as exc:  # noqa: BLE001 - nothing may end the node
                self.internal_errors += 1
                self.last_message = f"internal error in {what}: {type(exc).__name__}: {exc}"
                if self.throttle.ready(f"internal {what}"):
                    self.get_logger().error(f"{self.last_message}\n{traceback.format_exc()}")
                return None if on_error is None else on_error(exc, *args)
        return run

    @staticmethod
    def _failed_service(exc: Exception, request, response):
        response.success = False
        response.message = f"internal error: {type(exc).__name__}: {exc}"
        return response

    @staticmethod
    def _failed_parameters(exc: Exception, params) -> SetParametersResult:
        return SetParametersResult(successful=False, reason=f"internal error: {type(exc).__name__}: {exc}")

    # -- inputs ----------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            positions, velocities = joint_state_arrays(msg)
            stamp_s = stamp_seconds(msg.header.stamp, "joint_states header.stamp")
            check_state_stamp(stamp_s, self.controller.last_stamp, float(self.values["max_state_gap"]))
        except InputError as exc:
            self.refused["joint_states"] += 1
            self._warn("joint_states", f"dropped joint_states: {exc}")
            return
        self._last_state_wall = time.monotonic()
        if self._watchdog_active:
            self._watchdog_active = False
            self.get_logger().info("joint_states are back")
        stamp = msg.header.stamp
        out = self.controller.step(stamp_s, positions, velocities)
        self.last_status = out.status
        missing = out.estimate.missing if out.estimate is not None else None
        self.last_missing = "" if missing is None else ", ".join(f"drive_{i + 1}" for i in np.flatnonzero(missing))
        if out.message:
            self._warn(out.status if out.status != "ok" else ("missing" if self.last_missing else "note"),
                       out.message)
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
            traj = trajectory_from_msg(msg, max_points=int(self.values["max_trajectory_points"]))
            check_trajectory_timing(traj, self.controller.last_stamp)
            self.controller.set_trajectory(traj)
        except InputError as exc:
            self.refused["trajectory"] += 1
            self._warn("trajectory", f"dropped trajectory (the running one stays): {exc}")
            return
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
    def _precheck_parameters(self, params: list[Parameter]) -> list[Parameter]:
        """Check every value on its own before rclpy does (``parameters.check_changes``).

        rclpy's own type check names neither the parameter nor, for a read-only one, what is
        allowed; so a refused set is handed on as a harmless stand-in (the current value of
        ``warn_period``), which reaches ``_check_parameters``, and that refuses it with this
        reason. Names rclpy declares itself (``use_sim_time``) are left to rclpy.
        """
        changes = {p.name: p.value for p in params if p.name in self.specs or not self.has_parameter(p.name)}
        try:
            check_changes(self.specs, changes)
        except SettingsError as exc:
            self._refusal = str(exc)
            self.refused["parameters"] += 1
            self._warn("parameters", f"refused parameter change: {exc}")
            return [Parameter("warn_period", Parameter.Type.DOUBLE, float(self.values["warn_period"]))]
        self._refusal = None
        return params

    def _check_parameters(self, params) -> SetParametersResult:
        if self._refusal is not None:
            reason, self._refusal = self._refusal, None
            return SetParametersResult(successful=False, reason=reason)
        changes = {p.name: p.value for p in params if p.name in self.specs}
        if not changes:
            return SetParametersResult(successful=True)
        values = {**self.values, **changes}
        try:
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
        # an apply time counts for the geometry set in the same call only
        apply_time = float(changes.get("geometry_apply_time", 0.0))
        self._pending = (values, settings, geometry, apply_time)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        if self._pending is None:
            return
        values, settings, geometry, apply_time = self._pending
        self._pending = None
        self.values = values
        self.throttle.period = float(values["warn_period"])
        if geometry is not None:
            if self.controller.set_geometry(geometry, apply_time):
                self._warn("late geometry", f"geometry arrived after its apply time {apply_time:.6f} s (the last "
                                            f"answered state is stamped {self.controller.last_stamp:.6f} s): "
                                            "it is swapped in at the next step, so this run is not reproducible")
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
        elif self.last_status in (FK_FAILED, INVALID, NO_POSE, NONFINITE):
            status.level, status.message = DiagnosticStatus.ERROR, self.last_message
        elif self.answered == 0:
            status.level, status.message = DiagnosticStatus.WARN, "waiting for joint_states"
        elif self.last_missing:
            status.level, status.message = DiagnosticStatus.WARN, \
                f"running {c.settings.strategy}; no reading from {self.last_missing}: pose from three encoders"
        else:
            status.level, status.message = DiagnosticStatus.OK, f"running {c.settings.strategy}"
        pending = c.pending_geometry_time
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
            "missing_readings": c.counters["missing_readings"], "no_pose_steps": c.counters["no_pose"],
            "nonfinite_torques": c.counters["nonfinite_torque"],
            "late_geometry_applies": c.counters["late_geometry_applies"],
            "pending_geometry_apply_time": "" if pending is None else f"{pending:.6f}",
            "internal_errors": self.internal_errors,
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
