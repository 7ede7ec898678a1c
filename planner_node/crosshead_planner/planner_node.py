"""Planner node: plans the scenario (or a path file) at start, and path requests later.

Executable ``planner_node`` (DESIGN §2, §3). A thin shell around :mod:`.planner`:

Publishes
    ``trajectory`` (trajectory_msgs/JointTrajectory; reliable, transient local, depth 1,
    so a controller that starts later still gets it): joint names x, y, psi; one point per
    knot with positions, velocities, accelerations and time_from_start; header.stamp =
    the absolute start time on the sim clock.
    ``planned_path`` (nav_msgs/Path, transient local): the path geometry every ~5 mm.
    ``/diagnostics``: the plan's figures, accepted/refused requests, malformed messages.
Subscribes
    ``path_request`` (nav_msgs/Path): waypoints (position and yaw -> psi) become lines
    with arc blends of radius ``blend_radius``. The new trajectory starts at the first
    knot of the running one at or after the current time (the node clock: sim time from
    /clock under use_sim_time). If the reference is at rest there, the new path starts at
    that pose; if it moves, the running knots are kept until its next stop (or end) and
    the new path follows from there, so position, velocity and acceleration stay
    continuous. A refused request (empty, NaN, outside the workspace, infeasible) leaves
    the running trajectory untouched and says why in the log and on /diagnostics.
Parameters
    See ``PARAMETERS``; ``geometry.*`` (DESIGN §3) default to the robot file and may be
    changed at runtime (validated; used for plans made after the change), as may the
    limits, margins, torque fraction and blend radius. A 0 for a limit, ``laps``,
    ``torque_fraction`` or ``knot_period`` means the scenario's value (Ts for the knot
    period). Invalid values are refused with a reason.
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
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
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from crosshead_model.errors import GeometryError, UnreachablePoseError
from crosshead_model.geometry import GEOMETRY_FIELDS, RobotModel, load_robot
from crosshead_model.kinematics import inverse_kinematics
from crosshead_model.parameter_spec import ParameterSpec

from .errors import PlannerError
from .feasibility import MarginSettings
from .path_file import load_path_file
from .planner import PlannerSettings, PlanResult, plan_continuation, plan_path, waypoint_path
from .scenarios import Scenario, get_scenario, scenario_names
from .segments import Path
from .time_law import Limits

NODE_NAME = "planner_node"
JOINT_NAMES = ("x", "y", "psi")
LIMIT_NAMES = ("v_max", "a_max", "j_max", "omega_max", "alpha_max")


PARAMETERS = (
    ParameterSpec("scenario", "stadium", f"preset of DESIGN §9: {', '.join(scenario_names())}", read_only=True),
    ParameterSpec("path_file", "", "YAML path file; overrides scenario when set", read_only=True),
    ParameterSpec("start_time", 0.5, "absolute sim time of the trajectory start [s]", 0.0, 1e9, read_only=True),
    ParameterSpec("period", 0.002, "control period Ts [s]; torques are checked at this period", 1e-4, 1.0),
    ParameterSpec("knot_period", 0.0, "time between knots [s], a multiple of period; 0 = period", 0.0, 1.0),
    ParameterSpec("laps", 0, "lap count; 0 = the scenario's", 0, 1000, read_only=True),
    ParameterSpec("torque_fraction", 0.0, "allowed share of the drive torque limit; 0 = the scenario's", 0.0, 1.0),
    ParameterSpec("v_max", 0.0, "path speed limit [m/s]; 0 = the scenario's", 0.0, 100.0),
    ParameterSpec("a_max", 0.0, "total acceleration limit [m/s^2]; 0 = the scenario's", 0.0, 1e4),
    ParameterSpec("j_max", 0.0, "jerk limit along the path [m/s^3]; 0 = the scenario's", 0.0, 1e7),
    ParameterSpec("omega_max", 0.0, "psi rate limit [rad/s]; 0 = the scenario's", 0.0, 1e3),
    ParameterSpec("alpha_max", 0.0, "psi acceleration limit [rad/s^2]; 0 = the scenario's", 0.0, 1e5),
    ParameterSpec("blend_radius", 0.02, "arc radius at path_request corners [m]; 0 = stop there", 0.0, 1.0),
    ParameterSpec("request_hold", 0.5, "rest after a path_request's motion [s]", 0.0, 3600.0),
    ParameterSpec("leg_margin", 0.2, "smallest |sin| between outer and inner arm", 0.0, 0.99),
    ParameterSpec("platform_margin", 0.15, "smallest inverse condition of the platform constraints", 0.0, 0.99),
    ParameterSpec("inverse_condition", 0.15, "smallest inverse condition of the scaled Jacobian", 0.0, 0.99),
    ParameterSpec("frame_id", "world", "frame of planned_path and the trajectory header", read_only=True),
    ParameterSpec("diagnostics_period", 1.0, "period of /diagnostics [s] (wall time)", 0.05, 3600.0,
                  read_only=True),
    ParameterSpec("robot_file", "", "nominal robot YAML; '' = the default robot", read_only=True),
)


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


def waypoints_from_message(msg: PathMsg) -> np.ndarray:
    """Waypoints (M, 3) [m, m, rad] from a nav_msgs/Path.

    Raises:
        ValueError: no poses, a non-finite value, a zero or non-planar orientation
            (the message names the pose index and field).
    """
    if not msg.poses:
        raise ValueError("path_request has no poses")
    out = np.empty((len(msg.poses), 3))
    for i, ps in enumerate(msg.poses):
        p, o = ps.pose.position, ps.pose.orientation
        values = (p.x, p.y, p.z, o.x, o.y, o.z, o.w)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"path_request pose {i} is not finite: position ({p.x}, {p.y}, {p.z}), "
                             f"orientation ({o.x}, {o.y}, {o.z}, {o.w})")
        norm = math.sqrt(o.x ** 2 + o.y ** 2 + o.z ** 2 + o.w ** 2)
        if norm < 1e-9:
            raise ValueError(f"path_request pose {i}: orientation is a zero quaternion")
        if math.hypot(o.x, o.y) > 1e-6 * norm:
            raise ValueError(f"path_request pose {i}: orientation ({o.x}, {o.y}, {o.z}, {o.w}) is not a rotation "
                             "about z (the platform moves in the plane)")
        out[i] = (p.x, p.y, 2.0 * math.atan2(o.z, o.w))
    return out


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
                         "parameter_updates_refused": 0, "plans": 0}
        self.last_refusal = ""
        self.last_plan_ms = 0.0
        self.result: PlanResult | None = None
        self.scenario: Scenario | None = None
        self._last_warning = -math.inf
        try:
            self.base_model = load_robot(self.values["robot_file"] or None)
        except GeometryError as exc:
            self.get_logger().error(f"parameter 'robot_file': {exc}; using the default robot")
            self.base_model = load_robot()
        for name, value in self.base_model.geometry.to_parameters().items():
            self.declare_parameter(name, value, ParameterDescriptor(
                description=f"nominal {name} per drive 1..4 (DESIGN §3) [m or rad]; runtime updates apply "
                            "to plans made after the change"))
        self.model = self._initial_model()

        transient = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_trajectory = self.create_publisher(JointTrajectory, "trajectory", transient)
        self.pub_path = self.create_publisher(PathMsg, "planned_path", transient)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(PathMsg, "path_request", self._on_path_request,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # steady clock: with use_sim_time the node clock stands still until the first /clock
        self.create_timer(float(self.values["diagnostics_period"]), self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._plan_initial()

    # -- configuration ---------------------------------------------------------------------
    def _initial_model(self) -> RobotModel:
        params = {f"geometry.{f}": self.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS}
        try:
            return self._model_from(params)
        except (GeometryError, ValueError) as exc:
            self.get_logger().error(f"geometry parameters refused: {exc}; using the robot file's geometry")
            return self.base_model

    def _model_from(self, params: dict[str, Any]) -> RobotModel:
        geometry = self.base_model.geometry.with_parameters(
            {k: [float(x) for x in v] for k, v in params.items()})
        try:
            inverse_kinematics(geometry, np.zeros(3))
        except UnreachablePoseError as exc:
            raise GeometryError(f"with this geometry the home pose is unreachable: {exc.reason}") from None
        return self.base_model.with_geometry(geometry)

    def _settings(self, values: dict[str, Any], scenario: Scenario | None) -> PlannerSettings:
        period = float(values["period"])
        knot = float(values["knot_period"]) or period
        fraction = float(values["torque_fraction"]) or (scenario.torque_fraction if scenario else 0.8)
        return PlannerSettings(period=period, knot_period=knot, torque_fraction=fraction,
                               margins=MarginSettings(float(values["leg_margin"]), float(values["platform_margin"]),
                                                      float(values["inverse_condition"])))

    def _limits(self, values: dict[str, Any], scenario: Scenario | None) -> Limits:
        base = scenario.limits if scenario else get_scenario("stadium").limits
        return base.with_overrides(**{k: float(values[k]) for k in LIMIT_NAMES})

    def _on_set_parameters(self, params) -> SetParametersResult:
        values = dict(self.values)
        geometry = {}
        for p in params:
            if p.name.startswith("geometry."):
                geometry[p.name] = p.value
            elif p.name in values:
                values[p.name] = p.value
        try:
            self._settings(values, self.scenario)
            self._limits(values, self.scenario)
            model = None
            if geometry:
                current = {f"geometry.{f}": self.get_parameter(f"geometry.{f}").value for f in GEOMETRY_FIELDS}
                current.update(geometry)
                model = self._model_from(current)
        except (ValueError, TypeError) as exc:
            self.counters["parameter_updates_refused"] += 1
            reason = str(exc)
            self.get_logger().warning(f"parameter update refused: {reason}")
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
            result = plan_path(self.scenario.path(laps), self._limits(self.values, self.scenario), self.model,
                               settings=self._settings(self.values, self.scenario),
                               start_time=float(self.values["start_time"]), hold=self.scenario.hold)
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
        now = time.monotonic()
        if now - self._last_warning >= 1.0:     # throttled: a flood of bad requests stays readable
            self._last_warning = now
            self.get_logger().warning(f"path_request refused (the running trajectory is unchanged): {reason}")
        self.status_level = DiagnosticStatus.WARN
        self.status_message = f"last path_request refused: {reason}"
        self._publish_diagnostics()

    def _on_path_request(self, msg: PathMsg) -> None:
        try:
            waypoints = waypoints_from_message(msg)
        except ValueError as exc:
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
                self._limits(values, self.scenario), self.model, settings=self._settings(values, self.scenario),
                hold=float(values["request_hold"]))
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
