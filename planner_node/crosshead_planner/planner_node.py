"""Planner node: plans the scenario (or a path file) at start, and path requests later.

Executable ``planner_node`` (DESIGN §2, §3). A thin shell around :mod:`.planner`.

The robot is the nominal model of ``robot_file`` (``crosshead_model.mechanism.load_robot_file``;
a file names its mechanism), or without a file the default robot of ``mechanism`` (the
Crosshead when that is '' too); a ``mechanism`` that differs from the file's is refused.
Everything robot-specific follows its mechanism: task coordinates, margins, geometry.

Publishes
    ``trajectory`` (trajectory_msgs/JointTrajectory; reliable, transient local, depth 1,
    so a controller that starts later still gets it): joint names the mechanism's task
    coordinates (x, y, psi on the Crosshead; x, y, z on the Delta 3-PRS); one point per
    knot with positions, velocities, accelerations and time_from_start; header.stamp =
    the absolute start time on the sim clock.
    ``planned_path`` (nav_msgs/Path, transient local): the path geometry every ~5 mm, each
    pose the platform frame (``Mechanism.frame_pose``: psi as the yaw on the Crosshead, z
    as the height on the Delta).
    ``/diagnostics``: the plan's figures, accepted/refused requests, malformed messages,
    refused parameter updates, internal errors.
Subscribes
    ``path_request`` (nav_msgs/Path, checked by ``messages.waypoints_from_message``: at
    most ``max_waypoints`` poses, finite, within the workspace's reach, unit quaternions
    about z): waypoints (the frame read back into task coordinates: x, y and yaw -> psi on
    the Crosshead, x, y, z on the Delta) become lines with arc blends of radius
    ``blend_radius``. The new trajectory starts at the first
    knot of the running one at or after the current time (the node clock: sim time from
    /clock under use_sim_time). If the reference is at rest there, the new path starts at
    that pose; if it moves, the running knots are kept until its next stop (or end) and
    the new path follows from there, so position, velocity and acceleration stay
    continuous. A refused request (empty, NaN, outside the workspace, infeasible) leaves
    the running trajectory untouched and says why in the log and on /diagnostics. A plan
    longer than ``max_knots`` is refused too.
    ``/diagnostics``: the controller's per-drive statuses (``controller_name``: drive_i,
    ``crosshead_ros.drive_health``). When a drive torque fault (torque_loss, torque_gain)
    leaves the controller commanding a drive zero, the rest of the running trajectory is
    re-timed for the drives left (``retime``: the same path, slowed until their efforts fit
    ``fault_torque_fraction`` of the limits; or a stop on the path when nothing fits) from
    its first knot ``fault_lead`` seconds after the stamp of the statuses that showed it (the
    state at which the controller commanded the drive zero), and published;
    later path requests are checked on those drives. ``retime_on_fault`` false leaves the
    trajectory as it is.
Parameters
    See ``parameters.py``; ``geometry.*`` (DESIGN §3, the mechanism's fields) default to
    the robot file and may be changed at runtime (validated; used for plans made after the
    change), as may the limits, margins (one per figure of the mechanism), torque fraction
    and blend radius. ``scenario`` '' plans the mechanism's default preset. A 0 for a
    limit, ``laps``, ``torque_fraction`` or ``knot_period`` means the scenario's value (Ts
    for the knot period). Invalid values are refused with a reason naming the parameter,
    counted and warned about.

Start-up: a parameter of the wrong type or out of range, a robot file that cannot be read,
an unknown mechanism or one that differs from the robot file's, a geometry that cannot
reach home, an unknown scenario or one of another mechanism, a bad path file or a scenario
that cannot be planned is a ``StartupError``; ``main`` prints "planner_node: cannot start:
parameter '...': ..." and exits 2.

Every callback runs inside a guard (``crosshead_ros.guard``): an unexpected exception is
logged with its traceback, counted (``internal_errors``) and never ends the node.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from trajectory_msgs.msg import JointTrajectory

from crosshead_model.errors import CrossheadError, GeometryError
from crosshead_model.mechanism import DEFAULT_MECHANISM, Mechanism, get_mechanism, load_robot_file, mechanism_of
from crosshead_ros import diagnostics, qos
from crosshead_ros.conversions import set_task_pose, time_msg, trajectory_to_msg
from crosshead_ros.drive_health import drive_health, status_time
from crosshead_ros.errors import StartupError
from crosshead_ros.guard import CallbackGuard, failed_parameters
from crosshead_ros.main import run_node
from crosshead_ros.parameters import NamedRefusals, declare
from crosshead_ros.throttle import Throttle

from .errors import InputError, PathFileError, PlannerError
from .messages import waypoints_from_message
from .parameters import (
    PARAMETERS,
    check_changes,
    limits_from_values,
    mechanism_specs,
    model_from_values,
    settings_from_values,
)
from .path_file import load_path_file
from .planner import PlannerSettings, PlanResult, plan_continuation, plan_path, waypoint_path
from .retime import RETIMED_KINDS, RetimeResult, new_time, retime_after_fault
from .scenarios import Scenario, check_mechanism, default_scenario, get_scenario
from .segments import Path

NODE_NAME = "planner_node"


# -- message conversion (no state) ------------------------------------------------------------
def path_message(path: Path, stamp: float, frame_id: str, spacing: float = 5e-3,
                 mechanism: Mechanism | None = None) -> PathMsg:
    """The path geometry as nav_msgs/Path, a pose every ``spacing`` [m]: the platform frame
    of each pose (``Mechanism.frame_pose``; default the Crosshead's, psi as a yaw quaternion)."""
    mech = mechanism or get_mechanism(DEFAULT_MECHANISM)
    msg = PathMsg()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame_id
    s, _, _ = path.sample_points(spacing)
    q, _, _ = path.evaluate(s)
    for pose in q:
        p = PoseStamped()
        p.header = msg.header
        set_task_pose(p.pose, mech, pose)
        msg.poses.append(p)
    return msg


def trajectory_message(result: PlanResult, frame_id: str, mechanism: Mechanism) -> JointTrajectory:
    """The plan's knots as trajectory_msgs/JointTrajectory, joints named by the mechanism's
    task coordinates."""
    return trajectory_to_msg(result.trajectory, frame_id, mechanism.task_names)


def robot_from_parameters(robot_file: str, mechanism: str) -> Any:
    """The nominal robot of the ``robot_file`` and ``mechanism`` parameters ('' = not given).

    Raises:
        StartupError: naming ``mechanism`` (unknown, or not the robot file's) or
            ``robot_file`` (unreadable or malformed).
    """
    if mechanism:
        try:
            get_mechanism(mechanism)
        except GeometryError as exc:
            raise StartupError("mechanism", str(exc)) from None
    try:
        model = load_robot_file(robot_file or None, mechanism=None if robot_file else mechanism or None)
    except GeometryError as exc:
        raise StartupError("robot_file", str(exc)) from None
    named = mechanism_of(model).name
    if mechanism and named != mechanism:
        raise StartupError("mechanism", f"{mechanism!r} differs from the robot file {robot_file}, which describes "
                                        f"a {named} robot; leave mechanism empty or give a {mechanism} robot file")
    return model


# -- the node ----------------------------------------------------------------------------------
class PlannerNode(NamedRefusals, Node):
    """The planner node (see the module docstring).

    Raises:
        StartupError: the node cannot start (see the module docstring); the message names
            the parameter.
    """

    def __init__(self, **node_kwargs: Any):
        super().__init__(NODE_NAME, **node_kwargs)
        try:
            self._start()
        except StartupError:
            self.destroy_node()
            raise

    def _start(self) -> None:
        self.values = declare(self, PARAMETERS)
        self.status_level, self.status_message = "ok", "starting"
        self.counters = {"requests_accepted": 0, "requests_refused": 0, "malformed_messages": 0,
                         "parameter_updates_refused": 0, "plans": 0}
        self.last_refusal = ""
        self.last_plan_ms = 0.0
        self.result: PlanResult | None = None
        self.in_use: np.ndarray | None = None      # drives the controller commands (None: all)
        self.retimed: RetimeResult | None = None
        self.scenario: Scenario | None = None
        self.throttle = Throttle(1.0)
        self.guard = CallbackGuard(self.get_logger().error)
        self._refusal: str | None = None
        self.base_model = robot_from_parameters(self.values["robot_file"], self.values["mechanism"])
        self.mechanism = mechanism_of(self.base_model)
        own = mechanism_specs(self.base_model)
        geometry = [spec for spec in own if spec.name.startswith("geometry.")]
        # limits and margins are single values read from self.values; geometry.* is read
        # through get_parameter, as it changes as a set
        self.values.update(declare(self, [spec for spec in own if spec not in geometry]))
        declare(self, geometry)
        self.specs = {spec.name: spec for spec in PARAMETERS + tuple(own)}
        self.model = self._initial_model()
        planned = self._plan_initial()

        self.pub_trajectory = self.create_publisher(JointTrajectory, "trajectory", qos.latched())
        self.pub_path = self.create_publisher(PathMsg, "planned_path", qos.latched())
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", qos.reliable())
        wrap = self.guard.wrap
        self.create_subscription(PathMsg, "path_request", wrap(self._on_path_request), qos.reliable())
        self.create_subscription(DiagnosticArray, "/diagnostics", wrap(self._on_diagnostics), qos.reliable())
        self.add_pre_set_parameters_callback(wrap(self._precheck_parameters, lambda exc, params: params))
        self.add_on_set_parameters_callback(wrap(self._on_set_parameters, failed_parameters))
        # steady clock: with use_sim_time the node clock stands still until the first /clock
        self.create_timer(float(self.values["diagnostics_period"]), wrap(self._publish_diagnostics),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._publish(f"scenario {planned.name}")

    # -- configuration ---------------------------------------------------------------------
    def _geometry_values(self) -> dict[str, Any]:
        return {f"geometry.{f}": self.get_parameter(f"geometry.{f}").value for f in self.mechanism.geometry_fields}

    def _initial_model(self) -> Any:
        """The robot file's model with the geometry.* given at start."""
        try:
            return model_from_values(self.base_model, self._geometry_values())
        except PlannerError as exc:
            raise StartupError("geometry.*", str(exc)) from None

    def _precheck_parameters(self, params: list[Parameter]) -> list[Parameter]:
        """Check every value on its own before rclpy does (``parameters.check_changes``).

        So that a refused set is counted and its reason says what the parameter expects, it
        is handed on as a harmless stand-in (the current value of ``blend_radius``), which
        reaches ``_on_set_parameters``, and that refuses it with this reason. Names rclpy
        declares itself (``use_sim_time``) are left to rclpy, whose refusals name them
        (``NamedRefusals``).
        """
        changes = {p.name: p.value for p in params if p.name in self.specs or not self.has_parameter(p.name)}
        try:
            check_changes(self.specs, changes)
        except InputError as exc:
            self._refusal = str(exc)
            self.counters["parameter_updates_refused"] += 1
            self.throttle.warn(self.get_logger(), "parameters", f"parameter update refused: {exc}")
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
            settings_from_values(values, self.scenario, self.mechanism)
            limits_from_values(values, self.scenario)
            model = None
            if geometry:
                model = model_from_values(self.base_model, {**self._geometry_values(), **geometry})
        except (PlannerError, CrossheadError, ValueError, TypeError) as exc:
            self.counters["parameter_updates_refused"] += 1
            reason = str(exc)
            self.throttle.warn(self.get_logger(), "parameters", f"parameter update refused: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self.values = values
        if model is not None:
            self.model = model
            self.get_logger().info("geometry updated; plans made from now on use it")
        return SetParametersResult(successful=True)

    # -- planning ----------------------------------------------------------------------------
    def _plan_initial(self) -> Scenario:
        """Plan the scenario (or path file) and return it; a failure is the parameter's, at start-up."""
        values = self.values
        t0 = time.perf_counter()
        field = "path_file" if values["path_file"] else "scenario"
        try:
            if values["path_file"]:
                self.scenario = load_path_file(values["path_file"], model=self.model)
            else:
                self.scenario = get_scenario(values["scenario"] or default_scenario(self.mechanism.name))
                check_mechanism(self.scenario, self.model)
            laps = int(values["laps"]) or None
            result = plan_path(self.scenario.path(laps), limits_from_values(values, self.scenario), self.model,
                               settings=settings_from_values(values, self.scenario, self.mechanism),
                               start_time=float(values["start_time"]), hold=self.scenario.hold,
                               max_knots=int(values["max_knots"]))
        except KeyError as exc:          # an unknown scenario (the message lists the presets) or none
            raise StartupError(field, exc.args[0]) from None
        except PathFileError as exc:     # names the file, line and field
            raise StartupError(field, str(exc)) from None
        except ValueError as exc:
            raise StartupError(field, f"cannot plan {values[field]!r}: {exc}") from None
        self._take(result, time.perf_counter() - t0)
        return self.scenario

    def _take(self, result: PlanResult, elapsed: float) -> None:
        self.result = result
        self.last_plan_ms = 1e3 * elapsed
        self.counters["plans"] += 1

    def _publish(self, what: str) -> None:
        """Publish the plan taken last (trajectory and planned path) and say so."""
        result = self.result
        if result is None:
            return
        frame = self.values["frame_id"]
        self.pub_trajectory.publish(trajectory_message(result, frame, self.mechanism))
        self.pub_path.publish(path_message(result.path, result.start_time, frame, mechanism=self.mechanism))
        self.status_level = "ok"
        self.status_message = f"{what}: {result.summary()}"
        self.get_logger().info(f"planned {what} in {self.last_plan_ms:.0f} ms, start {result.start_time:.3f} s: "
                               f"{result.summary()}")
        self._publish_diagnostics()

    def _refuse(self, reason: str, *, malformed: bool = False) -> None:
        self.counters["requests_refused"] += 1
        if malformed:
            self.counters["malformed_messages"] += 1
        self.last_refusal = reason
        self.throttle.warn(self.get_logger(), "path_request",
                           f"path_request refused (the running trajectory is unchanged): {reason}")
        self.status_level = "warn"
        self.status_message = f"last path_request refused: {reason}"
        self._publish_diagnostics()

    def _on_path_request(self, msg: PathMsg) -> None:
        try:
            waypoints = waypoints_from_message(msg, max_poses=int(self.values["max_waypoints"]),
                                               mechanism=self.mechanism)
        except InputError as exc:
            self._refuse(str(exc), malformed=True)
            return
        now = self.get_clock().now().nanoseconds * 1e-9
        values = self.values
        t0 = time.perf_counter()
        try:
            result = plan_continuation(
                self.result, now,
                lambda start: waypoint_path(start, waypoints, float(values["blend_radius"]), mechanism=self.mechanism),
                limits_from_values(values, self.scenario), self.model,
                settings=self._request_settings(values),
                hold=float(values["request_hold"]),
                max_knots=int(values["max_knots"]))
        except PlannerError as exc:
            self._refuse(str(exc))
            return
        except ValueError as exc:       # e.g. a model error deep inside: still a refusal, never a crash
            self._refuse(f"{type(exc).__name__}: {exc}")
            return
        self.counters["requests_accepted"] += 1
        self._take(result, time.perf_counter() - t0)
        self._publish(f"path_request with {len(waypoints)} waypoints")

    def _request_settings(self, values: dict[str, Any]) -> PlannerSettings:
        """The settings of a path_request's plan: after a drive fault, its efforts are
        checked on the drives left."""
        settings = settings_from_values(values, self.scenario, self.mechanism)
        if self.in_use is None or self.in_use.all():
            return settings
        return dataclasses.replace(settings, in_use=tuple(bool(u) for u in self.in_use))

    # -- drive faults ---------------------------------------------------------------------------
    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        """Follow the controller's per-drive statuses: when a drive torque fault leaves fewer
        drives in use, re-time the rest of the running trajectory for the drives left."""
        health = drive_health(msg, self.mechanism.drive_names, self.values["controller_name"])
        if health is None:
            return
        in_use = np.array([h.drive_in_use for h in health])
        if self.in_use is not None and np.array_equal(in_use, self.in_use):
            return
        if self.in_use is None and in_use.all():
            return
        self.in_use = in_use
        failed = [h for h in health if not h.drive_in_use]
        # a drive commanded zero whose kind is not told yet is a torque fault too (a locked
        # drive is told apart later, and then the controller stops whatever the plan)
        if not failed or not any(h.kind in RETIMED_KINDS or not h.kind for h in failed):
            return
        names = ", ".join(f"{h.name} ({h.kind or 'commanded zero'})" for h in failed)
        if not self.values["retime_on_fault"]:
            self.get_logger().warning(f"the controller commands {names} zero; retime_on_fault is off: the running "
                                      "trajectory stays")
            return
        if int(in_use.sum()) < self.mechanism.num_task or self.result is None:
            return
        # the statuses carry the stamp of the state that showed the fault: the switch then
        # follows the loop's time, not when this node heard of it
        stamped = status_time(msg)
        now = stamped if stamped is not None else self.get_clock().now().nanoseconds * 1e-9
        t0 = time.perf_counter()
        try:
            retimed = retime_after_fault(self.result.trajectory, self.model, in_use, now,
                                         period=float(self.values["period"]), lead=float(self.values["fault_lead"]),
                                         torque_fraction=float(self.values["fault_torque_fraction"]))
        except PlannerError as exc:
            self.status_level, self.status_message = "error", f"cannot re-time after the fault of {names}: {exc}"
            self.get_logger().error(self.status_message)
            self._publish_diagnostics()
            return
        if retimed is None or retimed.time_scale == 1.0:
            why = ("the trajectory has ended" if retimed is None else
                   f"the drives left carry the rest as planned ({100 * retimed.old_fraction:.0f}% of their limits)")
            self.get_logger().warning(f"the controller commands {names} zero; {why}: nothing to re-time")
            return
        old = self.result
        rest_times = np.array([new_time(float(t), retimed.switch_time, retimed.time_scale, retimed.transition)
                               for t in old.rest_times])
        self.retimed = retimed
        self._take(dataclasses.replace(old, trajectory=retimed.trajectory, duration=retimed.trajectory.duration,
                                       rest_times=rest_times), time.perf_counter() - t0)
        self._publish(f"after the fault of {names}, {retimed.summary()}")

    # -- diagnostics ---------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        values: dict[str, Any] = {**self.counters, "internal_errors": self.guard.count,
                                  "last_refusal": self.last_refusal, "plan_time_ms": self.last_plan_ms}
        r, scenario = self.result, self.scenario
        if r is not None and scenario is not None:
            values.update(self._plan_values(r, scenario))
        if self.in_use is not None:
            values["drives_in_use"] = ", ".join(self.mechanism.drive_names[i] for i in np.flatnonzero(self.in_use))
        if self.retimed is not None:
            values.update({"retimed_switch_time": f"{self.retimed.switch_time:.6f}",
                           "retimed_time_scale": self.retimed.time_scale,
                           "retimed_stopped": str(self.retimed.stopped).lower(),
                           "retimed_peak_fraction": self.retimed.peak_fraction,
                           "retimed_transition_fraction": self.retimed.transition_fraction})
        status = diagnostics.status(self.get_name(), "planner", self.status_level, self.status_message[:1000],
                                    values)
        self.pub_diagnostics.publish(diagnostics.array(self.get_clock().now().to_msg(), [status]))

    def _plan_values(self, r: PlanResult, scenario: Scenario) -> dict[str, Any]:
        """The /diagnostics values of the plan taken last."""
        values: dict[str, Any] = {}
        # times with fixed decimals: six significant digits would round a late start to 0.01 s
        values.update({"mechanism": self.mechanism.name, "scenario": scenario.name,
                       "start_time": f"{r.start_time:.6f}",
                       "duration_s": f"{r.duration:.6f}", "knots": r.trajectory.num_knots,
                       "time_scaled": str(r.time_scaled).lower(), "time_scale": r.time_scale,
                       "peak_torque_fraction": r.peak_torque_fraction, "torque_fraction": r.torque_fraction})
        values.update({f"min_{name}": value for name, value in r.margins.minimum.items()})
        return values


def main(args=None) -> int:
    """Run the planner node until SIGINT or SIGTERM; returns the exit code (2: cannot start)."""
    return run_node(PlannerNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())
