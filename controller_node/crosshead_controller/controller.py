"""The controller core: encoder readings and a reference in, four torques out, one call a step.

Plain Python (no rclpy): the node, the in-process harness and the benchmarks all drive the
same ``Controller.step(stamp, positions, velocities)``. Time is the stamp of the state being
answered (DESIGN §3), never a clock.

Per step: validate the sample; apply settings, strategy or geometry changes requested since
the last step (bumpless: the new strategy, or the old one on a new model, is reset from the
last command; a geometry may wait for its apply time); estimate the state (a NaN reading is a
missing one: three encoders still give the pose, fewer give zero torque); sample the reference
(IK set-points for drive-space laws); run the strategy; saturate (the strategies saturate with
anti-windup; the core clips once more, and a non-finite torque becomes zero torque, counted).
An emergency stop gives zero torque until ``reset``.
"""
from __future__ import annotations

import dataclasses
import time as _time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from crosshead_model import kernels
from crosshead_model.errors import ForwardKinematicsError
from crosshead_model.geometry import Geometry, RobotModel
from crosshead_model.kinematics import SINGULAR_COS, packed_geometry
from crosshead_model.redundancy_resolution import RESOLUTION_METHODS, check_sign_pattern
from crosshead_model.trajectory import Trajectory

from .errors import InputError, SettingsError
from .estimator import VELOCITY_SOURCES, Estimate, MissingReadingsError, StateEstimator
from .reference import DEFAULT_LOWER, DEFAULT_UPPER, Reference, ReferenceFollower
from .strategies import DEFAULT_SIGN, parse_gain
from .strategy import ControlInput, Strategy, make_strategy, strategy_class, strategy_gains, strategy_names

#: Step statuses.
OK, REPEATED, ESTOP, INVALID, STALE, FK_FAILED = "ok", "repeated", "estop", "invalid", "stale", "fk_failed"
NO_POSE, NONFINITE = "no_pose", "nonfinite_torque"
#: Stamps are whole nanoseconds, and sec + nanosec * 1e-9 may land just below the decimal
#: time it stands for: an apply time is reached within half a nanosecond.
STAMP_TOLERANCE = 0.5e-9


