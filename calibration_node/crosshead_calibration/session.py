"""What the calibration node decides, on sim time, without ROS.

A :class:`CalibrationSession` takes the node's input as plain values (stamps in integer
nanoseconds, readings as arrays, "target X answered the call for the batch closing at t")
and returns what the node must do as an :class:`Actions` (estimates to publish, calls to
send, lockstep horizons to publish, whether to publish the status now). It owns:

- the stamp matching and batching (``collector.SampleCollector``);
- the solves, one job per batch in the order the batches closed, run by a ``SolveRunner``
  (one worker thread in the node, :class:`InlineRunner` for tests and benchmarks), in this
  process or, with ``solver_process``, in a child (``solver_process.PipelineProcess``); their
  results are handled strictly in submission order, so what is estimated, adopted and
  applied depends on the stamped input alone (``pipeline.CalibrationPipeline``);
- the apply queues: per target, every adopted estimate in order, one call at a time, with
  ``geometry_apply_time`` = the batch's closing stamp + ``apply_delay``;
- the lockstep horizon: the apply time of the earliest batch whose decision is not
  complete (being solved, or adopted and awaiting the answers of the targets that were
  there), else of the next batch that can close; ``HORIZON_NEVER_NS`` after the final
  solve and with ``apply`` false. A sim that holds every state stamped at or after the
  horizon therefore never runs past an apply time before the targets have the geometry;
- the final solve (at ``final_time`` or on ``close``) and the calibrated robot YAML;
- the robot's mechanism: its sizes and names, and the mode in force (a robot without a
  redundant drive is calibrated in external mode, ``settings.effective_mode``). The
  Crosshead is estimated by ``CalibrationEstimator`` (self or external), any other
  mechanism by ``MechanismEstimator`` (external);
- the controller's faults (``controller_health``, its per-drive statuses): an encoder the
  controller leaves out has read wrong since about when it was detected, so no sample
  stamped from ``FAULT_LOOKBACK`` before its ``time_detected`` on is used
  (``SampleCollector.stop_from``). Every sample holds all the encoders' readings, and with
  one left out a 3-DOF platform on 4 encoders has no redundant encoder: self-calibration
  learns nothing more, so collection stops there for the rest of the session; the
  estimates from the samples before go on as they would (solves, adoption, the final solve
  and the YAML). A drive fault (the drive commanded zero) leaves its encoder good: counted
  and reported, the calibration goes on;
- the encoder eccentricity terms (``eccentricity_terms``, the Crosshead only): the estimate
  is then the 36-vector (:attr:`CalibrationSession.parameter_names`), published whole; the
  targets get its 28 geometry parameters, and the YAML the terms in a section of their own.

Threads: only ``submit`` of the runner and the ``on_solved`` callback run in the worker;
every method of the session is called from one thread (the node's executor).
"""
from __future__ import annotations

import collections
import concurrent.futures
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from crosshead_model.geometry import save_robot
from crosshead_model.mechanism import mechanism_of
from crosshead_ros.conversions import seconds_to_ns
from crosshead_ros.drive_health import DriveHealth
from crosshead_ros.errors import InputError
from crosshead_ros.throttle import Throttle

from . import settings as cfg
from .collector import Batch, SampleCollector
from .estimator import (
    CalibrationEstimator,
    CalibrationResult,
    ConvergenceMonitor,
    EstimatorSettings,
    MechanismEstimator,
)
from .identification import NUM_PARAMETERS
from .identification import parameter_names as crosshead_parameter_names
from .inputs import tracker_noise
from .mechanism_identification import parameter_names
from .pipeline import CalibrationPipeline, SolveOutcome
from .solver_process import PipelineProcess

#: The horizon of a node that will not act on the loop any more (as the sim's HORIZON_NEVER_NS):
#: the largest builtin_interfaces/Time [ns].
HORIZON_NEVER_NS = (2**31 - 1) * 1_000_000_000 + 999_999_999
#: Least wall time between two warnings of one kind [s].
WARN_PERIOD = 5.0
#: How long before an encoder fault's detection its readings may already be wrong [s]. The
#: controller's monitor names the encoder at most 0.1 s after the loop-closure residual
#: first exceeds its bound (else it stops the robot as unisolable), and a reading missing
#: that long is declared a dropout after 0.05 s; before the residual's onset the reading's
#: error is below the bound (5 encoder counts), which the Huber loss takes as noise.
FAULT_LOOKBACK = 0.1

COUNTERS = ("joint_states", "poses", "malformed_joint_states", "malformed_poses", "lost_joint_states", "solves",
            "solve_errors", "estimates_published", "adopted", "applied", "apply_refused")


