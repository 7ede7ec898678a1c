"""calibration_node: online self-calibration from the redundant encoders (issue 7).

A thin shell around :mod:`crosshead_calibration.estimator`:

- subscribes ``joint_states`` (sensor_msgs/JointState, names ``drive_1``..``drive_4``;
  malformed messages are dropped, counted and warned about, throttled) and, in external
  mode, ``ground_truth/pose`` (geometry_msgs/PoseStamped, matched to the encoders by stamp);
- keeps a sample when some drive moved at least ``sample.min_step`` since the last kept one
  (repeated readings at rest carry no new information);
- every ``estimate_period`` hands the new samples to a worker thread that adds them and
  re-estimates warm-started from the last estimate, so no callback ever waits for a solve;
- publishes ``calibration/estimate`` (std_msgs/Float64MultiArray: the 28 parameters of
  DESIGN §3, then their 28 standard deviations) and a readable status on /diagnostics
  (samples, rank, condition number, observability, outliers, "insufficient excitation");
- when the estimate has converged (``ConvergenceMonitor``) and its held-out error is lower
  than the current model's by ``apply_min_improvement``, sets the 7 ``geometry.*``
  parameters of every node in ``target_nodes`` with one
  ``set_parameters_atomically`` call each and writes ``output_file`` (a robot YAML with a
  ``calibration`` section: datum, covariance, samples), which ``load_robot`` reads back.
"""
from __future__ import annotations

import concurrent.futures
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import rclpy
import rclpy.executors
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, Parameter as ParameterMsg, ParameterDescriptor,
                                ParameterType, ParameterValue, SetParametersResult)
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from crosshead_model.errors import GeometryError
from crosshead_model.geometry import DATUM, DRIVE_NAMES, Geometry, load_robot, save_robot

from .estimator import CalibrationError, CalibrationEstimator, CalibrationResult, ConvergenceMonitor, EstimatorSettings
from .identification import parameter_names
from .sampling import DistinctSampleFilter

NODE_NAME = "calibration_node"
MODES = ("self", "external")
_DOUBLE, _INT, _STRING, _BOOL = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER,
                                 ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_BOOL)
_STRING_ARRAY = ParameterType.PARAMETER_STRING_ARRAY


def _descriptor(description: str, kind: int, *, read_only: bool = False, float_range=None,
                integer_range=None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, type=kind, read_only=read_only)
    if float_range is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(float_range[0]),
                                                     to_value=float(float_range[1]), step=0.0)]
    if integer_range is not None:
        d.integer_range = [IntegerRange(from_value=int(integer_range[0]), to_value=int(integer_range[1]), step=0)]
    return d


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def parse_joint_state(msg: JointState) -> np.ndarray:
    """The four encoder readings of a JointState in drive order, (4,) [rad].

    Raises:
        ValueError: names are not drive_1..drive_4 (any order), positions do not match them,
            or a position is not finite. The message names what was expected and what came.
    """
    names = list(msg.name)
    if sorted(names) != sorted(DRIVE_NAMES) or len(names) != len(DRIVE_NAMES):
        raise ValueError(f"joint_states names must be {', '.join(DRIVE_NAMES)}, got {names}")
    if len(msg.position) != len(names):
        raise ValueError(f"joint_states must have {len(names)} positions, got {len(msg.position)}")
    pos = np.asarray(msg.position, dtype=float)
    angles = pos[[names.index(n) for n in DRIVE_NAMES]]
    if not np.all(np.isfinite(angles)):
        raise ValueError(f"joint_states positions must be finite, got {angles.tolist()}")
    return angles


def parse_pose(msg: PoseStamped) -> np.ndarray:
    """Planar pose (x, y, psi) of a PoseStamped (rotation about z), (3,)."""
    p, o = msg.pose.position, msg.pose.orientation
    vals = np.array([p.x, p.y, o.z, o.w], dtype=float)
    if not np.all(np.isfinite(vals)) or (o.z == 0.0 and o.w == 0.0):
        raise ValueError(f"ground_truth/pose must be finite with a valid orientation, got {vals.tolist()}")
    return np.array([p.x, p.y, 2.0 * np.arctan2(o.z, o.w)])


