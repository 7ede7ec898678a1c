"""calibration_node: online calibration of the robot's geometry, on sim time.

The robot comes from ``robot_file`` (which names its mechanism) or ``mechanism``
(``crosshead_model.mechanism.load_robot_file``). The Crosshead self-calibrates from its
redundant encoders (``mode: self``) or adds measured poses (``mode: external``); a robot
without a redundant drive (the Delta 3-PRS) is calibrated in external mode whatever
``mode`` says, and the node says why in one log line.

A thin shell around :class:`session.CalibrationSession`, which decides everything (batches
by stamps, solves in order, adoption, apply queues, the lockstep horizon, the final solve,
the calibrated YAML). The node owns the parameters, QoS, timers and the conversion between
messages and the session's plain values:

- subscribes ``joint_states`` (sensor_msgs/JointState, the mechanism's drive names:
  ``drive_1``..``drive_4``, ``slider_1``..``slider_3``) and, in external mode,
  ``ground_truth/pose`` (geometry_msgs/PoseStamped, read as the mechanism's task pose),
  both reliable with the streams' deep queue so that no sample is lost; ``inputs`` checks
  every message, and a refused one goes to the session to be counted and warned about
  (throttled);
- subscribes ``/diagnostics`` (reliable, as every node publishes it) for the controller's
  per-drive statuses (``crosshead_ros.drive_health``): from an encoder the controller leaves
  out the session stops collecting (see ``session.CalibrationSession.controller_health``);
  a drive commanded zero is reported and changes nothing;
- publishes every estimate on ``calibration/estimate`` (std_msgs/Float64MultiArray: the P
  parameters of the geometry vector, then their P standard deviations; the Crosshead's 28
  of DESIGN §3, with ``eccentricity_terms`` 36: the 28, then ``eccentricity_sin[1..4]``,
  ``eccentricity_cos[1..4]`` [rad]; the Delta's 18), the session's status on /diagnostics ("calibration_node:
  calibration", the mode in force in its message) and its horizon on ``lockstep/horizon``
  (std_msgs/Header, latched);
- sends the session's apply calls: one ``set_parameters_atomically`` per target with the
  mechanism's ``geometry.*`` arrays and ``geometry_apply_time``, and hands the answers back;
- runs the solves in one worker thread, or in a child process with ``solver_process`` (no
  callback waits for a solve, except at the final one); a 20 ms timer takes up finished ones;
- ``close()`` at shutdown: the final solve unless it came, its estimate and status
  published, and a bounded wait until they are acknowledged, so a recorder still running
  gets them.

Every callback runs behind ``crosshead_ros.guard.CallbackGuard``: an unexpected exception is
logged with its traceback and counted (``internal_errors``), and the node keeps its samples
and runs on.
"""
from __future__ import annotations

import concurrent.futures

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue, SetParametersResult
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import load_robot_file
from crosshead_ros import diagnostics, qos
from crosshead_ros.conversions import set_stamp, stamp_ns
from crosshead_ros.drive_health import drive_health
from crosshead_ros.errors import InputError, StartupError
from crosshead_ros.guard import CallbackGuard, failed_parameters
from crosshead_ros.main import run_node
from crosshead_ros.parameters import NamedRefusals, declare, descriptor

from . import settings as cfg
from .inputs import parse_joint_state, parse_pose
from .session import Actions, ApplyCall, CalibrationSession

NODE_NAME = "calibration_node"
#: Writer history of calibration/estimate (estimates handled in one go stay deliverable).
ESTIMATE_DEPTH = 100
#: Reader history of /diagnostics (every node's statuses; the controller's per-drive ones matter).
DIAGNOSTICS_DEPTH = 50
#: Longest wait at shutdown for the last estimate and status to be acknowledged [s].
FLUSH_TIMEOUT = 3.0
#: How often finished solves are taken up and unreachable targets retried [s wall] (a timer
#: rather than a guard condition woken by the worker: rclpy's events executor takes no guard
#: conditions, and a finished solve is also taken up with the next message).
RETRY_PERIOD = 0.02


