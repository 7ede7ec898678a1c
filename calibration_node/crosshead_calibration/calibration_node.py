"""calibration_node: online self-calibration from the redundant encoders, on sim time.

A thin shell around the ROS-free parts of this package:

- subscribes ``joint_states`` (sensor_msgs/JointState, names ``drive_1``..``drive_4``) and,
  in external mode, ``ground_truth/pose`` (geometry_msgs/PoseStamped, paired with the
  readings of the same stamp), both reliable with a deep queue so that no sample is lost;
  ``inputs`` checks every message: a malformed one is dropped, counted and warned about
  (throttled); a NaN reading means "no reading from that drive" and only skips that sample;
- ``collector.SampleCollector`` keeps distinct samples and closes a batch every
  ``estimate_period`` of sim time, counted in the stamps;
- a worker thread runs ``pipeline.CalibrationPipeline`` on the batches in the order they
  closed (no callback waits for a solve); the results are handled in that same order, so
  what is estimated, adopted and applied depends only on the stamped input, never on
  machine speed;
- publishes every estimate on ``calibration/estimate`` (std_msgs/Float64MultiArray: the 28
  parameters of DESIGN §3, then their 28 standard deviations) and a readable status on
  /diagnostics (samples, rank, condition number, observability, outliers, "insufficient
  excitation", refused input);
- an adopted estimate (converged, and its held-out error ``apply_min_improvement`` below the
  current model's) is written to ``output_file`` and, with ``apply``, set on every node of
  ``target_nodes`` with one ``set_parameters_atomically`` call each: the 7 ``geometry.*``
  arrays and ``geometry_apply_time`` = the stamp that closed the batch + ``apply_delay``, the
  sim time from which the target uses it;
- the final solve, with every sample, comes at the sample stamped ``final_time`` or later
  (further input is then ignored), or at shutdown (``close``): its estimate and status are
  published at once, and the node waits (bounded) until they are acknowledged, so a
  recorder still running gets them.

Every callback runs behind ``guard.CallbackGuard``: an unexpected exception is logged with
its traceback and counted (``internal_errors``), and the node keeps its samples and runs on.
"""
from __future__ import annotations

import collections
import concurrent.futures
import signal
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, Parameter as ParameterMsg, ParameterDescriptor,
                                ParameterType, ParameterValue, SetParametersResult)
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from builtin_interfaces.msg import Time
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from crosshead_model.errors import GeometryError
from crosshead_model.geometry import DATUM, Geometry, load_robot, save_robot

from . import settings as cfg
from .collector import Batch, SampleCollector
from .estimator import CalibrationError, CalibrationEstimator, CalibrationResult, ConvergenceMonitor, EstimatorSettings
from .guard import CallbackGuard
from .identification import parameter_names
from .inputs import InputError, parse_joint_state, parse_pose, stamp_ns, tracker_noise
from .pipeline import CalibrationPipeline, SolveOutcome

NODE_NAME = "calibration_node"
#: Reader history of joint_states and ground_truth/pose: the sim's writer keeps 2000 states.
STREAM_DEPTH = 2000
#: Writer history of calibration/estimate (estimates handled in one go stay deliverable).
ESTIMATE_DEPTH = 100
#: Longest wait at shutdown for the last estimate and status to be acknowledged [s].
FLUSH_TIMEOUT = 3.0
#: How often unreachable targets are retried and finished solves looked for [s wall].
RETRY_PERIOD = 0.2
#: The horizon of a node that will not act on the loop any more (as the sim's HORIZON_NEVER_NS).
HORIZON_NEVER_NS = (2**31 - 1) * 1_000_000_000 + 999_999_999


def _descriptor(spec) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None:
        if spec.is_integer:
            desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                                            step=0.0)]
    return desc