@dataclass(frozen=True)
class ControllerSettings:
    """Everything the controller can be told (mirrored by the node's parameters).

    Attributes:
        strategy: a registered strategy name.
        redundancy: resolution for centralized strategies (min_norm, antibacklash, min_peak,
            preload).
        period: control period Ts [s].
        torque_limit: drive limit [N m]; None uses the robot file's.
        antibacklash_sign: sign pattern (4,) of +1/-1 for antibacklash (and the orientation of
            the preload).
        antibacklash_min: minimum torque magnitude under antibacklash [N m].
        preload: torque along the null space under ``preload`` [N m].
        bumpless_time: decay time of the bumpless-transfer offset [s].
        velocity_source: "rates" (least squares on the drive rates) or "differenced".
        velocity_filter_time: low-pass time constant for differenced velocity [s].
        workspace_lower, workspace_upper: soft limits (3,) [m, m, rad].
        gains: per strategy, gain name -> value (missing ones take the strategy's defaults).
    """

    strategy: str = "idc"
    redundancy: str = "min_norm"
    period: float = 0.002
    torque_limit: float | None = None
    antibacklash_sign: tuple[float, ...] = DEFAULT_SIGN
    antibacklash_min: float = 0.5
    preload: float = 0.0
    bumpless_time: float = 0.05
    velocity_source: str = "rates"
    velocity_filter_time: float = 0.004
    workspace_lower: tuple[float, ...] = tuple(DEFAULT_LOWER)
    workspace_upper: tuple[float, ...] = tuple(DEFAULT_UPPER)
    gains: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def replace(self, **changes) -> "ControllerSettings":
        return dataclasses.replace(self, **changes)

    def with_gains(self, strategy: str, **gains) -> "ControllerSettings":
        """A copy with some gains of one strategy changed."""
        merged = {k: dict(v) for k, v in self.gains.items()}
        merged.setdefault(strategy, {}).update(gains)
        return dataclasses.replace(self, gains=merged)

    def strategy_settings(self, model: RobotModel, name: str | None = None) -> dict[str, Any]:
        """The settings mapping handed to a strategy: common settings plus its gains."""
        name = self.strategy if name is None else name
        limit = model.drives.torque_limit if self.torque_limit is None else np.full(4, float(self.torque_limit))
        common: dict[str, Any] = {
            "period": self.period, "torque_limit": limit, "redundancy": self.redundancy,
            "antibacklash_sign": tuple(self.antibacklash_sign), "antibacklash_min": self.antibacklash_min,
            "preload": self.preload, "bumpless_time": self.bumpless_time,
        }
        # a strategy receives the common settings it declares (COMMON_SETTINGS), then its gains
        try:
            accepted = tuple(getattr(strategy_class(name), "COMMON_SETTINGS", ()))
        except (ImportError, AttributeError, ValueError):
            accepted = ()
        out = {k: v for k, v in common.items() if k in accepted}
        out.update(dict(self.gains.get(name, {})))
        return out

    def validate(self, model: RobotModel) -> Strategy:
        """Check every field (cross-field rules included); returns the strategy they make.

        Raises:
            SettingsError: the message names the field, what was expected and what came.
        """
        if self.strategy not in strategy_names():
            raise SettingsError(f"strategy must be one of {', '.join(strategy_names())}, got {self.strategy!r}")
        if self.redundancy not in RESOLUTION_METHODS:
            raise SettingsError(f"redundancy must be one of {', '.join(RESOLUTION_METHODS)}, "
                                f"got {self.redundancy!r}")
        if not (np.isfinite(self.period) and 0 < self.period <= 1.0):
            raise SettingsError(f"period must be in (0, 1] s, got {self.period}")
        if self.torque_limit is not None and not (np.isfinite(self.torque_limit) and self.torque_limit > 0):
            raise SettingsError(f"torque_limit must be positive [N m], got {self.torque_limit}")
        try:
            check_sign_pattern(self.antibacklash_sign)
        except ValueError as exc:
            raise SettingsError(f"antibacklash_sign: {exc}") from None
        if self.velocity_source not in VELOCITY_SOURCES:
            raise SettingsError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, "
                                f"got {self.velocity_source!r}")
        if not (np.isfinite(self.velocity_filter_time) and self.velocity_filter_time >= 0):
            raise SettingsError(f"velocity_filter_time must be >= 0 s, got {self.velocity_filter_time}")
        lo, hi = np.asarray(self.workspace_lower, dtype=float), np.asarray(self.workspace_upper, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise SettingsError(f"workspace_lower and workspace_upper must have 3 entries (x, y, psi), "
                                f"got {lo.size} and {hi.size}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise SettingsError(f"workspace_lower must be below workspace_upper on every axis, "
                                f"got {lo.tolist()} and {hi.tolist()}")
        if self.redundancy == "antibacklash" and self.antibacklash_min > (
                np.min(model.drives.torque_limit) if self.torque_limit is None else self.torque_limit):
            raise SettingsError(f"antibacklash_min ({self.antibacklash_min} N m) exceeds the torque limit")
        for name, values in self.gains.items():
            specs = strategy_gains(name)
            if specs:
                bad = sorted(set(values) - set(specs))
                if bad:
                    raise SettingsError(f"unknown gain gains.{name}.{bad[0]}; valid: {', '.join(specs)}")
                for gain, value in values.items():
                    parse_gain(specs[gain], value, f"gains.{name}.{gain}")
        try:
            return make_strategy(self.strategy, model, self.strategy_settings(model))
        except ImportError as exc:
            raise SettingsError(f"strategy {self.strategy!r} cannot be loaded: {exc}") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, SettingsError):
                raise
            raise SettingsError(f"strategy {self.strategy}: {exc}") from None


@dataclass(frozen=True)
class StepOutput:
    """What one controller step produced.

    Attributes:
        torques: (4,) [N m], within the limit (zero on estop, invalid or stale input).
        status: one of ok, repeated (same stamp as the last step: the last command again),
            estop, invalid, stale (stamp older than the last), fk_failed, no_pose (fewer
            than three encoders report), nonfinite_torque (the law gave NaN or inf: zero
            torque instead).
        saturated: (4,) bool, drives at the limit in this step.
        estimate: the state estimate (None when the input was refused).
        reference: the reference used (None when the step did not run the law).
        compute_time: wall time of the step [s] (for the benchmarks and diagnostics only).
        message: what went wrong or what the step noted (clamped reference, antibacklash
            infeasible, ...), empty when nothing.
    """

    torques: np.ndarray
    status: str
    saturated: np.ndarray
    estimate: Estimate | None
    reference: Reference | None
    compute_time: float
    message: str = ""