class SolveRunner(Protocol):
    """Runs the solves: ``concurrent.futures.ThreadPoolExecutor(max_workers=1)`` satisfies it."""

    def submit(self, fn: Callable, /, *args: Any) -> concurrent.futures.Future: ...

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None: ...


class InlineRunner:
    """A SolveRunner that solves at once in the calling thread (tests, benchmarks)."""

    def submit(self, fn: Callable, /, *args: Any) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(fn(*args))
        except Exception as exc:         # delivered as the solve's failure, as a worker would
            future.set_exception(exc)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        pass


@dataclass(frozen=True)
class ApplyCall:
    """One ``set_parameters_atomically`` call to send.

    Attributes:
        target: node name (relative to the calibration node's namespace).
        close_ns: closing stamp of the batch whose estimate it carries [ns]; ``answered``
            takes it back.
        apply_time: ``geometry_apply_time`` [s sim time], the nearest double to
            close_ns + apply_delay in whole nanoseconds.
        parameters: the mechanism's ``geometry.*`` arrays (the Crosshead's seven), name ->
            one value per drive (``Mechanism.geometry_parameters``).
    """

    target: str
    close_ns: int
    apply_time: float
    parameters: dict[str, list[float]]


@dataclass
class Actions:
    """What the node must do after a call into the session, in this order.

    Attributes:
        estimates: (2 P,) arrays to publish on calibration/estimate: the P parameters (the
            Crosshead's 28, or 36 with the eccentricity terms; the Delta's 18), then their P
            standard deviations.
        calls: apply calls to send now.
        horizons: lockstep horizons to publish [ns], in order (each differs from the last).
        publish_status: publish the status now (after the final solve).
        solved: the outcomes of the solves handled, in submission order (None for a solve
            that failed).
    """

    estimates: list[np.ndarray] = field(default_factory=list)
    calls: list[ApplyCall] = field(default_factory=list)
    horizons: list[int] = field(default_factory=list)
    publish_status: bool = False
    solved: list[SolveOutcome | None] = field(default_factory=list)

    def __iadd__(self, other: Actions) -> Actions:
        self.estimates += other.estimates
        self.calls += other.calls
        self.horizons += other.horizons
        self.publish_status |= other.publish_status
        self.solved += other.solved
        return self


@dataclass(frozen=True)
class SessionStatus:
    """The readable status: level "ok" or "warn", a message, and key -> value (text)."""

    level: str
    message: str
    values: dict[str, str]


@dataclass
class _Queued:
    parameters: np.ndarray           # (P,)
    apply_time: float                # [s]
    close_ns: int


