"""The sim node: a drive node whose default backend is the simulated plant (DESIGN §3, §5, §6).

Publishes (relative names; the bringup runs the node in namespace /crosshead):
``joint_states`` (sensor_msgs/JointState, drive_1..drive_4, stamped with the sim time of the
sample), ``/clock`` (best effort, as ROS' clock subscribers expect), ``ground_truth/pose``,
``robot_markers`` (about ``marker_rate`` Hz of sim time) and ``/diagnostics`` (every
``diagnostics_period`` s of wall time).

Subscribes ``drive_commands`` (sensor_msgs/JointState, effort = torques, stamped with the
state it answers) and, in free_run only, ``effort_controller/commands``
(std_msgs/Float64MultiArray, the ros2_control forward command convention).

Service ``reset`` (std_srvs/Trigger): the robot goes back to ``initial_pose`` at rest. Sim
time does not go back (ROS nodes with use_sim_time dislike a clock jumping backwards): the
reset state is published as the next step, stamped t_{k+1}, and in lockstep the sim then
waits for that stamp, so a late answer to the old state is dropped as a wrong stamp.

Lockstep: the command callback itself steps the plant and publishes the next state, so the
loop runs as fast as the messages go round; a steady-clock timer only checks the timeouts.
Free-run: a steady-clock timer steps the plant to follow the wall clock times
``real_time_factor`` (catching up at most a few steps per tick), holding the last command;
the watchdog zeroes torques for a command older than ``watchdog_timeout`` of sim time.

Time: stamps and /clock are k * Ts from the node's own step counter; the node never stamps
with the wall clock. All timers run on the steady clock, so the node works whatever its
use_sim_time says (it forces use_sim_time off: it is the source of /clock).

Faults (the plant left its workspace, lockstep gave up, a backend error): logged once as an
error, reported in /diagnostics (level ERROR) and publishing of states stops; the node stays
up so that the fault can be seen and ``reset`` can recover. With ``duration`` > 0 (a batch
run) the node instead exits with code 1.

Bad input never stops the loop: a malformed command is dropped and counted by reason
(``CommandParser``, ``dropped.*`` in /diagnostics) with a throttled warning, an invalid
parameter (alone or in a batch) is refused with a reason naming it and changes nothing, and
``reset`` before the first state is refused. Every callback runs behind a last resort
(``guard.CallbackGuard``): an unexpected exception is logged with its traceback and counted
(``internal_errors``), and the node keeps running.
"""
from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration as RclpyDuration
from rclpy.exceptions import ParameterException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import plant_mechanism
from crosshead_ros import diagnostics as diag
from crosshead_ros import qos
from crosshead_ros.conversions import format_stamp, set_stamp, stamp_to_ns
from crosshead_ros.errors import StartupError
from crosshead_ros.guard import CallbackGuard, failed_parameters
from crosshead_ros.lifecycle import refuse_impossible_transitions
from crosshead_ros.main import EXIT_FAULT, EXIT_OK, run_node
from crosshead_ros.parameters import NamedRefusals, declare, declare_string_array
from crosshead_ros.throttle import Throttle

from . import settings as cfg
from .backend import BackendError, BackendSettings, backend_class
from .lockstep import (
    DROP_REASONS,
    CommandError,
    CommandLatency,
    CommandParser,
    GateAction,
    HorizonGate,
    LockstepGate,
    RingStats,
    Watchdog,
)
from .messages import RobotMarkers, StateMessages

#: Free-run: most steps taken in one timer tick to catch up with the wall clock; a longer
#: lag is dropped (counted as overrun steps) rather than replayed as a burst.
MAX_CATCHUP = 5

RUNNING, FAULTED, FINISHED, INACTIVE = "running", "faulted", "finished", "inactive"


def _reset_failed(exc: Exception, request, response):
    response.success = False
    response.message = f"reset failed: internal error {type(exc).__name__}: {exc}"
    return response