class Controller:
    """One Crosshead controller.

    Args:
        model: the robot the controller believes in (nominal or calibrated file).
        settings: validated on construction.
        window: number of steps the compute-time statistics cover.

    Raises:
        SettingsError: invalid settings.
    """

    def __init__(self, model: RobotModel, settings: ControllerSettings | None = None, *, window: int = 1000):
        self.settings = ControllerSettings() if settings is None else settings
        self.model = model
        self.strategy = self.settings.validate(model)
        self.estimator = StateEstimator(model, velocity_source=self.settings.velocity_source,
                                        filter_time_constant=self.settings.velocity_filter_time)
        self.follower = ReferenceFollower(self.settings.workspace_lower, self.settings.workspace_upper)
        self._pending_settings: tuple[ControllerSettings, Strategy] | None = None
        self._pending_model: RobotModel | None = None
        self._pending_apply_time = 0.0
        self._needs_reset = False
        self._estopped = False
        self._reset_hold = False
        self._last_stamp: float | None = None
        self._last_answered: float | None = None
        self._last_output: StepOutput | None = None
        self.last_command = np.zeros(4)
        self._last_ref_drive = None
        self._table = np.empty((4, kernels.L_SIZE))
        self._jac_ref = np.empty((4, 3))
        self._jdot_ref = np.empty((4, 3))
        self.compute_times: deque[float] = deque(maxlen=int(window))
        self.counters = {"steps": 0, "invalid": 0, "stale": 0, "repeated": 0, "fk_failed": 0,
                         "saturated_steps": 0, "clamped": 0, "unreachable_reference": 0,
                         "resolution_infeasible": 0, "estop_steps": 0, "missing_readings": 0, "no_pose": 0,
                         "nonfinite_torque": 0, "late_geometry_applies": 0}
        self.last_residual = np.nan
        self._note = ""

    # -- requests (applied between two steps) -------------------------------------------------------
    def configure(self, settings: ControllerSettings) -> None:
        """Validate new settings now; apply them before the next step (bumpless).

        Raises:
            SettingsError: nothing changes.
        """
        strategy = settings.validate(self.model)
        self._pending_settings = (settings, strategy)

    def set_geometry(self, geometry: Geometry, apply_time: float = 0.0) -> bool:
        """Swap the model's geometry between two steps; error states are re-initialised.

        Args:
            geometry: the new geometry (validated by its constructor).
            apply_time: sim time [s]: the swap happens before the first step whose stamp is
                at or after it. 0 (or a time the last answered state already reached): before
                the next step. A newer request replaces a pending one.

        Returns:
            True when ``apply_time`` > 0 had already passed (the swap is then at the next step
            and counted in ``counters["late_geometry_applies"]``: such a run is not
            reproducible).
        """
        model = self.model.with_geometry(geometry)
        late = (apply_time > 0 and self._last_answered is not None
                and self._last_answered >= apply_time - STAMP_TOLERANCE)
        if late:
            self.counters["late_geometry_applies"] += 1
        self._pending_model = model
        self._pending_apply_time = 0.0 if late else float(apply_time)
        return late

    @property
    def pending_geometry_time(self) -> float | None:
        """The apply time of a geometry waiting to be swapped in [s], None when none waits."""
        return None if self._pending_model is None else self._pending_apply_time

    @property
    def last_stamp(self) -> float | None:
        """Stamp of the last answered state [s] (None before the first): the present."""
        return self._last_answered

    def set_trajectory(self, trajectory: Trajectory) -> None:
        """Queue a trajectory; it takes over at its absolute start time.

        Raises:
            InputError: the queue is full of trajectories that start later (nothing changes).
        """
        if not self.follower.add(trajectory):
            raise InputError(f"trajectory starting at {trajectory.start_time:.6f} s not queued: "
                             f"{self.follower.keep} trajectories that start earlier are waiting")

    def estop(self) -> None:
        """Zero torque from the next step until ``reset``."""
        self._estopped = True

    def reset(self) -> None:
        """Leave the emergency stop: hold the current pose (trajectories already started are
        dropped), re-initialise the strategy from zero torque."""
        self._estopped = False
        self._reset_hold = True
        self._needs_reset = True

    @property
    def estopped(self) -> bool:
        return self._estopped

    def compute_time_percentiles(self) -> tuple[float, float]:
        """(p50, p99) of the step compute time over the window [s] (NaN before any step)."""
        if not self.compute_times:
            return np.nan, np.nan
        p50, p99 = np.percentile(np.fromiter(self.compute_times, float), [50, 99])
        return float(p50), float(p99)

    # -- the step -------------------------------------------------------------------------------------
    def _refuse(self, status: str, message: str, start: float, estimate: Estimate | None = None) -> StepOutput:
        self.counters[status] = self.counters.get(status, 0) + 1
        out = StepOutput(np.zeros(4), status, np.zeros(4, dtype=bool), estimate, None,
                         _time.perf_counter() - start, message)
        return out

    def _apply_pending(self, stamp: float) -> None:
        if self._pending_model is not None and stamp >= self._pending_apply_time - STAMP_TOLERANCE:
            model, self._pending_model = self._pending_model, None
            settings = self._pending_settings[0] if self._pending_settings else self.settings
            try:
                # the strategy is rebuilt on the new model (and reset below from the last command)
                self._pending_settings = (settings, settings.validate(model))
            except SettingsError as exc:
                self.counters["geometry_refused"] = self.counters.get("geometry_refused", 0) + 1
                self._note = f"geometry not applied: {exc}"
            else:
                self.model = model
                self.estimator.set_model(model)
        if self._pending_settings is not None:
            settings, strategy = self._pending_settings
            self._pending_settings = None
            if (settings.velocity_source, settings.velocity_filter_time) != (
                    self.settings.velocity_source, self.settings.velocity_filter_time):
                self.estimator.velocity_source = settings.velocity_source
                self.estimator.filter_time_constant = settings.velocity_filter_time
            self.follower.set_limits(settings.workspace_lower, settings.workspace_upper)
            self.settings = settings
            self.strategy = strategy
            self._needs_reset = True

    def _reference_drive_space(self, ref: Reference) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """IK set-point, its rates and accelerations, and J at the reference; None if unreachable."""
        p = packed_geometry(self.model.geometry)
        bad = kernels.leg_table(p, ref.pose, self._table)
        if bad or (np.abs(self._table[:, kernels.L_COSG]) >= SINGULAR_COS).any():
            return None
        kernels.jacobian_from_table(self._table, self._jac_ref)
        kernels.jacobian_dot_from_table(p, self._table, self._jac_ref, ref.velocity, self._jdot_ref)
        angles = self._table[:, kernels.L_DRIVE].copy()
        rates = self._jac_ref @ ref.velocity
        accel = self._jac_ref @ ref.acceleration + self._jdot_ref @ ref.velocity
        return angles, rates, accel, self._jac_ref.copy()

    def step(self, stamp: float, positions, velocities=None) -> StepOutput:
        """Answer one joint state.

        Args:
            stamp: the state's stamp [s] (sim time): the controller's "now".
            positions: encoder readings (4,) [rad]; a NaN entry is a missing reading (three
                encoders still give the pose, fewer give status ``no_pose``).
            velocities: drive rates (4,) [rad/s]; None or NaN entries when not reported.

        Returns:
            A :class:`StepOutput`; never raises for bad input (it is refused with zero torque).
        """
        start = _time.perf_counter()
        try:
            phi = np.asarray(positions, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return self._refuse(INVALID, f"positions must be 4 numbers, got {positions!r}", start)
        if phi.shape != (4,) or np.isinf(phi).any():
            return self._refuse(INVALID, f"positions must be 4 numbers, finite or NaN (no reading), "
                                         f"got {phi.tolist()}", start)
        rates = None
        if velocities is not None:
            try:
                rates = np.asarray(velocities, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                rates = None
            if rates is not None and (rates.shape != (4,) or np.isinf(rates).any()):
                return self._refuse(INVALID, f"velocities must be 4 numbers, finite or NaN (no reading), "
                                             f"got {rates.tolist()}", start)
        stamp = float(stamp)
        if not np.isfinite(stamp):
            return self._refuse(INVALID, f"stamp must be finite, got {stamp}", start)
        if self._last_answered is not None and stamp < self._last_answered:
            return self._refuse(STALE, f"state stamped {stamp:.6f} s is older than the last one answered "
                                       f"({self._last_answered:.6f} s): zero torque", start)
        if self._last_stamp is not None and stamp == self._last_stamp and self._last_output is not None:
            self.counters["repeated"] += 1
            prev = self._last_output
            return dataclasses.replace(prev, status=REPEATED, compute_time=_time.perf_counter() - start)

        self._note = ""
        self._last_answered = stamp
        self._apply_pending(stamp)
        missing = not np.isfinite(phi).all() or (rates is not None and not np.isfinite(rates).all())
        if missing:
            self.counters["missing_readings"] += 1
        try:
            est = self.estimator.update(stamp, phi, rates)
        except MissingReadingsError as exc:
            # the warm start stays: the pose is found again when the readings return
            self._needs_reset = True
            self.last_command = np.zeros(4)
            return self._refuse(NO_POSE, f"{exc}: zero torque until they return", start)
        except ForwardKinematicsError as exc:
            self.estimator.reset()
            self._needs_reset = True
            return self._refuse(FK_FAILED, f"{exc}: zero torque", start)
        self.last_residual = est.residual_norm
        self._last_stamp = stamp
        if self.follower.holding_pose is None or self._reset_hold:
            self.follower.hold(est.pose, drop_before=stamp if self._reset_hold else None)
            self._reset_hold = False
        self.follower.prune(stamp)
        ref = self.follower.sample(stamp)
        messages = [self._note] if self._note else []
        if est.missing is not None:
            messages.append(f"no reading from {', '.join(f'drive_{i + 1}' for i in np.flatnonzero(est.missing))}: "
                            "pose from the other three encoders")
        if ref.was_clamped:
            self.counters["clamped"] += 1
            messages.append(f"reference clamped to the soft workspace limits on axes "
                            f"{[a for a, c in zip(('x', 'y', 'psi'), ref.clamped) if c]}")
        drive_ref = self._reference_drive_space(ref)
        if drive_ref is None:
            self.counters["unreachable_reference"] += 1
            messages.append(f"reference {np.round(ref.pose, 5).tolist()} is unreachable: holding the last one")
            if self._last_ref_drive is None:
                ref = Reference(est.pose, np.zeros(3), np.zeros(3), np.zeros(3, dtype=bool))
                drive_ref = self._reference_drive_space(ref)
            else:
                ref, drive_ref = self._last_ref_drive
        else:
            self._last_ref_drive = (ref, drive_ref)
        ref_angles, ref_rates, ref_accel, _ = drive_ref
        # the drive rates the laws see follow velocity_source too: filtered J v when differenced
        meas_rates = rates if est.velocity_from_rates else est.jacobian @ est.velocity
        if missing:
            # a drive without a reading is seen at the model's angle and rate of the estimate
            if est.drive_angles is not None:
                phi = est.drive_angles
            if est.velocity_from_rates and not np.isfinite(rates).all():
                meas_rates = np.where(np.isfinite(rates), rates, est.jacobian @ est.velocity)
        follower, t_now = self.follower, stamp
        inp = ControlInput(
            time=stamp, period=self.settings.period, pose=est.pose, velocity=est.velocity,
            drive_angles=phi, drive_rates=meas_rates, jacobian=est.jacobian,
            ref_pose=ref.pose, ref_velocity=ref.velocity, ref_acceleration=ref.acceleration,
            preview=lambda steps, step_period: follower.preview(t_now, steps, step_period),
            ref_drive_angles=ref_angles, ref_drive_rates=ref_rates, ref_drive_accelerations=ref_accel,
            torque_limit=self.strategy_limit(),
        )
        if self._estopped:
            self.counters["estop_steps"] += 1
            # keep the strategy ready to start from zero torque when reset
            self._needs_reset = True
            self.last_command = np.zeros(4)
            out = StepOutput(np.zeros(4), ESTOP, np.zeros(4, dtype=bool), est, ref,
                             _time.perf_counter() - start, "emergency stop: zero torque until reset")
            self._last_output = out
            return out
        if self._needs_reset:
            self.strategy.reset(inp, self.last_command)
            self._needs_reset = False
        u = np.asarray(self.strategy.step(inp), dtype=float).reshape(4)
        limit = inp.torque_limit
        sat = getattr(self.strategy, "saturated", None)
        sat = np.abs(u) >= limit * (1 - 1e-9) if sat is None else np.asarray(sat, dtype=bool)
        u = np.minimum(np.maximum(u, -limit), limit)
        if not np.isfinite(u).all():
            self.counters["nonfinite_torque"] += 1
            self._needs_reset = True
            self.last_command = np.zeros(4)
            out = StepOutput(np.zeros(4), NONFINITE, np.zeros(4, dtype=bool), est, ref,
                             _time.perf_counter() - start, f"the {self.settings.strategy} law gave torques "
                             f"{u.tolist()}: zero torque, the strategy restarts")
            self._last_output = out
            return out
        res = getattr(self.strategy, "resolution", None)
        if res is not None and not res.feasible and res.message:
            self.counters["resolution_infeasible"] += 1
            messages.append(res.message)
        if sat.any():
            self.counters["saturated_steps"] += 1
        self.counters["steps"] += 1
        self.last_command = u
        elapsed = _time.perf_counter() - start
        self.compute_times.append(elapsed)
        out = StepOutput(u.copy(), OK, sat, est, ref, elapsed, "; ".join(messages))
        self._last_output = out
        return out

    def strategy_limit(self) -> np.ndarray:
        """The drive limit in force (4,) [N m]: the settings' or the robot file's."""
        s = self.settings
        key = (s.torque_limit, id(self.model))
        if getattr(self, "_limit_key", None) != key:
            self._limit_key = key
            self._limit = (self.model.drives.torque_limit if s.torque_limit is None
                           else np.full(4, float(s.torque_limit)))
        return self._limit
