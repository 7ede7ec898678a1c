"""The controller node: a managed (lifecycle) ROS 2 shell around ``controller.Controller``.

Topics (relative names; DESIGN §3):
- subscribes ``joint_states`` (sensor_msgs/JointState) and ``trajectory``
  (trajectory_msgs/JointTrajectory, transient local, so a late start still gets the plan);
- publishes ``drive_commands`` (sensor_msgs/JointState: names drive_1..4, effort = torques,
  header.stamp = the answered state's stamp) once per received state, from the state
  callback; ``effort_controller/commands`` (std_msgs/Float64MultiArray) when
  ``publish_effort_commands`` is set; ``estimated_pose`` (geometry_msgs/PoseStamped);
  ``/diagnostics``.
- services ``estop`` and ``reset`` (std_srvs/Trigger), and the lifecycle services
  ``~/change_state``, ``~/get_state``, ``~/get_available_states`` (rclpy.lifecycle).

Lifecycle: configure checks the parameters and warms up (the compiled kernels and a few
steps of a throwaway controller of the same settings, so the first real step pays no
compilation); active answers every state with the strategy's torques; in every other state
(unconfigured, inactive, after error processing) each state is answered with zero torque,
so that a drive node in lockstep goes on and nothing moves. Activating again after a
deactivation restarts the strategy from the measured pose (bumpless). An exception while
stepping answers that state with zero torque and takes the node through error processing.
``autostart`` (default true) configures and activates at start.

Time is the stamp of the state being answered; the node's clock is used only for the
wall-time diagnostics and the missing-state watchdog. Parameters are described in
``parameters.py``; changes are validated as a whole (a refused change names the reason)
and applied between two steps, bumpless; the seven ``geometry.*`` set in one atomic call
swap the model between two steps, at once or, with ``geometry_apply_time`` in the same
call, at the first state stamped at or after that time.

Faults (``fault_monitor``, parameter ``fault_detection``): the controller watches the drives'
reports for a failed encoder or drive (the efforts of ``joint_states`` go to it when the
message has them). An isolated fault is accommodated (the encoder left out of the pose, the
drive commanded zero), logged once and reported in ``/diagnostics`` with one status per drive,
``<node>: drive_i``, ERROR with the fault's kind, time and residual; a fault beyond the
redundancy, or one that cannot be isolated, has the working drives brake the platform first
(the states answered with damping torques, status ``braking``), then answers with zero
torque and takes the node through error processing. Configuring the node again clears the faults.

Bad input (crosshead_ros.conversions and ``messages.py`` hold the rules) is refused with the
reason, counted in /diagnostics and warned about (throttled); the node keeps everything it
held. Every callback runs inside a guard: an unexpected exception is logged with its
traceback, counted (``internal_errors``) and never ends the node.
"""
from __future__ import annotations

import collections
import sys
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import load_robot_file, mechanism_of
from crosshead_model.parameter_spec import ParameterSpec
from crosshead_ros import diagnostics as diag
from crosshead_ros import qos
from crosshead_ros.conversions import drive_readings, set_task_pose, stamp_seconds, trajectory_from_msg
from crosshead_ros.errors import InputError, StartupError
from crosshead_ros.guard import CallbackGuard, failed_parameters, failed_service
from crosshead_ros.lifecycle import refuse_impossible_transitions
from crosshead_ros.main import run_node
from crosshead_ros.parameters import NamedRefusals, declare
from crosshead_ros.throttle import Throttle

from .controller import BRAKING, FAULT, FK_FAILED, INVALID, NO_POSE, NONFINITE, Controller
from .errors import SettingsError
from .messages import check_state_stamp, check_trajectory_timing
from .parameters import (
    MECHANISM,
    ROBOT_FILE,
    check_changes,
    model_from_values,
    parameter_specs,
    settings_from_values,
)

#: Node-only parameters beside the controller's table.
NODE_PARAMETERS = (
    ParameterSpec("autostart", True, "configure and activate at start (a managed node: false leaves it "
                  "unconfigured, answering with zero torque, for a bringup that drives the transitions)",
                  read_only=True),
)
#: States of a warm-up run (a throwaway controller at the home pose).
WARM_UP_STEPS = 3