class SimNode(NamedRefusals, LifecycleNode):
    """The sim node, a managed drive node (see the module docstring).

    Raises:
        StartupError: an invalid parameter, or (with ``autostart``) a backend that cannot be
            configured; the message names the parameter.
    """

    def __init__(self, **node_kwargs: Any):
        super().__init__("sim_node", **node_kwargs)
        self.guard = CallbackGuard(self.get_logger().error)
        # every callback behind the last resort; the parameter and service callbacks answer
        # with a refusal instead of nothing
        for name in ("_on_drive_command", "_on_forward_command", "_on_gate_timer", "_on_tick", "_on_wait_timer",
                     "_on_horizon", "publish_diagnostics", "_apply_parameters"):
            setattr(self, name, self.guard.wrap(getattr(self, name)))
        self._check_parameters = self.guard.wrap(self._check_parameters, failed_parameters)
        self._on_reset = self.guard.wrap(self._on_reset, _reset_failed)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.get_parameter("use_sim_time").value:
            self.get_logger().info("use_sim_time ignored: sim_node is the source of /clock")
            self.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, False)])
        self.values = self._declare_parameters()
        self.done = Future()
        self.period_ns = cfg.period_ns(self.values)
        self.period = self.period_ns * 1e-9
        self.mode = self.values["mode"]
        self.step = 0
        self.state = INACTIVE
        self.fault_message = ""
        self.backend = None
        self._backend_cls, self._backend_options = self._backend_parameters()
        self.parser = CommandParser(self.mechanism.drive_names)
        self._configure_error: StartupError | None = None
        self._fault_pending = False

        self.dropped = {reason: 0 for reason in DROP_REASONS}
        self.saturated_steps = 0
        self.saturated_samples = 0
        self.overrun_steps = 0
        self.throttle = Throttle(1.0)
        self.round_trip = RingStats()
        self.tick_interval = RingStats()
        self.command_latency = CommandLatency()
        self.gate = LockstepGate(self.values["command_timeout"], self.values["stop_timeout"],
                                 self.values["start_timeout"])
        self.watchdog = Watchdog(int(round(self.values["watchdog_timeout"] * 1e9)), drives=self.mechanism.num_drives)
        self._messages = StateMessages(self.parser.names, self.mechanism)
        self._markers = RobotMarkers()
        self._next_marker_ns = 0
        self._next_clock_ns = 0
        self._clock_period_ns = int(round(self.values["clock_period"] * 1e9))
        self._publish_time = 0.0
        self._diag_wall = time.monotonic()
        self._diag_step = 0
        self._loop_start: tuple[float, int] | None = None     # (wall time, step) of the first state
        self.horizon = HorizonGate(self._horizon_nodes(), self.values["horizon_timeout"])

        self.pub_joint_states = self.create_publisher(JointState, "joint_states", qos.stream())
        self.pub_clock = self.create_publisher(ClockMsg, "/clock", qos.clock())
        self.pub_pose = self.create_publisher(PoseStamped, "ground_truth/pose", qos.stream())
        self.pub_markers = self.create_publisher(MarkerArray, "robot_markers", qos.reliable())
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", qos.reliable())
        # free-run holds the newest command only: an older one is never applied after it
        self.create_subscription(JointState, "drive_commands", self._on_drive_command,
                                 qos.reliable(qos.FREE_RUN_DEPTH if self.mode == "free_run" else 10))
        if self.mode == "free_run":
            self.create_subscription(Float64MultiArray, "effort_controller/commands",
                                     self._on_forward_command, qos.reliable())
        elif self.horizon.names:
            # each node's last horizon, also for a sim that starts after it
            self.create_subscription(Header, "lockstep/horizon", self._on_horizon, qos.latched(10))
        # node-private: the controller offers its own reset (of an estop) in the namespace
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._diag_timer = self.create_timer(self.values["diagnostics_period"], self.publish_diagnostics,
                                             clock=self._steady)
        self._tick_timer = None
        self._gate_timer = None
        self._wait_timer = None
        self._subscribers_seen_at: float | None = None
        refuse_impossible_transitions(self)
        if self.values["autostart"]:
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise self._configure_error or StartupError("backend", "the drives could not be configured")
            self.trigger_activate()

    # -- lifecycle: configure (backend connected, no torque), activate (drives enabled, loop
    #    runs), deactivate (zero torque, drives disabled), error processing (zero torque first)
    @property
    def lifecycle_state(self) -> str:
        """The managed-node state: unconfigured, inactive, active, finalized (or a transition)."""
        return self._state_machine.current_state[1]

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._configure_error = None
        try:
            self.backend = self._make_backend()
        except StartupError as exc:
            self._configure_error = exc
            self.get_logger().error(f"cannot configure the drives: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.parser = CommandParser(self.backend.joint_names)
        self._messages = StateMessages(self.backend.joint_names, self.mechanism)
        if self.step > 0:
            # configured again (after a fault): the plant starts over at rest at the initial
            # pose, and sim time goes on from the next step (it never goes back)
            self.step += 1
            self.backend.reset(list(self.values["initial_pose"]), self._stamp() * 1e-9)
        self.state = INACTIVE
        self.get_logger().info(
            f"configured: {self.mode}, Ts = {self.period} s, backend {self.values['backend']}"
            + (f", {self.backend.simulator.substeps} substeps" if hasattr(self.backend, "simulator") else ""))
        if self.mode == "free_run":
            self._start_free_run()      # states go on with zero torque while inactive
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.backend.activate()
        except BackendError as exc:
            self.get_logger().error(f"cannot enable the drives: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.state = RUNNING
        self.fault_message = ""
        self.watchdog.clear()
        if self.values["wait_for_subscribers"] > 0 and self._loop_start is None:
            self.get_logger().info(f"waiting for {self.values['wait_for_subscribers']} subscriber(s) of "
                                   f"joint_states before the first state")
            self._wait_timer = self.create_timer(0.05, self._on_wait_timer, clock=self._steady)
        else:
            self._begin()
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._disable_drives()
        if self.state == RUNNING:
            self.state = INACTIVE
        if self._fault_pending:         # a fault during the run: on to error processing
            self._fault_pending = False
            return TransitionCallbackReturn.ERROR
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._disable_drives()
        self._stop_free_run()
        self._release_backend()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._disable_drives()
        self._stop_free_run()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._disable_drives()          # zero torque first, whatever went wrong
        self._stop_free_run()
        self._release_backend()
        self.get_logger().error(f"error processing: drives at zero torque and disabled; "
                                f"{self.fault_message or 'a transition failed'}; the node is unconfigured")
        self.publish_diagnostics()
        return TransitionCallbackReturn.SUCCESS

    def _disable_drives(self) -> None:
        """Zero torque and drives disabled (the loop stops); states go on in free-run."""
        self._stop_timers()
        if self._wait_timer is not None:
            self.destroy_timer(self._wait_timer)
            self._wait_timer = None
        if self.backend is not None:
            try:
                self.backend.deactivate()
            except BackendError as exc:
                self.get_logger().error(f"disabling the drives: {exc}")

    def _stop_free_run(self) -> None:
        if self._tick_timer is not None:
            self.destroy_timer(self._tick_timer)
            self._tick_timer = None

    def flush_streams(self, timeout: float = 2.0) -> None:
        """Before exiting: let reliable readers (a recorder) acknowledge the last states,
        which would otherwise die with this process's writer history."""
        for pub in (self.pub_joint_states, self.pub_pose):
            pub.wait_for_all_acked(RclpyDuration(seconds=timeout))

    def _begin(self) -> None:
        """Publish the first state and start the loop (lockstep gate or free-run ticks)."""
        if self._loop_start is None:
            self._loop_start = (time.monotonic(), self.step)
        if self.mode == "lockstep":
            self._gate_timer = self.create_timer(self._gate_check_period(), self._on_gate_timer,
                                                 clock=self._steady)
            self._release()
        elif self._tick_timer is None:
            self._publish_current()
            self._start_free_run()

    def _horizon_nodes(self) -> tuple[str, ...]:
        """The ``horizon_nodes`` parameter (a string array, declared by type: unset = none)."""
        return tuple(declare_string_array(
            self, "horizon_nodes", "lockstep: nodes whose lockstep/horizon the sim waits for before it publishes "
            "a state (a node that acts on the loop at sim times it fixes in advance, such as an applying "
            "calibration); empty = none"))

    def _release(self) -> None:
        """Lockstep: publish the stepped state unless a horizon node holds it (then the
        horizon callback or the gate timer releases it later)."""
        if not self.horizon.allows(self._stamp(), time.monotonic()):
            return
        self._publish_current()
        if not self._check_duration():
            self.gate.published(self._stamp(), time.monotonic())

    @property
    def _held(self) -> bool:
        return self.horizon.held_since is not None

    def _on_horizon(self, msg: Header) -> None:
        horizon_ns = stamp_to_ns(msg.stamp.sec, msg.stamp.nanosec)
        if self.horizon.update(msg.frame_id, horizon_ns) and self._held and self.state == RUNNING:
            self._release()

    def _on_wait_timer(self) -> None:
        """Hold the start until the state's subscribers are there (then start_delay more)."""
        now = time.monotonic()
        if self._subscribers_seen_at is None:
            if self.pub_joint_states.get_subscription_count() < self.values["wait_for_subscribers"]:
                return
            self._subscribers_seen_at = now
        if now - self._subscribers_seen_at < self.values["start_delay"]:
            return
        self.destroy_timer(self._wait_timer)
        self._wait_timer = None
        self._begin()

    # -- set-up ------------------------------------------------------------------------------
    def _declare_parameters(self) -> dict[str, Any]:
        robot = declare(self, [cfg.SPECS["plant_file"], cfg.SPECS["mechanism"]])
        try:
            self.mechanism = plant_mechanism(robot["plant_file"] or None, robot["mechanism"] or None)
        except CrossheadError as exc:
            raise StartupError("plant_file", str(exc)) from None
        values = {**robot, **declare(self, [s for s in cfg.parameters(self.mechanism) if s.name not in robot])}
        values["initial_pose"] = [float(v) for v in values["initial_pose"]]
        try:
            cfg.validate(values, self.mechanism)
        except cfg.SettingsError as exc:
            raise StartupError(exc.field, exc.message) from None
        return values

    def _backend_parameters(self) -> tuple[type, dict[str, str]]:
        """The backend class named by ``backend`` and its ``backend_options.*`` (declared here).

        Raises:
            StartupError: an unknown backend (the message lists the known ones) or an option
                of the wrong type.
        """
        try:
            cls = backend_class(self.values["backend"])
        except BackendError as exc:
            raise StartupError("backend", str(exc)) from None
        options = {}
        for name, (default, description) in cls.OPTIONS.items():
            full = f"backend_options.{name}"
            try:
                self.declare_parameter(full, str(default), ParameterDescriptor(description=description,
                                                                               read_only=True))
            except ParameterException as exc:
                override = getattr(self, "_parameter_overrides", {}).get(full)
                got = repr(override.value) if override is not None else str(exc)
                raise StartupError(full, f"expected a string, got {got}") from None
            options[name] = self.get_parameter(full).value
        return cls, options

    def _make_backend(self):
        """A configured backend (connected, drives not enabled). Raises StartupError."""
        substeps = self.values["substeps"] or None
        backend = self._backend_cls()
        try:
            backend.configure(BackendSettings(period=self.period, substeps=substeps,
                                              plant_file=self.values["plant_file"], seed=self.values["seed"],
                                              initial_pose=tuple(self.values["initial_pose"]),
                                              options=self._backend_options, mechanism=self.mechanism.name))
        except BackendError as exc:
            raise StartupError(exc.field or "backend", str(exc)) from None
        return backend

    def _gate_check_period(self) -> float:
        return max(1e-3, min(0.025, self.values["command_timeout"] / 4.0))

    # -- parameters at run time -----------------------------------------------------------------
    def _check_parameters(self, params: list[Parameter]) -> SetParametersResult:
        candidate = dict(self.values)
        for p in params:
            if p.name == "use_sim_time" and p.value:
                return SetParametersResult(successful=False, reason="use_sim_time: expected false (sim_node is "
                                           "the source of /clock and stamps with its own step counter), got true")
            if p.name in cfg.SPECS:
                candidate[p.name] = p.value
        try:
            candidate["initial_pose"] = [float(v) for v in candidate["initial_pose"]]
            cfg.validate(candidate, self.mechanism)
        except (cfg.SettingsError, TypeError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if candidate["initial_pose"] != self.values["initial_pose"] and self.backend is not None:
            reason = self.backend.check_pose(candidate["initial_pose"])
            if reason:
                return SetParametersResult(successful=False,
                                           reason=f"initial_pose {candidate['initial_pose']}: {reason}")
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        changed = set()
        for p in params:
            if p.name in cfg.SPECS:
                value = [float(v) for v in p.value] if p.name == "initial_pose" else p.value
                if value != self.values[p.name]:
                    changed.add(p.name)
                self.values[p.name] = value
        self.gate.command_timeout = self.values["command_timeout"]
        self.gate.stop_timeout = self.values["stop_timeout"]
        self.gate.start_timeout = self.values["start_timeout"]
        self.watchdog.timeout_ns = int(round(self.values["watchdog_timeout"] * 1e9))
        if "command_timeout" in changed and self._gate_timer is not None:
            self.destroy_timer(self._gate_timer)
            self._gate_timer = self.create_timer(self._gate_check_period(), self._on_gate_timer, clock=self._steady)
        if "diagnostics_period" in changed:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(self.values["diagnostics_period"], self.publish_diagnostics,
                                                 clock=self._steady)
        if "real_time_factor" in changed and self.mode == "free_run" and self.state == RUNNING:
            self._start_free_run()
        if "duration" in changed:
            self._check_duration()

    # -- the loop ----------------------------------------------------------------------------------
    def _stamp(self) -> int:
        return self.step * self.period_ns

    def _publish_current(self) -> None:
        """Publish the current sample (joint_states, /clock, ground truth, markers when due)."""
        t_ns = self._stamp()
        positions, velocities, efforts = self.backend.read(t_ns * 1e-9, self.period)
        truth = self.backend.ground_truth()
        msgs = self._messages
        msgs.fill(t_ns, positions, velocities, efforts, None if truth is None else truth[0])
        if t_ns >= self._next_clock_ns:
            # every subscriber of /clock (each node on sim time) pays for each one: at most
            # one every clock_period of sim time
            self._next_clock_ns = t_ns + self._clock_period_ns
            self.pub_clock.publish(msgs.clock)
        if truth is not None:
            self.pub_pose.publish(msgs.pose)
        if self.values["publish_markers"] and t_ns >= self._next_marker_ns:
            self._publish_markers(t_ns)
        self._publish_time = time.perf_counter()
        self.pub_joint_states.publish(msgs.joint_state)   # last: the controller answers at once
        if self.mode == "free_run" and self.state == RUNNING:
            self.command_latency.published(t_ns, self._publish_time)

    def _publish_markers(self, t_ns: int) -> None:
        step_ns = int(round(1e9 / self.values["marker_rate"]))
        self._next_marker_ns = max(self._next_marker_ns + step_ns, t_ns + 1)
        if self.pub_markers.get_subscription_count() == 0:
            return      # a MarkerArray costs about 0.5 ms to fill and publish: only for a listener
        lines = self.backend.markers()
        if lines is not None:
            self._markers.fill(t_ns, lines)
            self.pub_markers.publish(self._markers.array)

    def _advance(self, torques: np.ndarray, *, publish: bool = True) -> bool:
        """Apply torques over one period and publish the new state (lockstep leaves that to
        ``_release``); False when the loop stopped."""
        try:
            clipped = self.backend.write(self._stamp() * 1e-9, self.period, torques)
        except BackendError as exc:
            self._fault(f"backend {self.values['backend']}: {exc}")
            return False
        if clipped.any():
            self.saturated_steps += 1
            self.saturated_samples += int(clipped.sum())
        self.step += 1
        if not publish:
            return True
        self._publish_current()
        return not self._check_duration()

    def _check_duration(self) -> bool:
        duration = self.values["duration"]
        if duration > 0.0 and self.state == RUNNING and self._stamp() >= round(duration * 1e9):
            self.state = FINISHED
            self.get_logger().info(f"duration {duration} s reached at step {self.step}; stopping")
            self._stop_timers()
            self._stop_free_run()
            self.publish_diagnostics()
            if not self.done.done():
                self.done.set_result(EXIT_OK)
            return True
        return False

    def _fault(self, message: str) -> None:
        """A fault in the loop: zero torque before anything else, then report it; a batch
        run (``duration``) ends with EXIT_FAULT, otherwise the node goes through error
        processing to unconfigured (``reset``, or configure and activate, recovers)."""
        self._disable_drives()
        self._stop_free_run()
        self.state = FAULTED
        self.fault_message = message
        self.get_logger().error(message)
        self.publish_diagnostics()
        if self.values["duration"] > 0.0:
            if not self.done.done():
                self.done.set_result(EXIT_FAULT)
        elif self.lifecycle_state == "active":
            self._fault_pending = True
            self.trigger_deactivate()

    def _stop_timers(self) -> None:
        """Stop the lockstep gate (the free-run ticks are ``_stop_free_run``'s)."""
        if self._gate_timer is not None:
            self.destroy_timer(self._gate_timer)
            self._gate_timer = None

    def _drop(self, reason: str, message: str) -> None:
        self.dropped[reason] += 1
        if reason == "not_running" and self.state == FINISHED:
            return      # the controller's answer to the last state of a finished run: expected
        ok, suppressed = self.throttle.ready(reason, time.monotonic())
        if ok:
            more = f" ({suppressed} more since the last warning)" if suppressed else ""
            self.get_logger().warning(f"dropped command ({reason}): {message}{more}")

    def _on_drive_command(self, msg: JointState) -> None:
        if self.state != RUNNING:
            self._drop("not_running", f"the sim is {self.state}")
            return
        stamp = msg.header.stamp
        if self.mode == "lockstep":
            stamp_ns = stamp_to_ns(stamp.sec, stamp.nanosec)
            if stamp_ns != self.gate.expected_ns:
                self._drop("wrong_stamp", f"stamped {format_stamp(stamp_ns)}, waiting for "
                           f"{format_stamp(self._stamp())}")
                return
        try:
            torques = self.parser.joint_state(msg.name, msg.effort)
        except CommandError as exc:
            self._drop(exc.reason, str(exc))
            return
        if self.mode == "lockstep":
            self.round_trip.add(time.perf_counter() - self._publish_time)
            advanced = self._advance(torques, publish=False)   # should it raise, the gate still waits
            self.gate.answered()
            if advanced:
                self._release()
        else:
            # free-run holds a command from its arrival; a stamp after the current state's
            # (or before 0) answers no state the sim published
            stamp_ns = stamp_to_ns(stamp.sec, stamp.nanosec)
            if not 0 <= stamp_ns <= self._stamp():
                self._drop("wrong_stamp", f"stamped {format_stamp(stamp_ns)}, after the current state "
                           f"{format_stamp(self._stamp())} or before 0")
                return
            self.command_latency.answered(stamp_ns, time.perf_counter(), self._stamp())
            self.watchdog.hold(torques, self._stamp())

    def _on_forward_command(self, msg: Float64MultiArray) -> None:
        if self.state != RUNNING:
            self._drop("not_running", f"the sim is {self.state}")
            return
        try:
            torques = self.parser.array(msg.data)
        except CommandError as exc:
            self._drop(exc.reason, str(exc))
            return
        self.watchdog.hold(torques, self._stamp())

    def _on_gate_timer(self) -> None:
        if self.state != RUNNING:
            return
        now = time.monotonic()
        if self._held:
            late = self.horizon.expire(self._stamp(), now)
            if late:
                self.get_logger().warning(
                    f"{', '.join(late)} held the state {format_stamp(self._stamp())} for more than "
                    f"horizon_timeout = {self.values['horizon_timeout']} s; no longer waiting for "
                    f"{'it' if len(late) == 1 else 'them'}: this run is not reproducible")
                self._release()
            return
        action = self.gate.poll(now)
        if action == GateAction.REPUBLISH:
            ok, _ = self.throttle.ready("republish", now)
            if ok and self.gate.answered_once:
                self.get_logger().warning(f"no drive_commands for {format_stamp(self._stamp())} after "
                                          f"{self.values['command_timeout']} s; re-publishing the state")
            self._publish_current()
        elif action == GateAction.GIVE_UP:
            self._fault(self.gate.give_up_message(now))

    # -- free run -----------------------------------------------------------------------------------
    def _start_free_run(self) -> None:
        if self._tick_timer is not None:
            self.destroy_timer(self._tick_timer)
        self._wall0 = time.monotonic()
        self._step0 = self.step
        self._last_tick = None
        self._tick_timer = self.create_timer(self.period / self.values["real_time_factor"], self._on_tick,
                                             clock=self._steady)

    def _on_tick(self) -> None:
        if self.state not in (RUNNING, INACTIVE) or self.backend is None:
            return
        now = time.monotonic()
        if self._last_tick is not None:
            self.tick_interval.add(now - self._last_tick)
        self._last_tick = now
        owed = int((now - self._wall0) * self.values["real_time_factor"] / self.period) - (self.step - self._step0)
        if owed > MAX_CATCHUP:
            self.overrun_steps += owed - MAX_CATCHUP
            self._step0 -= owed - MAX_CATCHUP      # forget the lag instead of bursting
            owed = MAX_CATCHUP
        trips = self.watchdog.trips
        for _ in range(owed):
            # inactive: the drives are disabled (the backend delivers no torque) and the
            # readings go on
            torques = (self.watchdog.torques(self._stamp()) if self.state == RUNNING
                       else np.zeros(len(self.parser.names)))
            if not self._advance(torques):
                return
        if self.watchdog.trips != trips:
            ok, suppressed = self.throttle.ready("watchdog", now)
            if ok:
                self.get_logger().warning(
                    f"watchdog: no command for more than {self.values['watchdog_timeout']} s of sim time; "
                    f"zero torque (trip {self.watchdog.trips})")

    # -- reset ----------------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        if self.state == FINISHED:
            response.success = False
            response.message = "the run is finished (duration reached); nothing to reset"
            return response
        if self.state == FAULTED and self.lifecycle_state == "unconfigured":
            # after error processing: configure the drives again (the plant starts over at the
            # initial pose, at rest, at the next step) and enable them
            was = self.fault_message
            if (self.trigger_configure() != TransitionCallbackReturn.SUCCESS
                    or self.trigger_activate() != TransitionCallbackReturn.SUCCESS):
                response.success = False
                response.message = f"reset: the drives could not be configured and enabled again ({was})"
                return response
            response.success = True
            response.message = (f"reset to pose {list(self.values['initial_pose'])} at rest; sim time continues "
                                f"at {format_stamp(self._stamp())} (cleared fault: {was}; drives configured "
                                f"and enabled again)")
            self.get_logger().info(response.message)
            return response
        if self.lifecycle_state != "active":
            response.success = False
            response.message = f"the drives are {self.lifecycle_state}: activate the node first"
            return response
        if self._wait_timer is not None:
            response.success = False
            response.message = (f"the loop has not started yet (waiting for {self.values['wait_for_subscribers']} "
                                f"subscriber(s) of joint_states); the robot is at its initial pose")
            return response
        pose = list(self.values["initial_pose"])
        next_ns = (self.step + 1) * self.period_ns
        try:
            self.backend.reset(pose, next_ns * 1e-9)
        except BackendError as exc:
            response.success = False
            response.message = str(exc)
            return response
        self.step += 1
        was = self.state
        self.state = RUNNING
        self.fault_message = ""
        self.watchdog.clear()
        self._publish_current()
        if self.mode == "lockstep":
            self.gate.expected_ns = None
            self.gate.published(self._stamp(), time.monotonic())
            if self._gate_timer is None:
                self._gate_timer = self.create_timer(self._gate_check_period(), self._on_gate_timer,
                                                     clock=self._steady)
        elif was != RUNNING or self._tick_timer is None:
            self._start_free_run()
        else:
            self._step0 += 1      # the reset took one step's worth of sim time
        response.success = True
        response.message = (f"reset to pose {pose} at rest; sim time continues at {format_stamp(self._stamp())}"
                            + (f" (cleared fault: {was})" if was == FAULTED else ""))
        self.get_logger().info(response.message)
        return response

    # -- diagnostics ------------------------------------------------------------------------------------
    def diagnostic_values(self) -> dict[str, Any]:
        """The figures /diagnostics reports, by key."""
        now = time.monotonic()
        wall = now - self._diag_wall
        rtf = (self.step - self._diag_step) * self.period / wall if wall > 0 else 0.0
        self._diag_wall, self._diag_step = now, self.step
        values = {"mode": self.mode, "state": self.state, "lifecycle": self.lifecycle_state,
                  "backend": self.values["backend"], "step": self.step,
                  "sim_time": self._stamp() * 1e-9, "rtf": rtf,
                  "saturated_steps": self.saturated_steps, "saturated_samples": self.saturated_samples}
        for reason, count in self.dropped.items():
            values[f"dropped.{reason}"] = count
        values["dropped_total"] = sum(self.dropped.values())
        if self._loop_start is not None and now > self._loop_start[0]:
            # the whole run's real-time factor (rtf above is since the last status)
            values["loop_rtf"] = (self.step - self._loop_start[1]) * self.period / (now - self._loop_start[0])
        if self.mode == "lockstep":
            p50, p99 = self.round_trip.percentiles(50, 99)
            values.update({"republishes": self.gate.republishes, "waiting_for": format_stamp(self._stamp()),
                           "round_trip_us_p50": p50 * 1e6, "round_trip_us_p99": p99 * 1e6})
            if self.horizon.names:
                values.update({"horizon_holds": self.horizon.holds, "horizon_held_s": self.horizon.held_wall,
                               "horizon_timeouts": self.horizon.timeouts, "horizons_refused": self.horizon.refused,
                               "holding_for": ", ".join(self.horizon.blocking(self._stamp())) if self._held else ""})
        else:
            p50, p99 = self.tick_interval.percentiles(50, 99)
            values.update({"watchdog_trips": self.watchdog.trips, "watchdog_active": self.watchdog.tripped,
                           "overrun_steps": self.overrun_steps, "tick_interval_us_p50": p50 * 1e6,
                           "tick_interval_us_p99": p99 * 1e6, **self.command_latency.figures()})
        if self.backend is not None:
            values.update({f"backend.{key}": value for key, value in self.backend.status().items()})
        values["internal_errors"] = self.guard.count
        if self.guard.last:
            values["last_internal_error"] = self.guard.last
        if self.fault_message:
            values["fault"] = self.fault_message
        return values

    def publish_diagnostics(self) -> None:
        values = self.diagnostic_values()
        if self.state == FAULTED:
            level, message = "error", self.fault_message
        elif self.mode == "free_run" and self.watchdog.tripped:
            level, message = "warn", "watchdog: command too old, zero torque"
        elif self.state == FINISHED:
            level, message = "ok", "finished"
        elif self.state == INACTIVE:
            level, message = "ok", f"{self.lifecycle_state}: zero torque"
        else:
            level, message = "ok", "running"
        hardware = f"crosshead_sim/{self.values['backend']}"
        stamp = Time()
        set_stamp(stamp, self._stamp())
        self.pub_diagnostics.publish(diag.array(stamp, [diag.status(self.get_name(), "drives", level, message,
                                                                    values, hardware)]))

    def close(self) -> None:
        """On the way out: let readers acknowledge a finished run's last states, then zero
        torque and drives disabled, and the devices released."""
        if self.state == FINISHED:
            self.flush_streams()
        self._disable_drives()
        self._release_backend()

    def _release_backend(self) -> None:
        backend, self.backend = self.backend, None
        if backend is not None:
            try:
                backend.close()
            except Exception as exc:  # noqa: BLE001 - released as far as it goes; say what failed
                self.get_logger().error(f"releasing the backend: {type(exc).__name__}: {exc}")


def main(args=None) -> int:
    """Console script ``sim_node``: run the node until stopped, ``duration`` or a fault.

    Returns:
        EXIT_OK (0) after SIGINT/SIGTERM or ``duration``; EXIT_FAULT (1) after a fault in a
        run with ``duration``; EXIT_STARTUP (2) when start-up fails (the message names the
        parameter).
    """
    return run_node(SimNode, "sim_node", args)


if __name__ == "__main__":
    sys.exit(main())
