"""Planner node: plans the scenario (or a path file) at start, and path requests later.

Executable ``planner_node`` (DESIGN §2, §3). A thin shell around :mod:`.planner`:

Publishes
    ``trajectory`` (trajectory_msgs/JointTrajectory; reliable, transient local, depth 1,
    so a controller that starts later still gets it): joint names x, y, psi; one point per
    knot with positions, velocities, accelerations and time_from_start; header.stamp =
    the absolute start time on the sim clock.
    ``planned_path`` (nav_msgs/Path, transient local): the path geometry every ~5 mm.
    ``/diagnostics``: the plan's figures, accepted/refused requests, malformed messages,
    refused parameter updates, internal errors.
Subscribes
    ``path_request`` (nav_msgs/Path, checked by ``messages.waypoints_from_message``: at
    most ``max_waypoints`` poses, finite, within the workspace's reach, unit quaternions
    about z): waypoints (position and yaw -> psi) become lines with arc blends of radius
    ``blend_radius``. The new trajectory starts at the first
    knot of the running one at or after the current time (the node clock: sim time from
    /clock under use_sim_time). If the reference is at rest there, the new path starts at
    that pose; if it moves, the running knots are kept until its next stop (or end) and
    the new path follows from there, so position, velocity and acceleration stay
    continuous. A refused request (empty, NaN, outside the workspace, infeasible) leaves
    the running trajectory untouched and says why in the log and on /diagnostics. A plan
    longer than ``max_knots`` is refused too.
Parameters
    See ``parameters.py``; ``geometry.*`` (DESIGN §3) default to the robot file and may be
    changed at runtime (validated; used for plans made after the change), as may the
    limits, margins, torque fraction and blend radius. A 0 for a limit, ``laps``,
    ``torque_fraction`` or ``knot_period`` means the scenario's value (Ts for the knot
    period). Invalid values are refused with a reason naming the parameter, counted and
    warned about.

Every callback runs inside a guard: an unexpected exception is logged with its traceback,
counted (``internal_errors``) and never ends the node.
"""
from __future__ import annotations

import math
import time
import traceback
from typing import Any, Callable

import rclpy
from rclpy.clock import Clock, ClockType
from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from crosshead_model.errors import CrossheadError, GeometryError
from crosshead_model.geometry import GEOMETRY_FIELDS, RobotModel, load_robot
from crosshead_model.parameter_spec import ParameterSpec

from .errors import InputError, PlannerError
from .messages import waypoints_from_message
from .parameters import (PARAMETERS, check_changes, geometry_specs, limits_from_values, model_from_values,
                         settings_from_values)
from .path_file import load_path_file
from .planner import PlanResult, plan_continuation, plan_path, waypoint_path
from .scenarios import Scenario, get_scenario
from .segments import Path

NODE_NAME = "planner_node"
JOINT_NAMES = ("x", "y", "psi")



def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None:
        if isinstance(spec.default, int) and not isinstance(spec.default, bool):
            desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                            to_value=float(spec.high), step=0.0)]
    return desc


# -- message conversion (no state) ------------------------------------------------------------
def time_msg(seconds: float) -> TimeMsg:
    ns = int(round(seconds * 1e9))
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def duration_msg(seconds: float) -> DurationMsg:
    ns = int(round(seconds * 1e9))
    return DurationMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def trajectory_message(result: PlanResult, frame_id: str) -> JointTrajectory:
    """The JointTrajectory of a plan (header.stamp = absolute start time)."""
    traj = result.trajectory
    msg = JointTrajectory()
    msg.header.stamp = time_msg(traj.start_time)
    msg.header.frame_id = frame_id
    msg.joint_names = list(JOINT_NAMES)
    pos, vel, acc = traj.positions.tolist(), traj.velocities.tolist(), traj.accelerations.tolist()
    points = []
    for k in range(traj.num_knots):
        points.append(JointTrajectoryPoint(positions=pos[k], velocities=vel[k], accelerations=acc[k],
                                           time_from_start=duration_msg(k * traj.knot_period)))
    msg.points = points
    return msg


def path_message(path: Path, stamp: float, frame_id: str, spacing: float = 5e-3) -> PathMsg:
    """The path geometry as nav_msgs/Path (psi as a yaw quaternion)."""
    msg = PathMsg()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame_id
    s, _, _ = path.sample_points(spacing)
    q, _, _ = path.evaluate(s)
    for x, y, psi in q:
        p = PoseStamped()
        p.header = msg.header
        p.pose.position.x, p.pose.position.y = float(x), float(y)
        p.pose.orientation.z, p.pose.orientation.w = math.sin(psi / 2.0), math.cos(psi / 2.0)
        msg.poses.append(p)
    return msg