class CalibrationNode(Node):
    """The online self-calibration node (see the module docstring).

    Parameters: the table ``settings.PARAMETERS`` (each with its description and range);
    ``estimate_period``, ``final_time``, ``apply_delay`` and ``max_stamp_jump`` are sim time,
    counted in the stamps of ``joint_states``.

    Raises:
        CalibrationError (SettingsError): an invalid start-up parameter, named with what was
            expected and what came.
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.guard = CallbackGuard(self.get_logger().error)
        self.values = self._declare_parameters()
        v = self.values
        self.mode = v["mode"]
        try:
            self.model = load_robot(v["robot_file"] or None)
        except GeometryError as exc:
            raise cfg.SettingsError("robot_file", str(exc)) from None
        self.pose_sigma = np.array([v["external.position_sigma"]] * 2 + [v["external.angle_sigma"]])
        estimator_settings = EstimatorSettings(
            prior_sigma=v["prior_sigma"], truncation_ratio=v["truncation_ratio"],
            huber_threshold=v["huber_threshold"], reject_threshold=v["reject_threshold"],
            holdout_every=v["holdout_every"], max_samples=v["max_samples"], pose_sigma=tuple(self.pose_sigma))
        self.estimator = CalibrationEstimator(self.model.geometry, encoder_resolution=self.model.encoder_resolution,
                                              settings=estimator_settings, external=self.mode == "external")
        self.monitor = ConvergenceMonitor(
            min_samples=v["min_samples"], change_threshold=v["convergence.change_threshold"],
            holdout_tolerance=v["convergence.holdout_tolerance"], required=v["convergence.required"])
        self.collector = SampleCollector(
            estimate_period_ns=cfg.seconds_to_ns(v["estimate_period"]), min_step=v["sample.min_step"],
            external=self.mode == "external", max_stamp_jump_ns=cfg.seconds_to_ns(v["max_stamp_jump"]),
            final_time_ns=cfg.seconds_to_ns(v["final_time"]))
        self.pipeline = CalibrationPipeline(self.estimator, self.monitor, self.model.geometry.to_vector(),
                                            apply_min_improvement=v["apply_min_improvement"])

        self._counts = {"joint_states": 0, "poses": 0, "malformed_joint_states": 0, "malformed_poses": 0,
                        "lost_joint_states": 0, "solves": 0, "solve_errors": 0, "estimates_published": 0,
                        "adopted": 0, "applied": 0, "apply_refused": 0}
        self.last_malformed = ""
        self.current_parameters = self.model.geometry.to_vector()   # the model the targets run
        self.result: CalibrationResult | None = None
        self.holdout = (float("nan"), float("nan"))                  # (estimate, current model)
        self.converged = False
        self.state = "collecting"
        self.last_solve_s = float("nan")
        self.final_done = False
        self.final_time_s = float("nan")          # stamp of the sample that closed the final batch

        # Solves run in this one worker, in submission order; results are taken from the
        # front of the queue only, so they are handled in that order too.
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="calibration")
        self._jobs: collections.deque[tuple[Batch, concurrent.futures.Future]] = collections.deque()
        self._results_ready = self.create_guard_condition(self.guard.wrap(self._handle_results))

        # Per target, every adopted estimate is sent, one call at a time and in order, so the
        # targets see the same sequence however late they come up; clients are made at start
        # so that they are discovered before the first estimate is adopted.
        # per target: (parameters, apply time [s], closing stamp of the batch [ns])
        self._apply_queue: dict[str, collections.deque[tuple[np.ndarray, float, int]]] = {}
        self._apply_calls: dict[str, rclpy.task.Future] = {}
        self._apply_status: dict[str, str] = {}
        self._target_clients: dict[str, rclpy.client.Client] = {}
        self._update_targets()
        # Batches whose decision is not complete yet, by closing stamp: None while solving,
        # then the targets that have still to answer the apply call (empty: done).
        self._undecided: dict[int, set[str] | None] = {}
        self._horizon_ns: int | None = None

        self.add_on_set_parameters_callback(self.guard.wrap(self._on_set_parameters, lambda exc, params: (
            SetParametersResult(successful=False, reason=f"internal error checking the parameters: "
                                f"{type(exc).__name__}: {exc}"))))
        self.add_post_set_parameters_callback(self.guard.wrap(self._after_set_parameters))
        stream = QoSProfile(depth=STREAM_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        lost = SubscriptionEventCallbacks(message_lost=self.guard.wrap(self._on_lost))
        self.create_subscription(JointState, "joint_states", self.guard.wrap(self._on_joint_state), stream,
                                 event_callbacks=lost)
        if self.mode == "external":
            self.create_subscription(PoseStamped, "ground_truth/pose", self.guard.wrap(self._on_pose), stream)
        self.estimate_pub = self.create_publisher(Float64MultiArray, "calibration/estimate", ESTIMATE_DEPTH)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # lockstep: how far the loop may run before this node may change it (a sim with this
        # node in its horizon_nodes holds later states); latched for a sim that starts later
        self.horizon_pub = self.create_publisher(Header, "lockstep/horizon", QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._publish_horizon()
        # Wall-clock timers for reporting and retries only: they decide nothing about the
        # estimate, and must go on (and report) even when /clock stops.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(v["diagnostics_period"], self.guard.wrap(self._publish_diagnostics), clock=steady)
        self.create_timer(RETRY_PERIOD, self.guard.wrap(self._on_retry_timer), clock=steady)
        self.get_logger().info(
            f"calibrating in {self.mode} mode from {v['robot_file'] or 'the default robot'}; solves every "
            f"{v['estimate_period']} s of sim time"
            + (f", final solve at {v['final_time']} s" if v["final_time"] > 0 else "")
            + f"; datum {', '.join(f'{f}[{i + 1}]' for f, i in DATUM)} held as measured")

    @property
    def counters(self) -> dict[str, int]:
        """Every counter of the node and its collector, by name."""
        return {**self._counts, **self.collector.counters}

    # -- parameters ------------------------------------------------------------------------------
    def _declare_parameters(self) -> dict:
        for spec in cfg.PARAMETERS:
            try:
                self.declare_parameter(spec.name, spec.default, _descriptor(spec))
            except ParameterException as exc:
                override = getattr(self, "_parameter_overrides", {}).get(spec.name)
                got = repr(override.value) if override is not None else str(exc)
                raise cfg.SettingsError(spec.name, f"expected {cfg.expected(spec)}, got {got}") from None
        values = {spec.name: self.get_parameter(spec.name).value for spec in cfg.PARAMETERS}
        values["target_nodes"] = list(values["target_nodes"])
        cfg.validate(values)
        return values

    def _apply_descriptor(self, parameter, descriptor=None, check_read_only=True):
        # rclpy's own refusals (type, range, read-only) do not all name the parameter, which a
        # batch needs to say which of its entries was refused
        result = super()._apply_descriptor(parameter, descriptor, check_read_only)
        if not result.successful and parameter.name not in result.reason:
            result.reason = f"parameter '{parameter.name}': {result.reason}"
        return result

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
        v = self.values
        self.collector.filter.min_step = float(v["sample.min_step"])
        self.monitor.min_samples = int(v["min_samples"])
        self.monitor.change_threshold = float(v["convergence.change_threshold"])
        self.monitor.holdout_tolerance = float(v["convergence.holdout_tolerance"])
        self.monitor.required = int(v["convergence.required"])
        self.pipeline.apply_min_improvement = float(v["apply_min_improvement"])
        self._update_targets()
        self._publish_horizon()

    # -- input -------------------------------------------------------------------------------------
    def _malformed(self, topic: str, exc: InputError) -> None:
        self._counts["malformed_poses" if topic == "ground_truth/pose" else "malformed_joint_states"] += 1
        self.last_malformed = f"{topic} ({exc.reason}): {exc}"
        self.get_logger().warning(f"dropped {topic}: {exc}", throttle_duration_sec=5.0)

    def _on_joint_state(self, msg: JointState) -> None:
        self._counts["joint_states"] += 1
        if self.collector.finished:
            self.collector.counters["ignored_after_final"] += 1
            return
        try:
            angles = parse_joint_state(msg.name, msg.position, msg.velocity, msg.effort)
            batch = self.collector.add_state(stamp_ns(msg.header.stamp.sec, msg.header.stamp.nanosec), angles)
        except InputError as exc:
            self._malformed("joint_states", exc)
            return
        if batch is not None:
            self._submit(batch)
        else:
            self._publish_horizon()

    def _on_pose(self, msg: PoseStamped) -> None:
        self._counts["poses"] += 1
        if self.collector.finished:
            self.collector.counters["ignored_after_final"] += 1
            return
        p, o = msg.pose.position, msg.pose.orientation
        try:
            pose = parse_pose((p.x, p.y, p.z), (o.x, o.y, o.z, o.w))
            t_ns = stamp_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
            if self.values["external.add_noise"]:
                pose = pose + tracker_noise(self.values["external.noise_seed"], t_ns, self.pose_sigma)
            batch = self.collector.add_pose(t_ns, pose)
        except InputError as exc:
            self._malformed("ground_truth/pose", exc)
            return
        if batch is not None:
            self._submit(batch)

    def _on_lost(self, info) -> None:
        self._counts["lost_joint_states"] += int(getattr(info, "total_count_change", 1))

    # -- solves (worker thread) and their results (in submission order) ---------------------------
    def _submit(self, batch: Batch) -> None:
        self._undecided[batch.close_ns] = None
        self._publish_horizon()
        future = self._worker.submit(self.pipeline.process, batch)
        future.add_done_callback(self._wake)
        self._jobs.append((batch, future))
        if batch.final:
            # the end of the run: wait for every queued solve, then report the final one at once
            concurrent.futures.wait([f for _, f in self._jobs])
            self._handle_results()
            self._publish_diagnostics()

    def _wake(self, _future) -> None:
        try:
            self._results_ready.trigger()
        except Exception:               # the node is being destroyed: nothing left to wake
            pass

    def _handle_results(self) -> None:
        while self._jobs and self._jobs[0][1].done():
            batch, future = self._jobs.popleft()
            try:
                outcome = future.result()
            except Exception as exc:     # a solver failure must not take the node down
                self._counts["solve_errors"] += 1
                self.get_logger().error(f"estimation failed: {type(exc).__name__}: {exc}", throttle_duration_sec=5.0)
                outcome = None
            waiting = self._accept(outcome) if outcome is not None else set()
            if waiting:
                self._undecided[batch.close_ns] = waiting
            else:
                self._undecided.pop(batch.close_ns, None)
            self._publish_horizon()
            if batch.final:
                self.final_done = True
                self.final_time_s = batch.close_ns * 1e-9
                self.get_logger().info(f"final solve at t = {self.final_time_s:.3f} s with "
                                       f"{self.estimator.fit_count} fit samples: {self.state}")

    def _accept(self, outcome: SolveOutcome) -> set[str]:
        """Publish a solve's estimate and adopt it if it is better; returns the targets whose
        answer to the apply call is awaited."""
        result = outcome.result
        self.result, self.holdout, self.last_solve_s = result, outcome.holdout, outcome.solve_s
        self.converged, self.state = outcome.converged, outcome.state
        self._counts["solves"] += 1
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label="value_then_std", size=2, stride=56),
                          MultiArrayDimension(label="parameter", size=28, stride=28)]
        msg.data = [float(x) for x in np.concatenate([result.parameters, result.std])]
        self.estimate_pub.publish(msg)
        self._counts["estimates_published"] += 1
        return self._adopt(outcome) if outcome.adopted else set()

    def _on_retry_timer(self) -> None:
        self._handle_results()
        self._retry_apply()

    # -- applying ------------------------------------------------------------------------------------
    def _adopt(self, outcome: SolveOutcome) -> set[str]:
        result, holdout = outcome.result, outcome.holdout
        self.current_parameters = result.parameters.copy()
        self._counts["adopted"] += 1
        # correctly rounded: the nearest double to the sim time in whole nanoseconds
        apply_time = (outcome.batch.close_ns + cfg.seconds_to_ns(self.values["apply_delay"])) / 1e9
        what = (f"applying calibrated geometry from t = {apply_time:.3f} s" if self.values["apply"]
                else "adopting calibrated geometry (apply is false)")
        self.get_logger().info(
            f"{what}, batch closed at t = {outcome.batch.close_ns * 1e-9:.3f} s: held-out error "
            f"{holdout[0] * 1e6:.2f} urad vs {holdout[1] * 1e6:.2f} urad, rank {result.rank}/{result.free_count}, "
            f"{result.fit_samples} samples")
        path = self.values["output_file"]
        if path:
            try:
                self.write_calibration(Path(path).expanduser(), result, holdout)
            except OSError as exc:
                self.get_logger().error(f"cannot write output_file {path}: {exc}")
        if not self.values["apply"]:
            return set()
        self._counts["applied"] += 1
        for name in self.values["target_nodes"]:
            self._apply_queue[name].append((result.parameters.copy(), apply_time, outcome.batch.close_ns))
            self._apply_status[name] = "pending"
        # the loop waits for the targets that are there (one that is not gets it when it comes)
        waiting = {name for name in self.values["target_nodes"] if self._target_clients[name].service_is_ready()}
        self._retry_apply()
        return waiting

    def _publish_horizon(self) -> None:
        """Publish the lockstep horizon when it changed: the apply time of the earliest batch
        whose decision is not complete, else of the next batch that can close."""
        delay_ns = cfg.seconds_to_ns(self.values["apply_delay"])
        if not self.values["apply"]:
            horizon = HORIZON_NEVER_NS
        elif self._undecided:
            horizon = min(self._undecided) + delay_ns
        else:
            close = self.collector.earliest_close_ns()
            horizon = HORIZON_NEVER_NS if close is None else close + delay_ns
        if horizon == self._horizon_ns:
            return
        self._horizon_ns = horizon
        self.horizon_pub.publish(Header(stamp=Time(sec=horizon // 1_000_000_000, nanosec=horizon % 1_000_000_000),
                                        frame_id=self.get_name()))

    def _update_targets(self) -> None:
        """A client and a queue per node of target_nodes; queues of nodes no longer listed go."""
        names = self.values["target_nodes"]
        for name in names:
            if name not in self._target_clients:
                self._target_clients[name] = self.create_client(SetParametersAtomically,
                                                                f"{name}/set_parameters_atomically")
                self._apply_queue[name] = collections.deque()
        for name in [n for n in self._apply_queue if n not in names]:
            del self._apply_queue[name]
            self._apply_status.pop(name, None)

    def _retry_apply(self) -> None:
        for name, queue in self._apply_queue.items():
            if not queue or name in self._apply_calls:
                continue
            if not self._target_clients[name].service_is_ready():
                self._apply_status[name] = "waiting for the node"
                continue
            params, apply_time, _ = queue[0]
            geometry = Geometry.from_vector(params, elbow=self.model.geometry.elbow)
            request = SetParametersAtomically.Request()
            request.parameters = [
                ParameterMsg(name=key, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                                             double_array_value=value))
                for key, value in geometry.to_parameters().items()]
            request.parameters.append(ParameterMsg(name="geometry_apply_time", value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE, double_value=apply_time)))
            future = self._target_clients[name].call_async(request)
            self._apply_calls[name] = future
            future.add_done_callback(self.guard.wrap(lambda f, n=name: self._on_apply_done(n, f)))

    def _on_apply_done(self, name: str, future) -> None:
        self._apply_calls.pop(name, None)
        queue = self._apply_queue.get(name)
        if not queue:                   # no longer a target
            return
        try:
            response = future.result()
        except Exception as exc:        # the service went away mid-call: sent again later
            self._apply_status[name] = f"call failed: {exc}"
            return
        _, apply_time, close_ns = queue.popleft()
        waiting = self._undecided.get(close_ns)
        if waiting:
            waiting.discard(name)
            if not waiting:
                del self._undecided[close_ns]
                self._publish_horizon()
        if response.result.successful:
            self._apply_status[name] = f"applied (from t = {apply_time:.3f} s)"
        else:
            self._counts["apply_refused"] += 1
            self._apply_status[name] = f"refused: {response.result.reason}"
            self.get_logger().warning(f"{name} refused the calibrated geometry: {response.result.reason}")
        self._retry_apply()             # the next one in order, if any

    def write_calibration(self, path: Path, result: CalibrationResult, holdout: tuple[float, float]) -> None:
        """Write the calibrated robot YAML (load_robot reads it; the extra section documents it)."""
        model = self.model.with_geometry(result.geometry(self.model.geometry.elbow))
        names = parameter_names()
        extra = {"calibration": {
            "written": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "mode": self.mode,
            "datum": {f"{f}[{i + 1}]": float(getattr(self.model.geometry, f)[i]) for f, i in DATUM},
            "parameter_order": names,
            "std": [float(v) for v in result.std],
            "covariance": [[float(v) for v in row] for row in result.covariance],
            "samples": {"fit": int(result.fit_samples), "held_out": int(result.holdout_samples),
                        "outliers": int(result.outliers)},
            "rank": int(result.rank), "free_parameters": int(result.free_count),
            "condition_number": float(result.condition_number),
            "observability_O1": float(result.observability),
            "residual_scale": float(result.residual_scale),
            "held_out_error_rad": {"calibrated": float(holdout[0]), "previous": float(holdout[1])},
        }}
        save_robot(model, path, extra=extra)

    # -- diagnostics ----------------------------------------------------------------------------------
    def status(self) -> DiagnosticStatus:
        """The readable status (also what /diagnostics carries)."""
        r = self.result
        counters = self.counters
        fit = self.estimator.fit_count if r is None else r.fit_samples
        level = DiagnosticStatus.OK
        if r is None:
            message = f"collecting: {counters['kept']} samples kept"
        elif not r.sufficient_excitation:
            level = DiagnosticStatus.WARN
            message = r.message
        elif self.state == "converged":
            message = f"converged ({r.rank}/{r.free_count} identified, {fit} samples)"
        else:
            message = f"estimating: {r.rank}/{r.free_count} identified, {fit} samples, not yet stable"
        if self.final_done:
            message = f"final estimate at t = {self.final_time_s:.3f} s: {message}"
        # What happened to the last adopted estimate stays visible while estimation goes on.
        if self._apply_status:
            message += "; last estimate adopted: " + ", ".join(f"{k} {v}" for k, v in self._apply_status.items())
        elif counters["adopted"]:
            message += "; last estimate adopted (apply is false)"
        if counters["apply_refused"] or self.guard.count:
            level = DiagnosticStatus.WARN
        last = self.collector.last_sample_ns
        values = {
            "state": self.state, "status": message, "final": self.final_done,
            "sim_time": "" if last is None else f"{last * 1e-9:.6f}",
            "samples_fit": fit,
            "samples_held_out": self.estimator.holdout_count if r is None else r.holdout_samples,
            "samples_kept": counters["kept"], "duplicates_skipped": counters["duplicates_skipped"],
            "missing_readings": counters["missing_readings"], "repeated_stamps": counters["repeated_stamps"],
            "joint_states_received": counters["joint_states"],
            "malformed_joint_states": counters["malformed_joint_states"],
            "malformed_poses": counters["malformed_poses"], "last_malformed": self.last_malformed,
            "lost_joint_states": counters["lost_joint_states"],
            "unmatched_dropped": counters["unmatched_dropped"],
            "ignored_after_final": counters["ignored_after_final"],
            "rejected_samples": self.estimator.rejected_input,
            "rank": "" if r is None else f"{r.rank}/{r.free_count}",
            "condition_number": "" if r is None else f"{r.condition_number:.4g}",
            "observability_O1": "" if r is None else f"{r.observability:.4g}",
            "min_singular_value": "" if r is None else f"{r.min_singular_value:.4g}",
            "residual_scale": "" if r is None else f"{r.residual_scale:.3f}",
            "outliers": "" if r is None else r.outliers,
            "held_out_error_urad": f"{self.holdout[0] * 1e6:.3f}",
            "held_out_error_current_model_urad": f"{self.holdout[1] * 1e6:.3f}",
            "last_change_std": f"{self.monitor.last_change:.3f}",
            "converged": self.converged, "solves": counters["solves"], "solves_queued": len(self._jobs),
            "estimates_published": counters["estimates_published"], "adopted": counters["adopted"],
            "applied": counters["applied"], "apply_refused": counters["apply_refused"],
            "solve_s": f"{self.last_solve_s:.3f}", "solve_errors": counters["solve_errors"],
            "internal_errors": self.guard.count, "last_internal_error": self.guard.last,
        }
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: calibration", message=message,
                                  hardware_id="crosshead")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        return status

    def _publish_diagnostics(self) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.status()]
        self.diag_pub.publish(msg)

    # -- the end ----------------------------------------------------------------------------------------
    def close(self, timeout: float = FLUSH_TIMEOUT) -> bool:
        """At shutdown: the final solve with every sample unless it came already, its estimate and
        status published, and a wait of at most ``timeout`` s [wall] for their acknowledgment.

        Returns:
            True when every reliable reader acknowledged them (or there was none).
        """
        batch = self.collector.close()
        if batch is not None:
            self._submit(batch)
        else:
            self._publish_diagnostics()
        wait = Duration(seconds=max(timeout, 0.0) / 2.0)
        acked = [pub.wait_for_all_acked(wait) for pub in (self.estimate_pub, self.diag_pub)]
        return all(acked)

    def destroy_node(self) -> None:
        self._worker.shutdown(wait=True, cancel_futures=True)
        super().destroy_node()


def main(args=None) -> None:
    """Console script ``calibration_node``: run until SIGINT or SIGTERM, then ``close`` (the final
    solve if none came yet) and exit 0; exit 2 when a start-up parameter is invalid.

    rclpy's own signal handlers are not installed: they would shut the context down before
    the final estimate could be published.
    """
    stop: list[int] = []

    def on_signal(signum, frame):
        stop.append(signum)

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = executor = None
    code = 0
    try:
        node = CalibrationNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop:
            executor.spin_once(timeout_sec=0.1)
        if not node.close():
            node.get_logger().warning(f"the last estimate was not acknowledged within {FLUSH_TIMEOUT} s")
    except CalibrationError as exc:
        print(f"calibration_node: cannot start: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    main()


__all__ = ["CalibrationNode", "main"]