class CalibrationNode(NamedRefusals, Node):
    """The online calibration node (see the module docstring).

    Parameters: the table ``settings.PARAMETERS`` (each with its description and range);
    ``estimate_period``, ``final_time``, ``apply_delay`` and ``max_stamp_jump`` are sim time,
    counted in the stamps of ``joint_states``.

    Attributes:
        session: the calibration's logic and state.

    Raises:
        StartupError: an invalid start-up parameter or robot file, named with what was
            expected and what came.
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.guard = CallbackGuard(self.get_logger().error)
        self.values = self._declare_parameters()
        v = self.values
        try:
            model = load_robot_file(v["robot_file"] or None, mechanism=v["mechanism"] or None)
        except (CrossheadError, OSError, ValueError) as exc:
            raise StartupError("robot_file", str(exc)) from None

        # clients are made at start so that they are discovered before the first estimate is adopted
        self._target_clients: dict[str, rclpy.client.Client] = {}
        self._update_clients()
        # the session says in one line when the robot cannot be calibrated in the mode asked for
        self.session = CalibrationSession(
            v, model, runner=concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="calibration"),
            is_available=self._target_ready, log=self.get_logger())
        self.mechanism = self.session.mechanism

        self.add_on_set_parameters_callback(self.guard.wrap(self._on_set_parameters, failed_parameters))
        self.add_post_set_parameters_callback(self.guard.wrap(self._after_set_parameters))
        lost = SubscriptionEventCallbacks(message_lost=self.guard.wrap(self._on_lost))
        self.create_subscription(JointState, "joint_states", self.guard.wrap(self._on_joint_state), qos.stream(),
                                 event_callbacks=lost)
        if self.session.mode == "external":
            self.create_subscription(PoseStamped, "ground_truth/pose", self.guard.wrap(self._on_pose), qos.stream())
        self.create_subscription(DiagnosticArray, "/diagnostics", self.guard.wrap(self._on_diagnostics),
                                 qos.reliable(DIAGNOSTICS_DEPTH))
        self.estimate_pub = self.create_publisher(Float64MultiArray, "calibration/estimate",
                                                  qos.reliable(ESTIMATE_DEPTH))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos.reliable(10))
        # lockstep: how far the loop may run before this node may change it (a sim with this
        # node in its horizon_nodes holds later states); latched for a sim that starts later
        self.horizon_pub = self.create_publisher(Header, "lockstep/horizon", qos.latched(1))
        self._act(self.session.start())
        # Wall-clock timers for reporting and retries only: they decide nothing about the
        # estimate, and must go on (and report) even when /clock stops.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(v["diagnostics_period"], self.guard.wrap(self._publish_diagnostics), clock=steady)
        self.create_timer(RETRY_PERIOD, self.guard.wrap(self._on_solved), clock=steady)
        self.get_logger().info(
            f"calibrating {self.mechanism.name} in {self.session.mode} mode from "
            f"{v['robot_file'] or 'the default robot'}; solves every {v['estimate_period']} s of sim time"
            + (f", final solve at {v['final_time']} s" if v["final_time"] > 0 else "")
            + ("; with encoder eccentricity terms (36 parameters)" if self.session.eccentricity_terms else "")
            + f"; {self.session.datum_text()}")

    # -- parameters ------------------------------------------------------------------------------
    def _declare_parameters(self) -> dict:
        values = {}
        for spec in cfg.PARAMETERS:
            if spec.name == "target_nodes":
                values[spec.name] = self._declare_names(spec)
            else:
                values.update(declare(self, [spec]))
        cfg.validate(values)
        return values

    def _declare_names(self, spec) -> list[str]:
        """A list-of-names parameter (its checks are ``settings.validate``'s)."""
        try:
            self.declare_parameter(spec.name, spec.default, descriptor(spec))
        except ParameterException as exc:
            override = getattr(self, "_parameter_overrides", {}).get(spec.name)
            got = repr(override.value) if override is not None else str(exc)
            raise StartupError(spec.name, f"expected {cfg.expected(spec)}, got {got}") from None
        return list(self.get_parameter(spec.name).value)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        candidate = dict(self.values)
        for p in params:
            if p.name in cfg.SPECS:
                candidate[p.name] = list(p.value) if p.name == "target_nodes" else p.value
        try:
            cfg.validate(candidate)
        except cfg.SettingsError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name in cfg.SPECS:
                self.values[p.name] = list(p.value) if p.name == "target_nodes" else p.value
        self._update_clients()
        self._act(self.session.configure(self.values))

    # -- input -------------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            t_ns, angles = parse_joint_state(msg, self.mechanism.drive_names)
        except InputError as exc:
            self.session.refused("joint_states", exc)
            return
        self._act(self.session.joint_state(t_ns, angles))

    def _on_pose(self, msg: PoseStamped) -> None:
        try:
            t_ns, pose = parse_pose(msg, self.mechanism)
        except InputError as exc:
            self.session.refused("ground_truth/pose", exc)
            return
        self._act(self.session.pose(t_ns, pose))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        health = drive_health(msg, self.mechanism.drive_names)
        if health is None:              # another node's statuses
            return
        try:
            stamp = stamp_ns(msg.header.stamp)
        except (InputError, ValueError):
            stamp = 0
        self._act(self.session.controller_health(health, stamp))

    def _on_lost(self, info) -> None:
        self.session.lost(int(getattr(info, "total_count_change", 1)))

    # -- solves ------------------------------------------------------------------------------------
    def _on_solved(self) -> None:
        self._act(self.session.poll())

    # -- what the session decided --------------------------------------------------------------------
    def _act(self, actions: Actions) -> None:
        size = self.session.num_parameters
        for values in actions.estimates:
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label="value_then_std", size=2, stride=2 * size),
                              MultiArrayDimension(label="parameter", size=size, stride=size)]
            msg.data = [float(x) for x in values]
            self.estimate_pub.publish(msg)
        for call in actions.calls:
            self._send(call)
        for horizon in actions.horizons:
            header = Header(frame_id=self.get_name())
            set_stamp(header.stamp, horizon)
            self.horizon_pub.publish(header)
        if actions.publish_status:
            self._publish_diagnostics()

    def _target_ready(self, name: str) -> bool:
        client = self._target_clients.get(name)
        return client is not None and client.service_is_ready()

    def _update_clients(self) -> None:
        """A client per node of target_nodes; clients of nodes no longer listed go."""
        names = self.values["target_nodes"]
        for name in names:
            if name not in self._target_clients:
                self._target_clients[name] = self.create_client(SetParametersAtomically,
                                                                f"{name}/set_parameters_atomically")
        for name in [n for n in self._target_clients if n not in names]:
            self.destroy_client(self._target_clients.pop(name))

    def _send(self, call: ApplyCall) -> None:
        request = SetParametersAtomically.Request()
        request.parameters = [
            ParameterMsg(name=key, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                                         double_array_value=value))
            for key, value in call.parameters.items()]
        request.parameters.append(ParameterMsg(name="geometry_apply_time", value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=call.apply_time)))
        future = self._target_clients[call.target].call_async(request)
        future.add_done_callback(self.guard.wrap(lambda f, c=call: self._on_answer(c, f)))

    def _on_answer(self, call: ApplyCall, future) -> None:
        try:
            response = future.result()
        except Exception as exc:        # the service went away mid-call: sent again later
            self.session.call_failed(call.target, call.close_ns, str(exc))
            return
        result = response.result
        self._act(self.session.answered(call.target, call.close_ns, result.successful, result.reason))

    # -- diagnostics ----------------------------------------------------------------------------------
    def status(self):
        """The readable status (also what /diagnostics carries), a diagnostic_msgs/DiagnosticStatus."""
        st = self.session.status(internal_errors=self.guard.count, last_internal_error=self.guard.last)
        return diagnostics.status(self.get_name(), "calibration", st.level, st.message, st.values)

    def _publish_diagnostics(self) -> None:
        self.diag_pub.publish(diagnostics.array(self.get_clock().now().to_msg(), [self.status()]))

    # -- the end ----------------------------------------------------------------------------------------
    def close(self, timeout: float = FLUSH_TIMEOUT) -> bool:
        """At shutdown: the final solve with every sample unless it came already, its estimate and
        status published, and a wait of at most ``timeout`` s [wall] for their acknowledgment.

        Returns:
            True when every reliable reader acknowledged them (or there was none).
        """
        self._act(self.session.close())
        wait = Duration(seconds=max(timeout, 0.0) / 2.0)
        acked = all([pub.wait_for_all_acked(wait) for pub in (self.estimate_pub, self.diag_pub)])
        if not acked:
            self.get_logger().warning(f"the last estimate was not acknowledged within {timeout} s")
        return acked

    def destroy_node(self) -> None:
        session = getattr(self, "session", None)
        if session is not None:
            session.shutdown()
        super().destroy_node()


def main(args=None) -> int:
    """Console script ``calibration_node``: run until SIGINT or SIGTERM, then ``close`` (the final
    solve if none came yet). Exit code 0, or 2 when it cannot start (the message names the
    parameter).

    """
    return run_node(CalibrationNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["CalibrationNode", "main"]