class ControllerNode(NamedRefusals, LifecycleNode):
    """See the module docstring.

    Raises:
        StartupError: the robot file or an initial parameter is invalid (the message says which).
    """

    def __init__(self, **node_kwargs: Any):
        super().__init__("controller_node", **node_kwargs)
        self.guard = CallbackGuard(self.get_logger().error)
        robot = declare(self, [ROBOT_FILE, MECHANISM])
        robot_file = robot["robot_file"]
        try:
            self.model = load_robot_file(robot_file or None, mechanism=robot["mechanism"] or None)
        except (CrossheadError, OSError, ValueError) as exc:
            raise StartupError("robot_file", str(exc)) from None
        self.mechanism = mech = mechanism_of(self.model)
        self.specs = {s.name: s for s in parameter_specs(self.model)}
        self.values = declare(self, [s for s in self.specs.values() if s.name not in robot])
        self.values.update(robot)
        node_values = declare(self, NODE_PARAMETERS)
        try:
            check_changes(self.specs, self.values, running=False, mechanism=mech)
            settings = settings_from_values(self.values)
            self.model = model_from_values(self.model, self.values)
            self.controller = Controller(self.model, settings, window=int(self.values["compute_window"]))
        except (CrossheadError, ValueError) as exc:
            raise StartupError("", str(exc)) from None
        self.throttle = Throttle(float(self.values["warn_period"]))
        self.refused = {"joint_states": 0, "trajectory": 0, "parameters": 0}
        self.answered = 0
        self.zero_answers = 0
        self.active = False
        self.was_active = False
        self.fault_message = ""
        self.last_status = "waiting for joint_states"
        self.last_message = ""
        self.last_missing = ""
        self._last_state_wall: float | None = None
        self._watchdog_active = False
        self.watchdog_events = 0
        self.trajectories_taken = 0
        self.late_trajectories = 0
        # state received -> command published, over the last compute_window states [s]
        self.answer_times: collections.deque[float] = collections.deque(maxlen=int(self.values["compute_window"]))
        self.answer_max = 0.0
        self.answers_over_period = 0
        self._pending: tuple[dict[str, Any], Any, Any, float] | None = None
        self._refusal: str | None = None
        self._fault_pending = False
        self._faults_reported = 0
        self._health = (0, 0)          # the monitor's in_use_key last reported

        self.pub_command = self.create_publisher(JointState, "drive_commands", qos.stream())
        self.pub_effort = (self.create_publisher(Float64MultiArray, "effort_controller/commands", qos.reliable())
                           if self.values["publish_effort_commands"] else None)
        self.pub_pose = self.create_publisher(PoseStamped, "estimated_pose", qos.stream())
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", qos.reliable())
        guard = self.guard.wrap
        self.create_subscription(JointState, "joint_states", guard(self._on_joint_state, self._failed_state),
                                 qos.reliable(int(self.values["state_queue_depth"])))
        # depth 5: replans published in quick succession are all seen (the latest start wins)
        self.create_subscription(JointTrajectory, "trajectory", guard(self._on_trajectory), qos.latched(5))
        self.create_service(Trigger, "estop", guard(self._on_estop, failed_service))
        self.create_service(Trigger, "reset", guard(self._on_reset, failed_service))
        self.add_pre_set_parameters_callback(guard(self._precheck_parameters, lambda exc, params: params))
        self.add_on_set_parameters_callback(guard(self._check_parameters, failed_parameters))
        self.add_post_set_parameters_callback(guard(self._apply_parameters))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(float(self.values["diagnostics_period"]),
                                             guard(self.publish_diagnostics), clock=steady)
        self._watchdog_timer = self.create_timer(min(0.02, float(self.values["state_timeout"]) / 2),
                                                 guard(self._on_watchdog), clock=steady)
        self._command = JointState()
        self._command.name = list(mech.drive_names)
        self._pose = PoseStamped()
        self._pose.header.frame_id = "world"
        self._effort = Float64MultiArray()
        self.get_logger().info(f"strategy {settings.strategy}, redundancy {settings.redundancy}, "
                               f"Ts = {settings.period} s, robot {robot_file or 'default'} ({mech.name})")
        if mech.redundancy == 0:
            self.get_logger().info(f"the {mech.name} has as many drives as degrees of freedom: the redundancy "
                                   "resolution is the identity (u = J^-T F) and 'redundancy' has no effect")
        refuse_impossible_transitions(self)
        if node_values["autostart"]:
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise StartupError("", f"cannot configure: {self.fault_message}")
            self.trigger_activate()

    # -- lifecycle --------------------------------------------------------------------------------
    @property
    def lifecycle_state(self) -> str:
        """unconfigured, inactive, active, finalized (or a transition's name)."""
        return self._state_machine.current_state[1]

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._warm_up()
        except Exception as exc:        # a settings or model problem the first steps show
            self.fault_message = f"warm-up failed: {type(exc).__name__}: {exc}"
            self.get_logger().error(self.fault_message)
            return TransitionCallbackReturn.FAILURE
        if self.controller.faults:
            # configuring again is the operator's restart: every drive and encoder is trusted again
            self.get_logger().warning(f"clearing {len(self.controller.faults)} declared fault(s): "
                                      "every encoder and drive is in use again")
            self.controller.clear_faults()
            self._faults_reported = 0
        self.fault_message = ""
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.was_active:
            self.controller.reset()     # from the measured pose, bumpless
        self.active = self.was_active = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        if self._fault_pending:
            self._fault_pending = False
            return TransitionCallbackReturn.ERROR
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.get_logger().error(f"error processing: every state is answered with zero torque; "
                                f"{self.fault_message or 'a transition failed'}; the node is unconfigured")
        self.publish_diagnostics()
        return TransitionCallbackReturn.SUCCESS

    def _warm_up(self) -> None:
        """A few steps of a throwaway controller with the same model and settings at the home
        pose: numba compiles (or loads) its kernels and the solver libraries are loaded before
        the first real state. The node's own controller is not touched."""
        mech = self.mechanism
        readings = mech.inverse_kinematics(self.model, mech.home_pose(self.model))
        warm = Controller(self.model, self.controller.settings)
        for k in range(WARM_UP_STEPS):
            warm.step(k * self.controller.settings.period, readings, np.zeros(mech.num_drives))

    def _fault(self, message: str) -> None:
        """Zero torque goes out first (the caller answered the state so), then error processing."""
        self.fault_message = self.last_message = message
        self.get_logger().error(message)
        if self.lifecycle_state == "active":
            self._fault_pending = True
            self.trigger_deactivate()

    # -- warnings ----------------------------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        self.last_message = text
        self.throttle.warn(self.get_logger(), key, text)

    # -- inputs ------------------------------------------------------------------------------------
    def _answer(self, stamp, torques) -> None:
        cmd = self._command
        cmd.header.stamp = stamp
        cmd.effort = torques.tolist() if isinstance(torques, np.ndarray) else list(torques)
        self.pub_command.publish(cmd)
        if self.pub_effort is not None:
            self._effort.data = cmd.effort
            self.pub_effort.publish(self._effort)

    def _answer_figures(self) -> dict[str, str | int]:
        times = np.fromiter(self.answer_times, float)
        p50, p99 = np.percentile(times, [50, 99]) if times.size else (np.nan, np.nan)
        return {"answer_us_p50": f"{p50 * 1e6:.1f}", "answer_us_p99": f"{p99 * 1e6:.1f}",
                "answer_us_max": f"{self.answer_max * 1e6:.1f}", "answers_over_period": self.answers_over_period}

    def _answer_time(self, seconds: float) -> None:
        """State received -> command published: kept for the percentiles, its maximum, and
        counted when it took longer than the control period (a deadline miss in free-run)."""
        self.answer_times.append(seconds)
        self.answer_max = max(self.answer_max, seconds)
        if seconds > self.controller.settings.period:
            self.answers_over_period += 1

    def _failed_state(self, exc: Exception, msg: JointState) -> None:
        """The last resort of the state callback: zero torque for that state, then error processing."""
        self._answer(msg.header.stamp, [0.0] * self.mechanism.num_drives)
        self._fault(f"the control step failed: {type(exc).__name__}: {exc}")

    def _on_joint_state(self, msg: JointState) -> None:
        received = time.perf_counter()
        try:
            positions, velocities, efforts = drive_readings(msg, self.mechanism.drive_names)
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
        if not self.active:
            self.zero_answers += 1
            self.last_status = self.lifecycle_state
            self._answer(stamp, [0.0] * self.mechanism.num_drives)
            return
        out = self.controller.step(stamp_s, positions, velocities, efforts)
        self.last_status = out.status
        missing = out.estimate.missing if out.estimate is not None else None
        names = self.mechanism.drive_names
        self.last_missing = "" if missing is None else ", ".join(names[i] for i in np.flatnonzero(missing))
        if out.message:
            self._warn(out.status if out.status != "ok" else ("missing" if self.last_missing else "note"),
                       out.message)
        self._answer(stamp, out.torques)
        self._answer_time(time.perf_counter() - received)
        self.answered += 1
        if out.estimate is not None:
            p = self._pose
            p.header.stamp = stamp
            set_task_pose(p.pose, self.mechanism, out.estimate.pose)
            self.pub_pose.publish(p)
        if len(self.controller.faults) != self._faults_reported:
            self._report_faults(stamp)
        elif self._health_changed():
            # a drive commanded zero or an encoder left out before its fault is recorded (its
            # kind is told over the next steps): the planner and the calibration hear of it now,
            # stamped with the state that showed it (their decisions then follow the loop's time)
            self.publish_diagnostics(stamp)
        if out.status == FAULT:
            # zero torque went out above; the fault takes the node through error processing
            self._fault(out.message)

    def _health_changed(self) -> bool:
        """Whether the drives or encoders in use changed since the last check."""
        monitor = self.controller.monitor
        key = (0, 0) if monitor is None else monitor.in_use_key
        if key == self._health:
            return False
        self._health = key
        return True

    def _report_faults(self, stamp) -> None:
        """Log each newly declared fault once and publish the per-drive statuses at once,
        stamped with the state of the step that recorded it."""
        faults = self.controller.faults
        for fault in faults[self._faults_reported:]:
            self.get_logger().error(f"fault at t = {fault.time:.3f} s ({fault.kind}): {fault.message}")
        self._faults_reported = len(faults)
        self._health_changed()
        self.publish_diagnostics(stamp)

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        try:
            traj = trajectory_from_msg(msg, max_points=int(self.values["max_trajectory_points"]),
                                       axes=self.mechanism.task_names)
            check_trajectory_timing(traj, self.controller.last_stamp)
            self.controller.set_trajectory(traj)
        except InputError as exc:
            self.refused["trajectory"] += 1
            self._warn("trajectory", f"dropped trajectory (the running one stays): {exc}")
            return
        self.trajectories_taken += 1
        now = self.controller.last_stamp
        late = now is not None and traj.start_time < now - 1e-9
        if late:
            # it takes over at once, where its reference may differ from the one followed
            self.late_trajectories += 1
        self.get_logger().info(f"trajectory of {traj.num_knots} knots from t = {traj.start_time:.3f} s "
                               f"to {traj.end_time:.3f} s" + (f", received late at t = {now:.3f} s" if late else ""))
        self.publish_diagnostics()      # a bringup waiting for the reference to be in place learns it now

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
            check_changes(self.specs, changes, mechanism=self.mechanism)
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
                geometry = model = model_from_values(model, values)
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
        if geometry is not None and self.controller.set_model(geometry, apply_time):
            self._warn("late geometry", f"geometry arrived after its apply time {apply_time:.6f} s (the last "
                                        f"answered state is stamped {self.controller.last_stamp:.6f} s): "
                                        "it is swapped in at the next step, so this run is not reproducible")
        if settings != self.controller.settings:
            self.controller.configure(settings)

    # -- diagnostics -------------------------------------------------------------------------------
    def diagnostics_status(self) -> DiagnosticStatus:
        c = self.controller
        p50, p99 = c.compute_time_percentiles()
        refused = sum(self.refused.values()) + c.counters["invalid"] + c.counters["stale"]
        if self.fault_message:
            level, message = "error", self.fault_message
        elif not self.active:
            level, message = "warn", f"{self.lifecycle_state}: every state answered with zero torque"
        elif c.estopped:
            level, message = "error", "emergency stop: zero torque"
        elif self.last_status == "stale":
            level, message = "warn", f"no joint_states for more than {self.values['state_timeout']} s: zero torque"
        elif self.last_status in (FK_FAILED, INVALID, NO_POSE, NONFINITE, FAULT):
            level, message = "error", self.last_message
        elif self.last_status == BRAKING:
            level, message = "error", c.monitor.fatal
        elif self.answered == 0:
            level, message = "warn", "waiting for joint_states"
        elif c.locked_stop is not None:
            locked = ", ".join(self.mechanism.drive_names[f.drive] for f in c.faults if f.kind == "locked")
            level, message = "error", (f"{locked} locked: controlled stop, holding the pose "
                                       f"{np.round(c.locked_stop.positions[-1], 5).tolist()}; trajectories are not "
                                       "followed until the node is configured again")
        elif c.faults:
            kinds = ", ".join(f"{f.kind} on {self.mechanism.drive_names[f.drive]}" for f in c.faults if f.drive >= 0)
            level, message = "warn", f"running {c.settings.strategy} with {kinds}: accommodated"
        elif self.last_missing:
            level, message = "warn", (f"running {c.settings.strategy}; no reading from {self.last_missing}: "
                                      f"pose from three encoders")
        else:
            level, message = "ok", f"running {c.settings.strategy}"
        pending = c.pending_geometry_time
        values = {
            "strategy": c.settings.strategy, "redundancy": c.settings.redundancy,
            "lifecycle": self.lifecycle_state, "answered_states": self.answered,
            "zero_torque_answers": self.zero_answers,
            "compute_us_p50": f"{p50 * 1e6:.1f}", "compute_us_p99": f"{p99 * 1e6:.1f}",
            **self._answer_figures(),
            "saturated_steps": c.counters["saturated_steps"],
            "fk_residual_um": f"{c.last_residual * 1e6:.3f}",
            "refused_inputs": refused,
            "refused_joint_states": self.refused["joint_states"] + c.counters["invalid"],
            "refused_trajectories": self.refused["trajectory"], "trajectories_taken": self.trajectories_taken,
            "late_trajectories": self.late_trajectories,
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
            "internal_errors": self.guard.count,
            "estop": c.estopped, "last_message": self.last_message,
            "fault_detection": c.monitor is not None, "faults": len(c.faults),
            "locked_stop": c.locked_stop is not None,
            "trajectories_not_followed": c.counters["trajectories_not_followed"],
            # the strategies' own tallies (QP solves, fallbacks, ...), "<strategy>.<name>"
            **c.strategy_diagnostics(),
        }
        return diag.status(self.get_name(), "control", level, message, values)

    def drive_statuses(self) -> list[DiagnosticStatus]:
        """One status per drive, ``<node>: drive_i``: OK, or ERROR with the fault that drive had
        (its kind, when it was detected, the residual that showed it) and what was done."""
        c = self.controller
        monitor = c.monitor
        names = self.mechanism.drive_names
        out = []
        for i, name in enumerate(names):
            faults = [f for f in c.faults if f.drive == i]
            values: dict[str, Any] = {
                "encoder": "left out" if monitor is not None and monitor.excluded_encoders[i] else "in use",
                "drive": "commanded zero" if monitor is not None and monitor.failed_drives[i] else "in use",
            }
            if faults:
                f = faults[-1]
                values.update({"kind": f.kind, "time_detected": f"{f.time:.6f}", "onset": f"{f.onset:.6f}",
                               "residual": f"{f.residual:.6g}", "unit": f.unit, "threshold": f"{f.threshold:.6g}",
                               "value": f"{f.value:.6g}", "source": f.source, "faults": len(faults)})
                level, message = "error", f.message
            else:
                level, message = "ok", "no fault" if monitor is not None else "fault detection off"
            out.append(diag.status(self.get_name(), name, level, message, values))
        return out

    def publish_diagnostics(self, stamp=None) -> None:
        """The statuses, stamped ``stamp`` (a state's builtin_interfaces/Time) or the node clock's now."""
        self.pub_diagnostics.publish(diag.array(self.get_clock().now().to_msg() if stamp is None else stamp,
                                                [self.diagnostics_status(), *self.drive_statuses()]))


def main(args=None) -> int:
    """Console script ``controller_node``; returns the process exit code (crosshead_ros.main)."""
    return run_node(ControllerNode, "controller_node", args)


if __name__ == "__main__":
    sys.exit(main())