class CalibrationSession:
    """The calibration node's logic (see the module docstring).

    Args:
        values: every parameter of ``settings.PARAMETERS`` by name, valid
            (``settings.validate``).
        model: the robot the suite starts with (start point of the estimate and its datum),
            of any mechanism.
        runner: runs the solves (default: one worker thread).
        is_available: whether a target can be called now (the node: its client's
            ``service_is_ready``); a target that is not there when an estimate is adopted
            is not waited for, and gets the call when it comes.
        on_solved: called from the worker thread when a solve finished, so that the node
            calls ``poll`` soon.
        log: where the session says what it decides (``info``, ``warning``, ``error``).

    Attributes:
        mechanism: the robot's mechanism.
        mode: the mode in force; ``mode_reason`` says why it is not the requested one ('').

    Raises:
        SettingsError: a mode the mechanism cannot be calibrated in (self mode on a
            redundant robot other than the Crosshead), or eccentricity terms for another
            mechanism than the Crosshead.
    """

    def __init__(self, values: Mapping[str, Any], model: Any, *, runner: SolveRunner | None = None,
                 is_available: Callable[[str], bool] = lambda target: True,
                 on_solved: Callable[[], None] | None = None, log: Any = None):
        self.values = dict(values)
        v = self.values
        self.model = model
        self.mechanism = mech = mechanism_of(model)
        self.log = log if log is not None else logging.getLogger("calibration_node")
        self.mode, self.mode_reason = cfg.effective_mode(v["mode"], mech)
        if self.mode_reason:
            self.log.warning(self.mode_reason)
        self._throttle = Throttle(WARN_PERIOD)
        self._is_available = is_available
        self._on_solved = on_solved
        self.pose_sigma = cfg.pose_sigma(v, mech)
        self.eccentricity_terms = cfg.eccentricity_terms(v, mech)
        settings = EstimatorSettings(
            prior_sigma=v["prior_sigma"], truncation_ratio=v["truncation_ratio"],
            huber_threshold=v["huber_threshold"], reject_threshold=v["reject_threshold"],
            holdout_every=v["holdout_every"], max_samples=v["max_samples"], pose_sigma=tuple(self.pose_sigma),
            eccentricity_sigma=v["eccentricity_sigma"])
        self.estimator: CalibrationEstimator
        if mech.name == "crosshead":
            self.estimator = CalibrationEstimator(model.geometry, encoder_resolution=model.encoder_resolution,
                                                  external=self.mode == "external", settings=settings,
                                                  eccentricity_terms=self.eccentricity_terms)
        else:
            self.estimator = MechanismEstimator(model, settings=settings)
        #: (P,) the start model: the geometry vector, and zero eccentricity terms with them.
        start = self.estimator.nominal_vector.copy()
        self.monitor = ConvergenceMonitor(
            min_samples=v["min_samples"], change_threshold=v["convergence.change_threshold"],
            holdout_tolerance=v["convergence.holdout_tolerance"], required=v["convergence.required"])
        self.collector = SampleCollector(
            estimate_period_ns=seconds_to_ns(v["estimate_period"]), min_step=v["sample.min_step"],
            external=self.mode == "external", max_stamp_jump_ns=seconds_to_ns(v["max_stamp_jump"]),
            final_time_ns=seconds_to_ns(v["final_time"]), num_drives=mech.num_drives, pose_size=mech.num_task)
        self.pipeline = CalibrationPipeline(self.estimator, self.monitor, start,
                                            apply_min_improvement=v["apply_min_improvement"])
        if v.get("solver_process"):
            # the thread below only waits for the child, without the interpreter lock
            self.pipeline = PipelineProcess(self.pipeline)
        self.runner = runner if runner is not None else concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="calibration")
        # as of the last solve (the estimator and monitor may live in the solver's process)
        self._rejected = 0
        self._last_change = float("nan")

        self._counts = dict.fromkeys(COUNTERS, 0)
        self.last_malformed = ""
        #: (P,) the last adopted estimate, or the start model (the targets run its geometry).
        self.current_parameters = start.copy()
        self.result: CalibrationResult | None = None
        self.holdout = (float("nan"), float("nan"))      # held-out error of (estimate, current model) [rad]
        self.converged = False
        self.state = "collecting"
        self.last_solve_s = float("nan")
        self.final_done = False
        self.final_time_s = float("nan")                 # closing stamp of the final batch [s]
        self.unapplied_final = False                     # the last adoption came too late to apply

        # solves in submission order; results are taken from the front only
        self._jobs: collections.deque[tuple[Batch, concurrent.futures.Future]] = collections.deque()
        # per target: every adopted estimate in order, one call in flight at most
        self._queues: dict[str, collections.deque[_Queued]] = {}
        self._in_flight: dict[str, int] = {}             # target -> close_ns of the call sent
        self.apply_status: dict[str, str] = {}
        # batches whose decision is not complete, by closing stamp: None while solving, then
        # the targets that still have to answer the apply call
        self._undecided: dict[int, set[str] | None] = {}
        self._horizon_ns: int | None = None
        self._set_targets(v["target_nodes"])
        #: the controller's faults seen, by drive index: (kind, time detected [s]) of each
        #: encoder left out and of each drive commanded zero
        self.encoder_faults: dict[int, tuple[str, float]] = {}
        self.drive_faults: dict[int, tuple[str, float]] = {}

    # -- what the node reads ---------------------------------------------------------------------
    @property
    def parameter_names(self) -> list[str]:
        """Names of the P estimated parameters, in the order of an estimate (its values, then
        their stds): the geometry vector's, then the eccentricity terms' when estimated."""
        if self.eccentricity_terms:
            return crosshead_parameter_names(eccentricity=True)
        return parameter_names(self.mechanism)

    @property
    def num_parameters(self) -> int:
        """P, the size of an estimate (half the length of what calibration/estimate carries)."""
        return len(self.parameter_names)

    @property
    def counters(self) -> dict[str, int]:
        """Every counter of the session and its collector, by name."""
        return {**self._counts, **self.collector.counters}

    @property
    def horizon_ns(self) -> int:
        """The lockstep horizon [ns]: states stamped at or after it must wait."""
        return self._compute_horizon() if self._horizon_ns is None else self._horizon_ns

    @property
    def finished(self) -> bool:
        """The final batch was made: further input is ignored."""
        return self.collector.finished

    @property
    def solves_queued(self) -> int:
        """Solves submitted whose result is not handled yet."""
        return len(self._jobs)

    @property
    def targets(self) -> list[str]:
        return list(self._queues)

    def queued_calls(self, target: str | None = None) -> int:
        """Adopted estimates not yet answered by ``target`` (the one in flight included), or
        by all targets together."""
        if target is None:
            return sum(len(queue) for queue in self._queues.values())
        return len(self._queues.get(target, ()))

    # -- input -----------------------------------------------------------------------------------
    def start(self) -> Actions:
        """The first horizon, to publish before any input."""
        return Actions(horizons=self._update_horizon())

    def joint_state(self, t_ns: int, angles: np.ndarray) -> Actions:
        """A well-formed joint_states message: stamp [ns], readings (n,) in drive order [rad
        or m] (NaN = no reading from that drive)."""
        self._counts["joint_states"] += 1
        return self._sample(self.collector.add_state, "joint_states", t_ns, angles)

    def pose(self, t_ns: int, pose: np.ndarray) -> Actions:
        """External mode: a well-formed measured task pose (m,) stamped t_ns (the Crosshead's
        x, y, psi [m, m, rad], the Delta's x, y, z [m])."""
        self._counts["poses"] += 1
        if self.values["external.add_noise"] and not self.finished:
            pose = pose + tracker_noise(self.values["external.noise_seed"], t_ns, self.pose_sigma)
        return self._sample(self.collector.add_pose, "ground_truth/pose", t_ns, pose)

    def refused(self, topic: str, error: InputError) -> None:
        """A message of ``topic`` (joint_states, ground_truth/pose) the checks refused."""
        self._counts["poses" if topic == "ground_truth/pose" else "joint_states"] += 1
        if self.finished:                 # nothing after the final solve is looked at
            self.collector.counters["ignored_after_final"] += 1
            return
        self._malformed(topic, error)

    def lost(self, count: int) -> None:
        """The middleware lost ``count`` joint_states before the node took them."""
        self._counts["lost_joint_states"] += int(count)

    def controller_health(self, health: list[DriveHealth], stamp_ns: int = 0) -> Actions:
        """The controller's per-drive statuses (``crosshead_ros.drive_health``), published at
        ``stamp_ns`` [ns sim time; 0: unknown]. An encoder left out stops the collection from
        ``FAULT_LOOKBACK`` before its detection (the status's ``time_detected``; the
        message's stamp, else the last sample's, while the status has no time yet), and it
        resumes from the stamp of statuses with every encoder in use again (the controller's
        faults cleared); a drive commanded zero is counted and reported, and changes nothing
        else. Each is logged once.
        """
        changed = False
        names = self.mechanism.drive_names
        for h in health:
            if not h.encoder_in_use:
                detected = h.time_detected
                if not np.isfinite(detected):        # its kind is still being told: no time yet
                    detected = self._status_stamp_ns(stamp_ns) * 1e-9
                known = self.encoder_faults.get(h.drive)
                entry = ((h.kind, detected) if known is None
                         else (h.kind or known[0], min(detected, known[1])))
                if entry == known:
                    continue
                self.encoder_faults[h.drive] = entry
                changed = True
                stop_s = max(entry[1] - FAULT_LOOKBACK, 0.0)
                solved_before = self.collector.fault_counters["solved_before_stop"]
                dropped = self.collector.stop_from(seconds_to_ns(stop_s))
                if known is None:
                    self.log.warning(
                        f"the controller left out the encoder of {names[h.drive]} ({h.kind or 'encoder fault'} "
                        f"detected at t = {detected:.3f} s): {self._no_information()}; no sample stamped from "
                        f"t = {stop_s:.3f} s on is used ({dropped} pending dropped), the estimate from the "
                        f"samples before stays")
                leaked = self.collector.fault_counters["solved_before_stop"] - solved_before
                if leaked:
                    self.log.warning(f"{leaked} samples from t = {stop_s:.3f} s on were solved before the "
                                     f"controller's fault status came; they stay in the estimate")
            if not h.drive_in_use and h.drive not in self.drive_faults:
                self.drive_faults[h.drive] = (h.kind, h.time_detected)
                changed = True
                self.log.info(f"the controller commands {names[h.drive]} zero ({h.kind or 'drive fault'} detected "
                              f"at t = {h.time_detected:.3f} s); its encoder is still in use, calibration goes on")
        if self.encoder_faults and len(health) == len(names) and all(h.encoder_in_use for h in health):
            # the controller's faults were cleared: it trusts every encoder again
            resume_ns = self._status_stamp_ns(stamp_ns)
            if self.collector.resume_from(resume_ns):
                self.log.info(f"the controller uses every encoder again: collection resumes from "
                              f"t = {resume_ns * 1e-9:.3f} s")
            self.encoder_faults.clear()
            changed = True
        return Actions(publish_status=changed)

    def _status_stamp_ns(self, stamp_ns: int) -> int:
        """When statuses stamped ``stamp_ns`` (0: unknown) were published: the stamp, else
        the last sample's [ns]."""
        return stamp_ns if stamp_ns > 0 else self.collector.last_sample_ns or 0

    def _no_information(self) -> str:
        """What an encoder left out means for this calibration."""
        if self.mode == "self" and self.mechanism.redundancy - len(self.encoder_faults) < 1:
            return ("no redundant encoder is left, so self-calibration has no information from then on: "
                    "collection stopped")
        return "its readings are in every sample: collection stopped"

    # -- solves ----------------------------------------------------------------------------------
    def poll(self) -> Actions:
        """Handle the solves that finished, in submission order, and send what can be sent."""
        actions = self._handle_results()
        actions.calls += self._send()
        return actions

    def close(self) -> Actions:
        """The final solve now with every sample, unless it came already; the status is to be
        published in either case."""
        batch = self.collector.close()
        actions = self._submit(batch) if batch is not None else Actions()
        actions.publish_status = True
        return actions

    def shutdown(self) -> None:
        """Stop the solves (queued ones are dropped)."""
        self.runner.shutdown(wait=True, cancel_futures=True)
        if isinstance(self.pipeline, PipelineProcess):
            self.pipeline.close()

    # -- targets ---------------------------------------------------------------------------------
    def answered(self, target: str, close_ns: int, successful: bool, reason: str = "") -> Actions:
        """``target`` answered the call for the batch closing at ``close_ns`` [ns]."""
        actions = Actions()
        if self._in_flight.get(target) == close_ns:
            del self._in_flight[target]
        queue = self._queues.get(target)
        if not queue or queue[0].close_ns != close_ns:      # no longer a target, or not this call
            return actions
        entry = queue.popleft()
        waiting = self._undecided.get(close_ns)
        if waiting:
            waiting.discard(target)
            if not waiting:
                del self._undecided[close_ns]
                actions.horizons += self._update_horizon()
        if successful:
            self.apply_status[target] = f"applied (from t = {entry.apply_time:.3f} s)"
        else:
            self._counts["apply_refused"] += 1
            self.apply_status[target] = f"refused: {reason}"
            self.log.warning(f"{target} refused the calibrated geometry: {reason}")
        actions.calls += self._send()      # the next one in order, if any
        return actions

    def call_failed(self, target: str, close_ns: int, error: str) -> None:
        """The call to ``target`` got no answer (the service went away): it is sent again by a
        later ``poll``."""
        if self._in_flight.get(target) == close_ns:
            del self._in_flight[target]
        if target in self._queues:
            self.apply_status[target] = f"call failed: {error}"

    def configure(self, values: Mapping[str, Any]) -> Actions:
        """Take changed run-time parameters (``values``: every parameter, valid)."""
        self.values = dict(values)
        v = self.values
        self.collector.filter.min_step = float(v["sample.min_step"])
        self.pipeline.configure(min_samples=v["min_samples"], change_threshold=v["convergence.change_threshold"],
                                holdout_tolerance=v["convergence.holdout_tolerance"],
                                required=v["convergence.required"], apply_min_improvement=v["apply_min_improvement"])
        self._set_targets(v["target_nodes"])
        return Actions(horizons=self._update_horizon())

    # -- status and output -----------------------------------------------------------------------
    @property
    def unit(self) -> str:
        """The drives' position unit (rad, m): the unit of the held-out errors."""
        return self.mechanism.drive_units[0]

    def datum_text(self) -> str:
        """The datum, for the start-up line: "datum base_x[1], ... held as measured"."""
        names = parameter_names(self.mechanism)
        return f"datum {', '.join(names[i] for i in self.mechanism.datum_indices())} held as measured"

    def status(self, *, internal_errors: int = 0, last_internal_error: str = "") -> SessionStatus:
        """The readable status (what /diagnostics carries), with the node's count of internal
        errors (a non-zero count makes it a warning)."""
        r = self.result
        counters = self.counters
        fit = 0 if r is None else r.fit_samples
        level = "ok"
        if r is None:
            message = f"collecting: {counters['kept']} samples kept"
        elif not r.sufficient_excitation:
            level = "warn"
            message = r.message
        elif self.state == "converged":
            message = f"converged ({r.rank}/{r.free_count} identified, {fit} samples)"
        else:
            message = f"estimating: {r.rank}/{r.free_count} identified, {fit} samples, not yet stable"
        if self.final_done:
            message = f"final estimate at t = {self.final_time_s:.3f} s: {message}"
        # what happened to the last adopted estimate stays visible while estimation goes on
        if self.apply_status:
            message += "; last estimate applied: " if self.unapplied_final else "; last estimate adopted: "
            message += ", ".join(f"{k} {v}" for k, v in self.apply_status.items())
        if self.unapplied_final:
            message += "; last estimate adopted too late to apply (the run ends before its apply time)"
        elif counters["adopted"] and not self.apply_status:
            message += "; last estimate adopted (apply is false)"
        message += f"; {self.mode} mode" + (" (no redundant drive)" if self.mode_reason else "")
        if self.encoder_faults:
            level = "warn"
            stop = self.collector.stop_ns
            message += (f"; collection stopped at t = {(stop or 0) * 1e-9:.3f} s: the controller left out the "
                        f"encoder of {self._fault_text(self.encoder_faults)}")
        if self.drive_faults:
            message += f"; drive fault on {self._fault_text(self.drive_faults)} (its encoder still used)"
        if counters["apply_refused"] or internal_errors:
            level = "warn"
        last = self.collector.last_sample_ns
        values = {
            "state": self.state, "status": message, "final": self.final_done,
            "sim_time": "" if last is None else f"{last * 1e-9:.6f}",
            "samples_fit": fit,
            "samples_held_out": 0 if r is None else r.holdout_samples,
            "samples_kept": counters["kept"], "duplicates_skipped": counters["duplicates_skipped"],
            "repeats_skipped": counters["repeats_skipped"],
            "missing_readings": counters["missing_readings"], "repeated_stamps": counters["repeated_stamps"],
            "joint_states_received": counters["joint_states"],
            "malformed_joint_states": counters["malformed_joint_states"],
            "malformed_poses": counters["malformed_poses"], "last_malformed": self.last_malformed,
            "lost_joint_states": counters["lost_joint_states"],
            "unmatched_dropped": counters["unmatched_dropped"],
            "ignored_after_final": counters["ignored_after_final"],
            "rejected_samples": self._rejected,
            "rank": "" if r is None else f"{r.rank}/{r.free_count}",
            "condition_number": "" if r is None else f"{r.condition_number:.4g}",
            "observability_O1": "" if r is None else f"{r.observability:.4g}",
            "min_singular_value": "" if r is None else f"{r.min_singular_value:.4g}",
            "residual_scale": "" if r is None else f"{r.residual_scale:.3f}",
            "outliers": "" if r is None else r.outliers,
            # micro-units of the drives' position: urad for the Crosshead, um for linear drives
            "held_out_error_urad": f"{self.holdout[0] * 1e6:.3f}",
            "held_out_error_current_model_urad": f"{self.holdout[1] * 1e6:.3f}",
            "last_change_std": f"{self._last_change:.3f}",
            "converged": self.converged, "solves": counters["solves"], "solves_queued": len(self._jobs),
            "estimates_published": counters["estimates_published"], "adopted": counters["adopted"],
            "applied": counters["applied"], "apply_refused": counters["apply_refused"],
            "solve_s": f"{self.last_solve_s:.3f}", "solve_errors": counters["solve_errors"],
            "internal_errors": internal_errors, "last_internal_error": last_internal_error,
        }
        if self.eccentricity_terms:
            # each drive's estimated amplitude sqrt(s^2 + c^2) [urad]
            n = self.mechanism.num_drives
            terms = None if r is None else r.parameters[NUM_PARAMETERS:]
            values["eccentricity_urad"] = ("" if terms is None else
                                           ", ".join(f"{a * 1e6:.1f}" for a in np.hypot(terms[:n], terms[n:])))
        if self.encoder_faults or self.drive_faults:       # the keys of the controller's faults, once there are any
            faults = self.collector.fault_counters
            values.update({
                "encoder_faults": self._fault_text(self.encoder_faults),
                "collection_stopped_at": ("" if self.collector.stop_ns is None
                                          else f"{self.collector.stop_ns * 1e-9:.6f}"),
                "samples_dropped_at_fault": faults["dropped_at_fault"], "samples_after_fault": faults["after_fault"],
                "samples_solved_before_stop": faults["solved_before_stop"],
                "drive_faults": len(self.drive_faults), "drive_faults_seen": self._fault_text(self.drive_faults)})
        return SessionStatus(level, message, {k: str(v) for k, v in values.items()})

    def _fault_text(self, faults: dict[int, tuple[str, float]]) -> str:
        """The faults as text, e.g. ``drive_3 (encoder_jump at 1.004 s)``; '' when none."""
        names = self.mechanism.drive_names
        return ", ".join(f"{names[i]} ({kind or 'fault'} at {t:.3f} s)" for i, (kind, t) in sorted(faults.items()))

    def write_calibration(self, path: Path, result: CalibrationResult, holdout: tuple[float, float]) -> None:
        """Write the calibrated robot YAML: ``load_robot_file`` reads it; its ``calibration``
        section holds the datum, std, covariance (P x P, in ``parameter_order``), samples,
        rank, condition and the held-out errors [rad, or m for linear drives]. With the
        eccentricity terms P is 36, the robot's geometry is the first 28 and its entry
        ``encoder_eccentricity`` holds the terms (sin, cos [rad], one per drive), their std
        and the amplitude sqrt(s^2 + c^2) and phase atan2(c, s) of each drive's error
        amplitude x sin(arm + phase)."""
        mech = self.mechanism
        geometry = result.parameters[:NUM_PARAMETERS] if self.eccentricity_terms else result.parameters
        model = mech.with_geometry_vector(self.model, geometry)
        names, start = self.parameter_names, mech.geometry_vector(self.model)
        extra: dict[str, Any] = {"calibration": {
            "written": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "mode": self.mode,
            "datum": {names[i]: float(start[i]) for i in mech.datum_indices()},
            "parameter_order": names,
            "std": [float(v) for v in result.std],
            "covariance": [[float(v) for v in row] for row in result.covariance],
            "samples": {"fit": int(result.fit_samples), "held_out": int(result.holdout_samples),
                        "outliers": int(result.outliers)},
            "rank": int(result.rank), "free_parameters": int(result.free_count),
            "condition_number": float(result.condition_number),
            "observability_O1": float(result.observability),
            "residual_scale": float(result.residual_scale),
            f"held_out_error_{self.unit}": {"calibrated": float(holdout[0]), "previous": float(holdout[1])},
        }}
        if self.eccentricity_terms:
            n = mech.num_drives
            sin, cos = result.parameters[NUM_PARAMETERS:NUM_PARAMETERS + n], result.parameters[NUM_PARAMETERS + n:]
            std = result.std[NUM_PARAMETERS:]
            extra["calibration"]["encoder_eccentricity"] = {
                "sin": [float(x) for x in sin], "cos": [float(x) for x in cos],
                "std_sin": [float(x) for x in std[:n]], "std_cos": [float(x) for x in std[n:]],
                "amplitude": [float(x) for x in np.hypot(sin, cos)],
                "phase": [float(x) for x in np.arctan2(cos, sin)]}
        save_robot(model, path, extra=extra)      # any model with to_dict()

    # -- internals: input ------------------------------------------------------------------------
    def _malformed(self, topic: str, error: InputError) -> None:
        self._counts["malformed_poses" if topic == "ground_truth/pose" else "malformed_joint_states"] += 1
        self.last_malformed = f"{topic} ({error.reason}): {error}"
        self._throttle.warn(self.log, topic, f"dropped {topic}: {error}")

    def _sample(self, add: Callable, topic: str, t_ns: int, value: np.ndarray) -> Actions:
        try:
            batch = add(t_ns, value)       # counts ignored_after_final itself
        except InputError as exc:          # a stamp out of order: refused, nothing changed
            self._malformed(topic, exc)
            return Actions()
        actions = self._submit(batch) if batch is not None else Actions(horizons=self._update_horizon())
        if self._jobs and self._jobs[0][1].done():
            actions += self._handle_results()
        return actions

    # -- internals: solves -----------------------------------------------------------------------
    def _submit(self, batch: Batch) -> Actions:
        self._undecided[batch.close_ns] = None
        actions = Actions(horizons=self._update_horizon())
        future = self.runner.submit(self.pipeline.process, batch)
        if self._on_solved is not None:
            future.add_done_callback(lambda _future: self._on_solved())
        self._jobs.append((batch, future))
        if batch.final:
            # the end of the run: wait for every queued solve, then report the final one at once
            concurrent.futures.wait([f for _, f in self._jobs])
            actions += self._handle_results()
            actions.publish_status = True
        return actions

    def _handle_results(self) -> Actions:
        actions = Actions()
        while self._jobs and self._jobs[0][1].done():
            batch, future = self._jobs.popleft()
            try:
                outcome = future.result()
            except Exception as exc:       # a solver failure must not take the node down
                self._counts["solve_errors"] += 1
                ok, _ = self._throttle.ready("solve")
                if ok:
                    self.log.error(f"estimation failed: {type(exc).__name__}: {exc}")
                outcome = None
            actions.solved.append(outcome)
            waiting = self._accept(outcome, actions) if outcome is not None else set()
            if waiting:
                self._undecided[batch.close_ns] = waiting
            else:
                self._undecided.pop(batch.close_ns, None)
            actions.horizons += self._update_horizon()
            if batch.final:
                self.final_done = True
                self.final_time_s = batch.close_ns * 1e-9
                fit = self.result.fit_samples if self.result is not None else 0
                self.log.info(f"final solve at t = {self.final_time_s:.3f} s with {fit} fit samples: {self.state}")
        return actions

    def _accept(self, outcome: SolveOutcome, actions: Actions) -> set[str]:
        """Take a solve's estimate, and adopt it if it is better; returns the targets whose
        answer to the apply call is awaited."""
        result = outcome.result
        self.result, self.holdout, self.last_solve_s = result, outcome.holdout, outcome.solve_s
        self.converged, self.state = outcome.converged, outcome.state
        self._rejected, self._last_change = outcome.rejected, outcome.last_change
        self._counts["solves"] += 1
        actions.estimates.append(np.concatenate([result.parameters, result.std]).astype(float))
        self._counts["estimates_published"] += 1
        if not outcome.adopted:
            return set()
        waiting = self._adopt(outcome)
        actions.calls += self._send()
        return waiting

    # -- internals: applying ---------------------------------------------------------------------
    def _adopt(self, outcome: SolveOutcome) -> set[str]:
        result, holdout, close_ns = outcome.result, outcome.holdout, outcome.batch.close_ns
        self.current_parameters = result.parameters.copy()
        self._counts["adopted"] += 1
        # correctly rounded: the nearest double to the sim time in whole nanoseconds
        apply_time = (close_ns + seconds_to_ns(self.values["apply_delay"])) / 1e9
        final_ns = self.collector.final_time_ns
        # the run ends before such an estimate would take effect: sending it would only race
        # the end of the run (whether its answer comes in time depends on the machine)
        after_end = final_ns > 0 and close_ns + seconds_to_ns(self.values["apply_delay"]) >= final_ns
        apply = self.values["apply"] and not after_end
        self.unapplied_final = self.values["apply"] and after_end
        if apply:
            what = f"applying calibrated geometry from t = {apply_time:.3f} s"
        elif after_end:
            what = (f"adopting calibrated geometry, not applied (its apply time t = {apply_time:.3f} s is not "
                    f"before the final time t = {final_ns * 1e-9:.3f} s)")
        else:
            what = "adopting calibrated geometry (apply is false)"
        unit = f"u{self.unit}"
        self.log.info(f"{what}, batch closed at t = {close_ns * 1e-9:.3f} s: held-out error "
                      f"{holdout[0] * 1e6:.2f} {unit} vs {holdout[1] * 1e6:.2f} {unit}, std "
                      f"{outcome.spread * 1e6:.2f} um, rank {result.rank}/{result.free_count}, "
                      f"{result.fit_samples} samples")
        path = self.values["output_file"]
        if path:
            try:
                self.write_calibration(Path(path).expanduser(), result, holdout)
            except OSError as exc:
                self.log.error(f"cannot write output_file {path}: {exc}")
        if not apply:
            return set()
        self._counts["applied"] += 1
        for target, queue in self._queues.items():
            queue.append(_Queued(result.parameters.copy(), apply_time, close_ns))
            self.apply_status[target] = "pending"
        # the loop waits for the targets that are there (one that is not gets it when it comes)
        return {target for target in self._queues if self._is_available(target)}

    def _send(self) -> list[ApplyCall]:
        """The first queued estimate of each target that has no call in flight and is there."""
        calls = []
        for target, queue in self._queues.items():
            if not queue or target in self._in_flight:
                continue
            if not self._is_available(target):
                self.apply_status[target] = "waiting for the node"
                continue
            entry = queue[0]
            # the geometry only: the eccentricity terms are the calibration's, no target's
            geometry = entry.parameters[:NUM_PARAMETERS] if self.eccentricity_terms else entry.parameters
            model = self.mechanism.with_geometry_vector(self.model, geometry)
            calls.append(ApplyCall(target, entry.close_ns, entry.apply_time,
                                   self.mechanism.geometry_parameters(model)))
            self._in_flight[target] = entry.close_ns
        return calls

    def _set_targets(self, names: list[str]) -> None:
        """A queue per target; a node no longer listed is neither called nor waited for."""
        for name in names:
            self._queues.setdefault(name, collections.deque())
        for name in [n for n in self._queues if n not in names]:
            del self._queues[name]
            self.apply_status.pop(name, None)
            self._in_flight.pop(name, None)
            for close_ns, waiting in list(self._undecided.items()):
                if waiting:
                    waiting.discard(name)
                    if not waiting:
                        del self._undecided[close_ns]

    # -- internals: the horizon ------------------------------------------------------------------
    def _compute_horizon(self) -> int:
        """The apply time of the earliest batch whose decision is not complete, else of the
        next batch that can close [ns]."""
        delay_ns = seconds_to_ns(self.values["apply_delay"])
        if not self.values["apply"]:
            return HORIZON_NEVER_NS
        if self._undecided:
            return min(self._undecided) + delay_ns
        close = self.collector.earliest_close_ns()
        return HORIZON_NEVER_NS if close is None else close + delay_ns

    def _update_horizon(self) -> list[int]:
        """[the new horizon] when it changed, else []."""
        horizon = self._compute_horizon()
        if horizon == self._horizon_ns:
            return []
        self._horizon_ns = horizon
        return [horizon]