class CalibrationNode(Node):
    """The online self-calibration node (see the module docstring).

    Parameters:
        robot_file (string, read-only): robot YAML of the model the suite runs with ('' =
            default robot); start point, datum values and prior mean.
        mode (string, read-only): 'self' (encoders only) or 'external' (with measured poses).
        external.position_sigma, external.angle_sigma (double) [m], [rad]: std of the
            external pose measurement.
        external.add_noise (bool, read-only): add that noise to ground_truth/pose (the
            simulation's stand-in for a laser tracker).
        sample.min_step (double) [rad]: least drive motion between kept samples.
        estimate_period (double, read-only) [s]: re-estimation period (wall clock).
        min_samples (int): fit samples needed before convergence can be declared.
        max_samples (int, read-only): raw samples kept; older ones are folded.
        holdout_every (int, read-only): every n-th kept sample is held out.
        prior_sigma, truncation_ratio, huber_threshold, reject_threshold (double,
            read-only): estimator settings (EstimatorSettings).
        convergence.change_threshold (double) [std], convergence.holdout_tolerance
            (double) [relative], convergence.required (int): ConvergenceMonitor.
        apply (bool), target_nodes (string[]), apply_min_improvement
            (double): where and when to apply a converged estimate.
        output_file (string): calibrated robot YAML to write ('' = none).
        diagnostics_period (double, read-only) [s] (wall clock, like estimate_period).
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.declare_parameter("robot_file", "", _descriptor(
            "robot YAML the suite runs with ('' = default robot): start point and datum", _STRING, read_only=True))
        self.declare_parameter("mode", "self", _descriptor(
            "'self': encoders only; 'external': encoders plus measured poses from ground_truth/pose",
            _STRING, read_only=True))
        self.declare_parameter("external.position_sigma", 1e-5, _descriptor(
            "std of the external position measurement [m]", _DOUBLE, read_only=True, float_range=(1e-9, 1e-2)))
        self.declare_parameter("external.angle_sigma", 1e-4, _descriptor(
            "std of the external angle measurement [rad]", _DOUBLE, read_only=True, float_range=(1e-9, 1e-1)))
        self.declare_parameter("external.add_noise", False, _descriptor(
            "add that noise to ground_truth/pose (simulated tracker)", _BOOL, read_only=True))
        self.declare_parameter("sample.min_step", 5e-4, _descriptor(
            "least drive motion between kept samples [rad]; repeated readings carry no information",
            _DOUBLE, float_range=(0.0, 0.1)))
        self.declare_parameter("estimate_period", 2.0, _descriptor(
            "re-estimation period [s] (wall clock)", _DOUBLE, read_only=True, float_range=(0.01, 3600.0)))
        self.declare_parameter("min_samples", 1000, _descriptor(
            "fit samples needed before convergence can be declared", _INT, integer_range=(50, 10_000_000)))
        self.declare_parameter("max_samples", 20000, _descriptor(
            "raw samples kept for re-linearisation; older ones are folded into accumulated information",
            _INT, read_only=True, integer_range=(100, 10_000_000)))
        self.declare_parameter("holdout_every", 5, _descriptor(
            "every n-th kept sample is held out for validation", _INT, read_only=True, integer_range=(2, 1000)))
        self.declare_parameter("prior_sigma", 3e-4, _descriptor(
            "manufacturing tolerance of every parameter [m] (offsets as arc lengths)", _DOUBLE,
            read_only=True, float_range=(1e-7, 1e-1)))
        self.declare_parameter("truncation_ratio", 1.0, _descriptor(
            "a direction is identified when its std is below this times prior_sigma", _DOUBLE,
            read_only=True, float_range=(1e-3, 1e3)))
        self.declare_parameter("huber_threshold", 2.5, _descriptor(
            "Huber corner [robust scales]", _DOUBLE, read_only=True, float_range=(0.5, 100.0)))
        self.declare_parameter("reject_threshold", 8.0, _descriptor(
            "samples beyond this many robust scales are outliers [robust scales]", _DOUBLE,
            read_only=True, float_range=(1.0, 1000.0)))
        self.declare_parameter("convergence.change_threshold", 0.5, _descriptor(
            "RMS parameter change between solves below which the estimate is stable [std]", _DOUBLE,
            float_range=(1e-4, 100.0)))
        self.declare_parameter("convergence.holdout_tolerance", 0.05, _descriptor(
            "relative change of the held-out error below which it is stable", _DOUBLE, float_range=(1e-6, 10.0)))
        self.declare_parameter("convergence.required", 2, _descriptor(
            "consecutive stable solves needed", _INT, integer_range=(1, 1000)))
        self.declare_parameter("apply", True, _descriptor(
            "apply a converged, better estimate to the target nodes", _BOOL))
        self.declare_parameter("target_nodes", ["controller_node", "planner_node"], _descriptor(
            "nodes whose geometry.* parameters are set (one atomic call each; names relative to this "
            "node's namespace)", _STRING_ARRAY))
        self.declare_parameter("apply_min_improvement", 0.05, _descriptor(
            "held-out error must be this fraction below the current model's to apply", _DOUBLE,
            float_range=(0.0, 1.0)))
        self.declare_parameter("output_file", "", _descriptor(
            "calibrated robot YAML written when a converged, better estimate is adopted ('' = none)", _STRING))
        self.declare_parameter("diagnostics_period", 1.0, _descriptor(
            "period of the /diagnostics status [s]", _DOUBLE, read_only=True, float_range=(0.05, 60.0)))

        gp = self.get_parameter
        self.mode = gp("mode").value
        if self.mode not in MODES:
            raise CalibrationError(f"parameter mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        robot_file = gp("robot_file").value
        try:
            self.model = load_robot(robot_file or None)
        except GeometryError as exc:
            raise CalibrationError(f"parameter robot_file: {exc}") from None
        self.pose_sigma = np.array([gp("external.position_sigma").value] * 2 + [gp("external.angle_sigma").value])
        self._add_noise = bool(gp("external.add_noise").value)
        settings = EstimatorSettings(
            prior_sigma=gp("prior_sigma").value, truncation_ratio=gp("truncation_ratio").value,
            huber_threshold=gp("huber_threshold").value, reject_threshold=gp("reject_threshold").value,
            holdout_every=gp("holdout_every").value, max_samples=gp("max_samples").value,
            pose_sigma=tuple(self.pose_sigma))
        self.estimator = CalibrationEstimator(self.model.geometry, encoder_resolution=self.model.encoder_resolution,
                                              settings=settings, external=self.mode == "external")
        self.monitor = ConvergenceMonitor(
            min_samples=gp("min_samples").value, change_threshold=gp("convergence.change_threshold").value,
            holdout_tolerance=gp("convergence.holdout_tolerance").value, required=gp("convergence.required").value)
        self._filter = DistinctSampleFilter(gp("sample.min_step").value)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # State shared with the worker: only the pending lists (under the lock) cross threads.
        self._lock = threading.Lock()
        self._pending_angles: list[np.ndarray] = []
        self._pending_poses: list[np.ndarray] = []
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="calibration")
        self._job: concurrent.futures.Future | None = None
        self._idle_solves = 0
        self._rng = np.random.default_rng()
        self._unmatched_states: dict[int, np.ndarray] = {}
        self._unmatched_poses: dict[int, np.ndarray] = {}
        self.counters = {"joint_states": 0, "malformed_joint_states": 0, "malformed_poses": 0,
                         "duplicates_skipped": 0, "kept": 0, "unmatched_dropped": 0, "solve_errors": 0,
                         "adopted": 0, "applied": 0, "apply_refused": 0}
        self.current_parameters = self.model.geometry.to_vector()   # the model the targets run
        self.result: CalibrationResult | None = None
        self.holdout = (float("nan"), float("nan"))                  # (estimate, current model)
        self.converged = False
        self.state = "collecting"
        self.last_solve_s = float("nan")
        self._apply_calls: dict[str, rclpy.task.Future] = {}
        self._apply_status: dict[str, str] = {}
        self._target_clients: dict[str, rclpy.client.Client] = {}
        self._pending_apply: dict[str, np.ndarray] = {}

        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.create_subscription(JointState, "joint_states", self._on_joint_state, qos)
        if self.mode == "external":
            self.create_subscription(PoseStamped, "ground_truth/pose", self._on_pose, qos)
        self.estimate_pub = self.create_publisher(Float64MultiArray, "calibration/estimate", 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Wall-clock timers: estimation paces the CPU, not the simulation, and must go on
        # (and report) even when /clock stops.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(gp("estimate_period").value, self._on_estimate_timer, clock=steady)
        self.create_timer(gp("diagnostics_period").value, self._publish_diagnostics, clock=steady)
        self.get_logger().info(f"calibrating in {self.mode} mode from {robot_file or 'the default robot'}; "
                               f"datum {', '.join(f'{f}[{i + 1}]' for f, i in DATUM)} held as measured")

    # -- parameters ------------------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        for p in params:
            if p.name == "target_nodes":
                bad = [n for n in p.value if not n or "//" in n or n.endswith("/")]
                if bad:
                    return SetParametersResult(successful=False,
                                               reason=f"target_nodes: invalid node name {bad[0]!r}")
            if p.name == "output_file" and p.value:
                parent = Path(p.value).expanduser().parent
                if not parent.is_dir():
                    return SetParametersResult(successful=False,
                                               reason=f"output_file: folder {parent} does not exist")
        for p in params:
            if p.name == "sample.min_step":
                self._filter.min_step = float(p.value)
            elif p.name == "min_samples":
                self.monitor.min_samples = int(p.value)
            elif p.name == "convergence.change_threshold":
                self.monitor.change_threshold = float(p.value)
            elif p.name == "convergence.holdout_tolerance":
                self.monitor.holdout_tolerance = float(p.value)
            elif p.name == "convergence.required":
                self.monitor.required = int(p.value)
        return SetParametersResult(successful=True)

    # -- input -------------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        self.counters["joint_states"] += 1
        try:
            angles = parse_joint_state(msg)
        except ValueError as exc:
            self.counters["malformed_joint_states"] += 1
            self.get_logger().warning(f"dropped joint_states: {exc}", throttle_duration_sec=5.0)
            return
        if self.mode == "external":
            key = _stamp_ns(msg.header.stamp)
            pose = self._unmatched_poses.pop(key, None)
            if pose is None:
                self._remember(self._unmatched_states, key, angles)
                return
            self._take(angles, pose)
        else:
            self._take(angles, None)

    def _on_pose(self, msg: PoseStamped) -> None:
        try:
            pose = parse_pose(msg)
        except ValueError as exc:
            self.counters["malformed_poses"] += 1
            self.get_logger().warning(f"dropped ground_truth/pose: {exc}", throttle_duration_sec=5.0)
            return
        if self._add_noise:
            pose = pose + self._rng.normal(size=3) * self.pose_sigma
        key = _stamp_ns(msg.header.stamp)
        angles = self._unmatched_states.pop(key, None)
        if angles is None:
            self._remember(self._unmatched_poses, key, pose)
            return
        self._take(angles, pose)

    def _remember(self, table: dict, key: int, value: np.ndarray) -> None:
        table[key] = value
        if len(table) > 500:            # the partner never came: forget the oldest
            del table[min(table)]
            self.counters["unmatched_dropped"] += 1

    def _take(self, angles: np.ndarray, pose: np.ndarray | None) -> None:
        if not self._filter.accept(angles):
            self.counters["duplicates_skipped"] += 1
            return
        self.counters["kept"] += 1
        with self._lock:
            self._pending_angles.append(angles)
            if pose is not None:
                self._pending_poses.append(pose)

    # -- estimation (worker thread) -------------------------------------------------------------
    def _solve(self, angles: np.ndarray, poses: np.ndarray | None):
        start = time.perf_counter()
        if len(angles):
            self.estimator.add_samples(angles, poses)
        result = self.estimator.solve()
        holdout = tuple(self.estimator.holdout_error(result.parameters, self.current_parameters))
        return result, holdout, time.perf_counter() - start

    def _on_estimate_timer(self) -> None:
        if self._job is not None:
            if not self._job.done():
                return                   # still solving: never wait for it here
            job, self._job = self._job, None
            try:
                result, holdout, elapsed = job.result()
            except Exception as exc:     # a solver failure must not take the node down
                self.counters["solve_errors"] += 1
                self.get_logger().error(f"estimation failed: {type(exc).__name__}: {exc}",
                                        throttle_duration_sec=5.0)
            else:
                self._accept_result(result, holdout, elapsed)
        self._retry_apply()
        with self._lock:
            angles = np.array(self._pending_angles).reshape(-1, 4)
            poses = np.array(self._pending_poses).reshape(-1, 3) if self.mode == "external" else None
            self._pending_angles, self._pending_poses = [], []
        if len(angles) == 0:
            # Nothing new: re-solving the same samples only helps the convergence check
            # settle (a few times at most), then the worker rests until data comes.
            if (self.estimator.fit_count == 0 or self.converged
                    or self._idle_solves > self.monitor.required):
                return
            self._idle_solves += 1
        else:
            self._idle_solves = 0
        self._job = self._worker.submit(self._solve, angles, poses)

    def _accept_result(self, result: CalibrationResult, holdout: tuple[float, float], elapsed: float) -> None:
        self.result, self.holdout, self.last_solve_s = result, holdout, elapsed
        self.converged = self.monitor.update(result, holdout[0])
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label="value_then_std", size=2, stride=56),
                          MultiArrayDimension(label="parameter", size=28, stride=28)]
        msg.data = [float(v) for v in np.concatenate([result.parameters, result.std])]
        self.estimate_pub.publish(msg)
        if not result.sufficient_excitation:
            self.state = "insufficient excitation"
        elif not self.converged:
            self.state = "estimating"
        else:
            self.state = "converged"
            better = (np.isfinite(holdout[0]) and np.isfinite(holdout[1])
                      and holdout[0] < (1.0 - self.get_parameter("apply_min_improvement").value) * holdout[1])
            if better:
                self._apply(result, holdout)

    # -- applying ------------------------------------------------------------------------------------
    def _apply(self, result: CalibrationResult, holdout: tuple[float, float]) -> None:
        self.current_parameters = result.parameters.copy()
        self.counters["adopted"] += 1
        self.get_logger().info(
            f"applying calibrated geometry: held-out error {holdout[0] * 1e6:.2f} urad vs "
            f"{holdout[1] * 1e6:.2f} urad, rank {result.rank}/{result.free_count}, {result.fit_samples} samples")
        path = self.get_parameter("output_file").value
        if path:
            try:
                self.write_calibration(Path(path).expanduser(), result, holdout)
            except OSError as exc:
                self.get_logger().error(f"cannot write output_file {path}: {exc}")
        if self.get_parameter("apply").value:
            self.counters["applied"] += 1
            for name in self.get_parameter("target_nodes").value:
                self._pending_apply[name] = result.parameters.copy()
                self._apply_status[name] = "pending"
            self._retry_apply()

    def _retry_apply(self) -> None:
        for name, params in list(self._pending_apply.items()):
            if name in self._apply_calls:
                continue
            client = self._target_clients.get(name)
            if client is None:
                client = self.create_client(SetParametersAtomically, f"{name}/set_parameters_atomically")
                self._target_clients[name] = client
            if not client.service_is_ready():
                self._apply_status[name] = "waiting for the node"
                continue
            request = SetParametersAtomically.Request()
            geometry = Geometry.from_vector(params, elbow=self.model.geometry.elbow)
            request.parameters = [
                ParameterMsg(name=key, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                                             double_array_value=value))
                for key, value in geometry.to_parameters().items()]
            future = client.call_async(request)
            self._apply_calls[name] = future
            future.add_done_callback(lambda f, n=name: self._on_apply_done(n, f))

    def _on_apply_done(self, name: str, future) -> None:
        self._apply_calls.pop(name, None)
        try:
            response = future.result()
        except Exception as exc:        # the service went away mid-call
            self._apply_status[name] = f"call failed: {exc}"
            return
        self._pending_apply.pop(name, None)
        if response.result.successful:
            self._apply_status[name] = "applied"
        else:
            self.counters["apply_refused"] += 1
            self._apply_status[name] = f"refused: {response.result.reason}"
            self.get_logger().warning(f"{name} refused the calibrated geometry: {response.result.reason}")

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
        fit = self.estimator.fit_count if r is None else r.fit_samples
        level = DiagnosticStatus.OK
        if r is None:
            message = f"collecting: {self.counters['kept']} samples kept"
        elif not r.sufficient_excitation:
            level = DiagnosticStatus.WARN
            message = r.message
        elif self.state == "converged":
            message = f"converged ({r.rank}/{r.free_count} identified, {fit} samples)"
        else:
            message = f"estimating: {r.rank}/{r.free_count} identified, {fit} samples, not yet stable"
        # What happened to the last adopted estimate stays visible while estimation goes on.
        if self._apply_status:
            message += "; last estimate adopted: " + ", ".join(f"{k} {v}" for k, v in self._apply_status.items())
        elif self.counters["adopted"]:
            message += "; last estimate adopted (apply is false)"
        if self.counters["apply_refused"]:
            level = DiagnosticStatus.WARN
        values = {
            "state": self.state, "status": message, "samples_fit": fit,
            "samples_held_out": self.estimator.holdout_count if r is None else r.holdout_samples,
            "samples_kept": self.counters["kept"], "duplicates_skipped": self.counters["duplicates_skipped"],
            "joint_states_received": self.counters["joint_states"],
            "malformed_joint_states": self.counters["malformed_joint_states"],
            "malformed_poses": self.counters["malformed_poses"],
            "unmatched_dropped": self.counters["unmatched_dropped"],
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
            "converged": self.converged, "adopted": self.counters["adopted"],
            "applied": self.counters["applied"], "apply_refused": self.counters["apply_refused"],
            "solve_s": f"{self.last_solve_s:.3f}", "solve_errors": self.counters["solve_errors"],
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

    def destroy_node(self) -> None:
        self._worker.shutdown(wait=True, cancel_futures=True)
        super().destroy_node()


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = CalibrationNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    except CalibrationError as exc:
        print(f"calibration_node: {exc}")
        raise SystemExit(2) from None
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()


__all__ = ["CalibrationNode", "main", "parse_joint_state", "parse_pose"]