# -- the node ----------------------------------------------------------------------------------
class PlannerNode(Node):
    """The planner node (see the module docstring)."""

    def __init__(self, **node_kwargs: Any):
        super().__init__(NODE_NAME, **node_kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        self.values = {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}
        self.status_level, self.status_message = DiagnosticStatus.OK, "starting"
        self.counters = {"requests_accepted": 0, "requests_refused": 0, "malformed_messages": 0,
                         "parameter_updates_refused": 0, "plans": 0, "internal_errors": 0}
        self.last_refusal = ""
        self.last_plan_ms = 0.0
        self.result: PlanResult | None = None
        self.scenario: Scenario | None = None
        self._last_warning: dict[str, float] = {}
        self._refusal: str | None = None
        try:
            self.base_model = load_robot(self.values["robot_file"] or None)
        except GeometryError as exc:
            self.get_logger().error(f"parameter 'robot_file': {exc}; using the default robot")
            self.base_model = load_robot()
        for spec in geometry_specs(self.base_model.geometry):
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        self.specs = {spec.name: spec for spec in PARAMETERS + tuple(geometry_specs(self.base_model.geometry))}
        self.model = self._initial_model()

        transient = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_trajectory = self.create_publisher(JointTrajectory, "trajectory", transient)
        self.pub_path = self.create_publisher(PathMsg, "planned_path", transient)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        guard = self._guarded
        self.create_subscription(PathMsg, "path_request", guard("path_request", self._on_path_request),
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.add_pre_set_parameters_callback(guard("parameters", self._precheck_parameters,
                                                   lambda exc, params: params))
        self.add_on_set_parameters_callback(guard("parameters", self._on_set_parameters,
                                                  lambda exc, params: SetParametersResult(
                                                      successful=False,
                                                      reason=f"internal error: {type(exc).__name__}: {exc}")))
        # steady clock: with use_sim_time the node clock stands still until the first /clock
        self.create_timer(float(self.values["diagnostics_period"]), guard("diagnostics", self._publish_diagnostics),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._plan_initial()

    # -- warnings and the guard ------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        """A warning, at most one per key and second (a flood of bad input stays readable)."""
        now = time.monotonic()
        if now - self._last_warning.get(key, -math.inf) >= 1.0:
            self._last_warning[key] = now
            self.get_logger().warning(text)

    def _guarded(self, what: str, callback: Callable, on_error: Callable | None = None) -> Callable:
        """``callback`` inside the last line of defence: an exception that validation did not
        foresee is logged with its traceback (throttled), counted, and answered by
        ``on_error(exc, *args)`` (None when not given) instead of ending the node."""
        def run(*args):
            try:
                return callback(*args)
            except Exception as exc:  # noqa: BLE001 - nothing may end the node
                self.counters["internal_errors"] += 1
                now = time.monotonic()
                if now - self._last_warning.get(f"internal {what}", -math.inf) >= 1.0:
                    self._last_warning[f"internal {what}"] = now
                    self.get_logger().error(f"internal error in {what}: {type(exc).__name__}: {exc}\n"
                                            f"{traceback.format_exc()}")
                return None if on_error is None else on_error(exc, *args)
        return run

    # -- configuration ---------------------------------------------------------------------
    def _initial_model(self) -> RobotModel:
        params = {f"geometry.{f}": self.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS}
        try:
            return model_from_values(self.base_model, params)
        except PlannerError as exc:
            self.get_logger().error(f"geometry parameters refused: {exc}; using the robot file's geometry")
            return self.base_model

    def _precheck_parameters(self, params: list[Parameter]) -> list[Parameter]:
        """Check every value on its own before rclpy does (``parameters.check_changes``).

        rclpy's own type check names neither the parameter nor, for a read-only one, what is
        allowed; so a refused set is handed on as a harmless stand-in (the current value of
        ``blend_radius``), which reaches ``_on_set_parameters``, and that refuses it with
        this reason. Names rclpy declares itself (``use_sim_time``) are left to rclpy.
        """
        changes = {p.name: p.value for p in params if p.name in self.specs or not self.has_parameter(p.name)}
        try:
            check_changes(self.specs, changes)
        except InputError as exc:
            self._refusal = str(exc)
            self.counters["parameter_updates_refused"] += 1
            self._warn("parameters", f"parameter update refused: {exc}")
            return [Parameter("blend_radius", Parameter.Type.DOUBLE, float(self.values["blend_radius"]))]
        self._refusal = None
        return params

    def _on_set_parameters(self, params) -> SetParametersResult:
        if self._refusal is not None:
            reason, self._refusal = self._refusal, None
            return SetParametersResult(successful=False, reason=reason)
        values = dict(self.values)
        geometry = {}
        for p in params:
            if p.name.startswith("geometry."):
                geometry[p.name] = p.value
            elif p.name in values:
                values[p.name] = p.value
        try:
            settings_from_values(values, self.scenario)
            limits_from_values(values, self.scenario)
            model = None
            if geometry:
                current = {f"geometry.{f}": self.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS}
                current.update(geometry)
                model = model_from_values(self.base_model, current)
        except (PlannerError, CrossheadError, ValueError, TypeError) as exc:
            self.counters["parameter_updates_refused"] += 1
            reason = str(exc)
            self._warn("parameters", f"parameter update refused: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self.values = values
        if model is not None:
            self.model = model
            self.get_logger().info("geometry updated; plans made from now on use it")
        return SetParametersResult(successful=True)

    # -- planning ----------------------------------------------------------------------------
    def _plan_initial(self) -> None:
        t0 = time.perf_counter()
        try:
            if self.values["path_file"]:
                self.scenario = load_path_file(self.values["path_file"])
            else:
                self.scenario = get_scenario(self.values["scenario"])
            laps = int(self.values["laps"]) or None
            result = plan_path(self.scenario.path(laps), limits_from_values(self.values, self.scenario), self.model,
                               settings=settings_from_values(self.values, self.scenario),
                               start_time=float(self.values["start_time"]), hold=self.scenario.hold,
                               max_knots=int(self.values["max_knots"]))
        except (KeyError, ValueError) as exc:
            reason = exc.args[0] if isinstance(exc, KeyError) else str(exc)
            self.status_level, self.status_message = DiagnosticStatus.ERROR, f"no trajectory: {reason}"
            self.get_logger().error(f"cannot plan: {reason}")
            self._publish_diagnostics()
            return
        self._accept(result, time.perf_counter() - t0, f"scenario {self.scenario.name}")

    def _accept(self, result: PlanResult, elapsed: float, what: str) -> None:
        self.result = result
        self.last_plan_ms = 1e3 * elapsed
        self.counters["plans"] += 1
        frame = self.values["frame_id"]
        self.pub_trajectory.publish(trajectory_message(result, frame))
        self.pub_path.publish(path_message(result.path, result.start_time, frame))
        self.status_level = DiagnosticStatus.OK
        self.status_message = f"{what}: {result.summary()}"
        self.get_logger().info(f"planned {what} in {self.last_plan_ms:.0f} ms, start {result.start_time:.3f} s: "
                               f"{result.summary()}")
        self._publish_diagnostics()

    def _refuse(self, reason: str, *, malformed: bool = False) -> None:
        self.counters["requests_refused"] += 1
        if malformed:
            self.counters["malformed_messages"] += 1
        self.last_refusal = reason
        self._warn("path_request", f"path_request refused (the running trajectory is unchanged): {reason}")
        self.status_level = DiagnosticStatus.WARN
        self.status_message = f"last path_request refused: {reason}"
        self._publish_diagnostics()

    def _on_path_request(self, msg: PathMsg) -> None:
        try:
            waypoints = waypoints_from_message(msg, max_poses=int(self.values["max_waypoints"]))
        except InputError as exc:
            self._refuse(str(exc), malformed=True)
            return
        if self.result is None:
            # without a running plan the reference state (where the controller holds) is unknown
            self._refuse("no trajectory has been planned yet, so the current reference state is unknown")
            return
        now = self.get_clock().now().nanoseconds * 1e-9
        values = self.values
        t0 = time.perf_counter()
        try:
            result = plan_continuation(
                self.result, now, lambda start: waypoint_path(start, waypoints, float(values["blend_radius"])),
                limits_from_values(values, self.scenario), self.model,
                settings=settings_from_values(values, self.scenario), hold=float(values["request_hold"]),
                max_knots=int(values["max_knots"]))
        except PlannerError as exc:
            self._refuse(str(exc))
            return
        except ValueError as exc:       # e.g. a model error deep inside: still a refusal, never a crash
            self._refuse(f"{type(exc).__name__}: {exc}")
            return
        self.counters["requests_accepted"] += 1
        self._accept(result, time.perf_counter() - t0, f"path_request with {len(waypoints)} waypoints")

    # -- diagnostics ---------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(level=self.status_level, name=f"{self.get_name()}: planner",
                                  hardware_id="crosshead", message=self.status_message[:1000])
        kv = {**{k: str(v) for k, v in self.counters.items()}, "last_refusal": self.last_refusal,
              "plan_time_ms": f"{self.last_plan_ms:.1f}"}
        if self.result is not None:
            r = self.result
            kv.update({"scenario": self.scenario.name if self.scenario else "", "start_time": f"{r.start_time:.6f}",
                       "duration_s": f"{r.duration:.6f}", "knots": str(r.trajectory.num_knots),
                       "time_scaled": str(r.time_scaled).lower(), "time_scale": f"{r.time_scale:.6f}",
                       "peak_torque_fraction": f"{r.peak_torque_fraction:.4f}",
                       "torque_fraction": f"{r.torque_fraction:.3f}",
                       "min_leg_margin": f"{r.margins.leg_margin:.4f}",
                       "min_platform_margin": f"{r.margins.platform_margin:.4f}",
                       "min_inverse_condition": f"{r.margins.inverse_condition:.4f}"})
        status.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diagnostics.publish(msg)


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = PlannerNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
