"""The controller core: encoder readings and a reference in, four torques out, one call a step.

Plain Python (no rclpy): the node, the in-process harness and the benchmarks all drive the
same ``Controller.step(stamp, positions, velocities)``. Time is the stamp of the state being
answered (DESIGN §3), never a clock.

Per step: validate the sample; apply settings, strategy or geometry changes requested since
the last step (bumpless: the new strategy, or the old one on a new model, is reset from the
last command; a geometry may wait for its apply time); estimate the state (a NaN reading is a
missing one: three encoders still give the pose, fewer give zero torque); sample the reference
(IK set-points for drive-space laws); run the strategy, which returns a ``StrategyResult``
(torques, saturated drives, the redundancy resolution used, its own counts and figures);
saturate (the strategies saturate with anti-windup; the core clips once more, and a
non-finite torque becomes zero torque, counted). The result goes out in ``StepOutput`` and
into a tally per strategy over the run (``Controller.strategy_diagnostics``). An emergency
stop gives zero torque until ``reset``.

Faults (``fault_monitor``, setting ``fault_detection``): the monitor checks the raw sample
before the estimate (an encoder it names is a missing reading from that step on) and the
estimate before the law (a drive it names is commanded zero from that step on and the
strategy distributes the platform force over the others, ``set_failed_drives``); it never
changes a step before it names a fault. A fault beyond the redundancy, or one it cannot
isolate, has the working drives brake the platform (status ``braking``), then gives zero
torque with status ``fault`` until ``clear_faults``. ``faults`` lists
what was declared. A locked drive (its arm held by a brake) leaves the platform two degrees
of freedom, so no path of three can be followed: the controller stops it (``locked_stop``),
decelerating from the estimated pose and velocity along the direction it was moving (which
the locked leg allows) within a share of the torque limits, and holds the pose it stops at
with the other three drives; trajectories are not followed until ``clear_faults``.

Settings are checked in one place, ``crosshead_controller.settings`` (``ControllerSettings``
lives there and is re-exported here).
"""
from __future__ import annotations

import dataclasses
import time as _time
from collections import deque
from dataclasses import dataclass

import numpy as np

from crosshead_model.errors import ForwardKinematicsError
from crosshead_model.mechanism import mechanism_of
from crosshead_model.trajectory import Trajectory

from .errors import InputError, SettingsError
from .estimator import Estimate, MissingReadingsError, StateEstimator
from .fault_monitor import Fault, FaultMonitor
from .reference import Reference, ReferenceFollower
from .settings import ControllerSettings
from .strategy import ControlInput, Figure, Strategy, StrategyResult, StrategyTally

__all__ = ["Controller", "ControllerSettings", "StepOutput"]

#: Step statuses.
OK, REPEATED, ESTOP, INVALID, STALE, FK_FAILED = "ok", "repeated", "estop", "invalid", "stale", "fk_failed"
NO_POSE, NONFINITE = "no_pose", "nonfinite_torque"
#: When the set of encoders the pose comes from changes (one left out after a fault, a reading
#: missing or back), the step between the two sets' FK decays over this time [s] (see
#: ``StateEstimator``): long against the laws' time constants (idc and GPC settle within
#: about 20 ms), so they follow it without a transient, short against the trajectory.
ENCODER_SWITCH_TIME = 0.1
#: A fault the redundancy does not cover, or one that cannot be isolated: zero torque until
#: ``clear_faults`` (the node takes it through error processing).
FAULT = "fault"
#: Before that zero torque, while a pose is known, the drives still working brake the platform
#: (``braking``): damping on their rates, which fall with the time constant ``BRAKE_TAU`` [s],
#: each torque within ``STOP_TORQUE_SHARE`` of its limit, until every drive is slower than
#: ``BRAKE_REST_SHARE`` of the fastest one's rate when braking began (the platform is at rest)
#: or ``BRAKE_TIME`` [s] has passed.
#: Damping on the drives' own rates only takes energy out, whatever the lost drives do, so it
#: needs no path the platform may no longer be able to follow.
BRAKING = "braking"
BRAKE_TAU, BRAKE_REST_SHARE, BRAKE_TIME = 0.02, 0.02, 0.5
#: A stop for a locked drive: the peak of its deceleration asks at most this share of the
#: torque limit of the remaining drives (the rest is the feedback's), and lasts at least
#: ``STOP_MIN_TIME`` [s] (a slow platform is not jerked to rest).
STOP_TORQUE_SHARE, STOP_MIN_TIME = 0.4, 0.02
#: The stop's velocity falls as the quintic Hermite between (v0, a = 0) and (0, 0) with the
#: travel v0 T / 2: its peak deceleration is this times v0 / T.
STOP_PEAK = 1.5
#: Stamps are whole nanoseconds, and sec + nanosec * 1e-9 may land just below the decimal
#: time it stands for: an apply time is reached within half a nanosecond.
STAMP_TOLERANCE = 0.5e-9


@dataclass(frozen=True)
class StepOutput:
    """What one controller step produced.

    Attributes:
        torques: (n,) drive efforts [N m or N], within the limit (zero on estop, invalid or stale input).
        status: one of ok, repeated (same stamp as the last step: the last command again),
            estop, invalid, stale (stamp older than the last), fk_failed, no_pose (fewer
            than three encoders report), nonfinite_torque (the law gave NaN or inf: zero
            torque instead), braking (a fault beyond the redundancy or not isolable: the
            working drives damp the motion), fault (after braking: zero torque until
            ``clear_faults``).
        saturated: (n,) bool, drives at the limit in this step.
        estimate: the state estimate (None when the input was refused).
        reference: the reference used (None when the step did not run the law).
        compute_time: wall time of the step [s] (for the benchmarks and diagnostics only).
        message: what went wrong or what the step noted (clamped reference, antibacklash
            infeasible, ...), empty when nothing.
        strategy_result: what the strategy's step returned (None when the law did not run:
            refused input, estop, no pose); its torques are the law's, before the core's
            last clip.
    """

    torques: np.ndarray
    status: str
    saturated: np.ndarray
    estimate: Estimate | None
    reference: Reference | None
    compute_time: float
    message: str = ""
    strategy_result: StrategyResult | None = None


class Controller:
    """One robot's controller.

    Args:
        model: the robot the controller believes in (nominal or calibrated file), of any
            registered mechanism; sizes and names come from its mechanism.
        settings: validated on construction.
        window: number of steps the compute-time statistics cover.

    Raises:
        SettingsError: invalid settings.
    """

    def __init__(self, model, settings: ControllerSettings | None = None, *, window: int = 1000):
        self.mechanism = mech = mechanism_of(model)
        self.settings = ControllerSettings.for_mechanism(mech) if settings is None else settings
        self.model = model
        self._n = mech.num_drives
        self.strategy = self.settings.validate(model)
        self.estimator = StateEstimator(model, velocity_source=self.settings.velocity_source,
                                        filter_time_constant=self.settings.velocity_filter_time,
                                        switch_time=ENCODER_SWITCH_TIME)
        self.follower = ReferenceFollower(self.settings.workspace_lower, self.settings.workspace_upper)
        self._pending_settings: tuple[ControllerSettings, Strategy] | None = None
        self._pending_model = None
        self._pending_apply_time = 0.0
        self._needs_reset = False
        self._estopped = False
        self._reset_hold = False
        self._last_stamp: float | None = None
        self._last_answered: float | None = None
        self._last_output: StepOutput | None = None
        self.last_command = np.zeros(self._n)
        self._last_ref_drive = None
        self._ref_data = mech.create_data(model)
        self.compute_times: deque[float] = deque(maxlen=int(window))
        self.counters = {"steps": 0, "invalid": 0, "stale": 0, "repeated": 0, "fk_failed": 0,
                         "saturated_steps": 0, "clamped": 0, "unreachable_reference": 0,
                         "resolution_infeasible": 0, "estop_steps": 0, "missing_readings": 0, "no_pose": 0,
                         "nonfinite_torque": 0, "late_geometry_applies": 0, "locked_stops": 0, "brakes": 0,
                         "brake_steps": 0, "trajectories_not_followed": 0}
        self.tallies: dict[str, StrategyTally] = {}
        self.last_residual = np.nan
        self._note = ""
        self.monitor = FaultMonitor(model, self.settings.period) if self.settings.fault_detection else None
        self._failed_applied = np.zeros(self._n, dtype=bool)
        self._drive_faults = 0          # failed drives handed to the strategy
        self._masked_strategy = None
        self._braking: tuple | None = None            # the brake after a fatal fault, until clear_faults
        self.locked_stop: Trajectory | None = None    # the stop after a locked drive, until clear_faults
        self._stop_data = None

    # -- requests (applied between two steps) -------------------------------------------------------
    def configure(self, settings: ControllerSettings) -> None:
        """Validate new settings now; apply them before the next step (bumpless).

        Raises:
            SettingsError: nothing changes.
        """
        strategy = settings.validate(self.model)
        self._pending_settings = (settings, strategy)

    def set_geometry(self, geometry, apply_time: float = 0.0) -> bool:
        """:meth:`set_model` with the model's geometry replaced (a model with a ``geometry``)."""
        return self.set_model(self.model.with_geometry(geometry), apply_time)

    def set_model(self, model, apply_time: float = 0.0) -> bool:
        """Swap the model (a new geometry) between two steps; error states are re-initialised.

        Args:
            model: the new model, of the same mechanism (validated by its constructor).
            apply_time: sim time [s]: the swap happens before the first step whose stamp is
                at or after it. 0 (or a time the last answered state already reached): before
                the next step. A newer request replaces a pending one.

        Returns:
            True when ``apply_time`` > 0 had already passed (the swap is then at the next step
            and counted in ``counters["late_geometry_applies"]``: such a run is not
            reproducible).
        """
        if mechanism_of(model) is not self.mechanism:
            raise SettingsError(f"the controller runs a {self.mechanism.name} model, got a {mechanism_of(model).name}")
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
            InputError: the queue is full of trajectories that start later, or the controller
                holds after a locked drive until ``clear_faults`` (nothing changes; counted in
                ``counters["trajectories_not_followed"]``).
        """
        if self.locked_stop is not None:
            self.counters["trajectories_not_followed"] += 1
            raise InputError(f"trajectory starting at {trajectory.start_time:.6f} s not followed: holding after a "
                             "locked drive until the faults are cleared (configure the controller again)")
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

    def strategy_diagnostics(self) -> dict[str, Figure]:
        """What the strategies reported over the run, flat, for ``/diagnostics`` as it is.

        Keys ``<strategy>.<name>`` for every strategy that has stepped (a switch keeps the
        totals of the others): ``steps``; ``resolution``, the redundancy resolution of its
        last step; ``resolution_fallbacks``, steps whose configured resolution fell back;
        the strategy's counts summed over the run and its figures of the last step that
        reported each (see the strategy's ``step``). Values are int, float or str (a
        ``KeyValue`` takes ``str(value)``).
        """
        out: dict[str, Figure] = {}
        for name, tally in self.tallies.items():
            out.update(tally.as_dict(f"{name}."))
        return out

    def compute_time_percentiles(self) -> tuple[float, float]:
        """(p50, p99) of the step compute time over the window [s] (NaN before any step)."""
        if not self.compute_times:
            return np.nan, np.nan
        p50, p99 = np.percentile(np.fromiter(self.compute_times, float), [50, 99])
        return float(p50), float(p99)

    # -- the step -------------------------------------------------------------------------------------
    def _refuse(self, status: str, message: str, start: float, estimate: Estimate | None = None) -> StepOutput:
        self.counters[status] = self.counters.get(status, 0) + 1
        out = StepOutput(np.zeros(self._n), status, np.zeros(self._n, dtype=bool), estimate, None,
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
                self._ref_data = self.mechanism.create_data(model)
                self._stop_data = None          # it packs the geometry too
                if self.monitor is not None:
                    self.monitor.set_model(model)       # the latched faults stay
        if self._pending_settings is not None:
            settings, strategy = self._pending_settings
            self._pending_settings = None
            if (settings.velocity_source, settings.velocity_filter_time) != (
                    self.settings.velocity_source, self.settings.velocity_filter_time):
                self.estimator.velocity_source = settings.velocity_source
                self.estimator.filter_time_constant = settings.velocity_filter_time
            self.follower.set_limits(settings.workspace_lower, settings.workspace_upper)
            if not settings.fault_detection:
                self.monitor = None
                self._failed_applied = np.zeros(self._n, dtype=bool)
                self._drive_faults = 0
                self._masked_strategy = None
            elif self.monitor is None:
                self.monitor = FaultMonitor(self.model, settings.period)
            elif settings.period != self.settings.period:
                self.monitor.set_period(settings.period)
            self.settings = settings
            self.strategy = strategy
            self._needs_reset = True

    def _reference_drive_space(self, ref: Reference) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """IK set-point, its rates and accelerations, and J at the reference; None if unreachable."""
        data = self._ref_data
        if not self.mechanism.kinematics_into(self.model, data, ref.pose, ref.velocity):
            return None
        jac = data.jacobian.copy()
        rates = jac @ ref.velocity
        accel = jac @ ref.acceleration + data.jdot_qdot
        return data.drive_positions.copy(), rates, accel, jac

    def step(self, stamp: float, positions, velocities=None, efforts=None) -> StepOutput:
        """Answer one joint state.

        Args:
            stamp: the state's stamp [s] (sim time): the controller's "now".
            positions: encoder readings (n,); a NaN entry is a missing reading (as many
                encoders as degrees of freedom still give the pose, fewer give ``no_pose``).
            velocities: drive rates (n,); None or NaN entries when not reported.
            efforts: the efforts the drives report having applied over the last period (n,)
                [N m or N], None when the message has none; only the fault monitor reads
                them (a wrong size or NaN entries count as none).

        Returns:
            A :class:`StepOutput`; never raises for bad input (it is refused with zero torque).
        """
        start = _time.perf_counter()
        n = self._n
        try:
            phi = np.asarray(positions, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return self._refuse(INVALID, f"positions must be {n} numbers, got {positions!r}", start)
        if phi.shape != (n,) or np.isinf(phi).any():
            return self._refuse(INVALID, f"positions must be {n} numbers, finite or NaN (no reading), "
                                         f"got {phi.tolist()}", start)
        rates = None
        if velocities is not None:
            try:
                rates = np.asarray(velocities, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                rates = None
            if rates is not None and (rates.shape != (n,) or np.isinf(rates).any()):
                return self._refuse(INVALID, f"velocities must be {n} numbers, finite or NaN (no reading), "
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
        monitor = self.monitor
        excluded = None
        reported = _efforts(efforts, n)
        if monitor is not None:
            monitor.check_encoders(stamp, phi, rates, reported)
            if monitor.encoder_faults:
                # a faulty encoder is a missing reading from its isolation on
                excluded = monitor.excluded_encoders
                phi = np.where(excluded, np.nan, phi)
                rates = None if rates is None else np.where(excluded, np.nan, rates)
        try:
            est = self.estimator.update(stamp, phi, rates)
        except MissingReadingsError as exc:
            # the warm start stays: the pose is found again when the readings return
            self._needs_reset = True
            self.last_command = np.zeros(n)
            if monitor is not None:
                monitor.reset()
            out = self._refuse(NO_POSE, f"{exc}: zero torque until they return", start)
            if monitor is None or not monitor.fatal:
                return out
            if self._braking is None:
                # no pose when the fault came: nothing to brake with, now or when readings return
                self._braking = (stamp, np.zeros(n, dtype=bool), np.inf)
            return self._stopped(out)
        except ForwardKinematicsError as exc:
            self.estimator.reset()
            self._needs_reset = True
            if monitor is not None:
                monitor.reset()
            return self._refuse(FK_FAILED, f"{exc}: zero torque", start)
        if monitor is not None:
            monitor.check_drives(stamp, est, reported)
            if monitor.fatal:
                return self._brake(stamp, est, start)
            if self.locked_stop is None and monitor.locked_drives.any():
                self._stop_for_lock(stamp, est, phi)
        self.last_residual = est.residual_norm
        self._last_stamp = stamp
        if self.follower.holding_pose is None or self._reset_hold:
            self.follower.hold(est.pose, drop_before=stamp if self._reset_hold else None)
            self._reset_hold = False
        self.follower.prune(stamp)
        ref = self.follower.sample(stamp)
        messages = [self._note] if self._note else []
        if est.missing is not None:
            names = self.mechanism.drive_names
            silent = est.missing if excluded is None else est.missing & ~excluded
            if silent.any():
                messages.append(f"no reading from {', '.join(names[i] for i in np.flatnonzero(silent))}: "
                                "pose from the other encoders")
            if excluded is not None:
                messages.append(f"encoder fault on {', '.join(names[i] for i in np.flatnonzero(excluded))}: "
                                "pose from the other encoders")
        if ref.was_clamped:
            self.counters["clamped"] += 1
            messages.append(f"reference clamped to the soft workspace limits on axes "
                            f"{[a for a, c in zip(self.mechanism.task_names, ref.clamped) if c]}")
        drive_ref = self._reference_drive_space(ref)
        if drive_ref is None:
            self.counters["unreachable_reference"] += 1
            messages.append(f"reference {np.round(ref.pose, 5).tolist()} is unreachable: holding the last one")
            if self._last_ref_drive is None:
                m = self.mechanism.num_task
                ref = Reference(est.pose, np.zeros(m), np.zeros(m), np.zeros(m, dtype=bool))
                drive_ref = self._reference_drive_space(ref)
            else:
                ref, drive_ref = self._last_ref_drive
        else:
            self._last_ref_drive = (ref, drive_ref)
        ref_angles, ref_rates, ref_accel, _ = drive_ref
        # the drive rates the laws see follow velocity_source too: filtered J v when differenced
        meas_rates = rates if est.velocity_from_rates else est.jacobian @ est.velocity
        if missing or excluded is not None:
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
            self.last_command = np.zeros(n)
            if monitor is not None:
                monitor.record_command(self.last_command, est)
            out = StepOutput(np.zeros(n), ESTOP, np.zeros(n, dtype=bool), est, ref,
                             _time.perf_counter() - start, "emergency stop: zero torque until reset")
            self._last_output = out
            return out
        if monitor is not None and (monitor.drive_faults != self._drive_faults or (
                self._drive_faults and self._masked_strategy is not self.strategy)):
            self._apply_drive_faults(messages)
        if self._needs_reset:
            self.strategy.reset(inp, self.last_command)
            self._needs_reset = False
        result = self.strategy.step(inp)
        tally = self.tallies.get(self.settings.strategy)
        if tally is None:
            tally = self.tallies[self.settings.strategy] = StrategyTally()
        tally.add(result)
        u = np.asarray(result.torques, dtype=float).reshape(n)
        limit = inp.torque_limit
        sat = np.asarray(result.saturated, dtype=bool)
        u = np.minimum(np.maximum(u, -limit), limit)
        if self._drive_faults:
            # whatever the law: a failed drive is commanded nothing
            u = np.where(self._failed_applied, 0.0, u)
        if not np.isfinite(u).all():
            self.counters["nonfinite_torque"] += 1
            self._needs_reset = True
            self.last_command = np.zeros(n)
            if monitor is not None:
                monitor.record_command(self.last_command, est)
            out = StepOutput(np.zeros(n), NONFINITE, np.zeros(n, dtype=bool), est, ref,
                             _time.perf_counter() - start, f"the {self.settings.strategy} law gave torques "
                             f"{u.tolist()}: zero torque, the strategy restarts", result)
            self._last_output = out
            return out
        if result.message:
            self.counters["resolution_infeasible"] += 1
            messages.append(result.message)
        if sat.any():
            self.counters["saturated_steps"] += 1
        self.counters["steps"] += 1
        self.last_command = u
        if monitor is not None:
            monitor.record_command(u, est, ref_angles)
        elapsed = _time.perf_counter() - start
        self.compute_times.append(elapsed)
        out = StepOutput(u.copy(), OK, sat, est, ref, elapsed, "; ".join(messages), result)
        self._last_output = out
        return out

    # -- faults ---------------------------------------------------------------------------------------
    @property
    def faults(self) -> list[Fault]:
        """The faults the monitor declared, in order (kind, drive, time detected, residual, ...);
        empty without a monitor (``fault_detection`` off)."""
        return [] if self.monitor is None else list(self.monitor.faults)

    def clear_faults(self) -> None:
        """Forget the declared faults and their accommodation (the operator's restart): every
        encoder and drive is trusted again, the strategy restarts from its last command."""
        if self.monitor is not None:
            self.monitor.clear()
        if self._drive_faults:
            self._failed_applied = np.zeros(self._n, dtype=bool)
            self._drive_faults = 0
            self._set_strategy_drives()
            self._needs_reset = True
        self._braking = None
        if self.locked_stop is not None:
            # the stop is over: hold the pose of the next step, then follow what comes
            self.locked_stop = None
            self._reset_hold = True

    def _stop_for_lock(self, stamp: float, est: Estimate, readings: np.ndarray) -> None:
        """Replace the reference by a stop from the estimated pose and velocity: the velocity
        falls to zero along the direction of motion, its peak deceleration within
        ``STOP_TORQUE_SHARE`` of the limit of the remaining drives, then the pose it reached is
        held. The velocity and the end pose are projected on the set the locked legs allow
        (their IK at the angles they read; the smallest change in ``task_scale`` units), so
        neither the stop nor the hold pushes against a brake. Queued trajectories are
        dropped."""
        mech = self.mechanism
        pose, velocity = np.asarray(est.pose, dtype=float), np.asarray(est.velocity, dtype=float)
        d = self._stop_dynamics()
        locked = self.monitor.locked_drives & np.isfinite(readings)
        weight = 1.0 / np.asarray(mech.task_scale, dtype=float) ** 2

        def onto_lock(x: np.ndarray, rows: np.ndarray, miss: np.ndarray) -> np.ndarray:
            """x - W^-1 A^T (A W^-1 A^T)^-1 miss for the locked rows A of the Jacobian."""
            a = rows[locked]
            if not a.size:
                return x
            return x - weight * (a.T @ np.linalg.solve((a * weight) @ a.T, miss[locked]))

        duration = STOP_MIN_TIME
        working = ~self.monitor.failed_drives
        # J and M depend on the pose alone: one evaluation serves the projected velocity too
        known = mech.dynamics_into(self.model, d, pose, velocity)
        if known:
            velocity = onto_lock(velocity, d.jacobian, d.jacobian @ velocity)
        if known and int(working.sum()) == pose.size:
            # the remaining drives' torques for a deceleration of v0 per second: J_r^T u_r = M v0
            try:
                per_second = np.linalg.solve(d.jacobian[working].T, d.mass @ velocity)
            except np.linalg.LinAlgError:
                per_second = np.full(pose.size, np.inf)
            limit = self.strategy_limit()[working]
            need = float(np.max(np.abs(per_second) / limit)) * STOP_PEAK / STOP_TORQUE_SHARE
            duration = max(STOP_MIN_TIME, need) if np.isfinite(need) else 10.0 * STOP_MIN_TIME
        end = pose + 0.5 * duration * velocity
        for _ in range(3):
            if not mech.kinematics_into(self.model, d, end):
                break
            end = onto_lock(end, d.jacobian, d.drive_positions - readings)
        zeros = np.zeros_like(pose)
        stop = Trajectory(stamp, duration, np.stack([pose, end]), np.stack([velocity, zeros]),
                          np.stack([zeros, zeros]))
        self.follower.hold(end, drop_before=np.inf)
        self.follower.add(stop)
        self.locked_stop = stop
        self.counters["locked_stops"] += 1
        names = self.mechanism.drive_names
        locked = ", ".join(names[i] for i in np.flatnonzero(self.monitor.locked_drives))
        self._note = (f"{locked} locked at t = {stamp:.3f} s: controlled stop in {duration * 1e3:.0f} ms to "
                      f"{np.round(end, 5).tolist()}, holding; trajectories are not followed until the faults are "
                      "cleared")

    def _brake(self, stamp: float, est: Estimate, start: float) -> StepOutput:
        """Damp the motion with the drives still working (``BRAKING``), then zero torque
        (``FAULT``): u_w = -pinv(J_w M^-1 J_w^T) J_w v / BRAKE_TAU, the working drives' own
        inertia times their rates over the time constant, so each of their rates falls with
        ``BRAKE_TAU``, and u_w . J_w v <= 0 (energy only goes out). The matrix is symmetric
        positive semidefinite, so scaling u down as a whole to the limit keeps that; u lies in
        the range of J_w, so the drives do not fight."""
        monitor, n = self.monitor, self._n
        rates = est.jacobian @ est.velocity
        if self._braking is None:
            working = ~monitor.failed_drives
            last = monitor.faults[-1] if monitor.faults else None
            if last is not None and last.drive >= 0:
                working[last.drive] = False       # the drive the redundancy could not spare
            self._braking = (stamp, working, BRAKE_REST_SHARE * float(np.max(np.abs(rates))))
            self.counters["brakes"] += 1
            self._note = f"braking with {int(working.sum())} drives" if working.any() else ""
        began, working, rest = self._braking
        d = self._stop_dynamics()
        known = working.any() and self.mechanism.dynamics_into(self.model, d, est.pose, est.velocity)
        if not known or np.all(np.abs(rates) <= rest) or stamp - began >= BRAKE_TIME - 1e-9:
            return self._stopped(self._refuse(FAULT, "", start, est))
        rows = d.jacobian[working]
        inertia = np.linalg.pinv(rows @ np.linalg.solve(d.mass, rows.T), hermitian=True)
        u = np.zeros(n)
        u[working] = -(inertia @ rates[working]) / BRAKE_TAU
        limit = STOP_TORQUE_SHARE * self.strategy_limit()
        scale = float(np.max(np.abs(u) / limit))
        if scale > 1.0:
            u /= scale
        self.counters["brake_steps"] += 1
        self.last_command = u
        message, self._note = self._note, ""
        out = StepOutput(u, BRAKING, np.abs(u) >= limit * (1.0 - 1e-12), est, None,
                         _time.perf_counter() - start, message)
        self._last_output = out
        return out

    def _stop_dynamics(self):
        """The mechanism data the stops evaluate the model into (made at the first stop)."""
        if self._stop_data is None:
            self._stop_data = self.mechanism.create_data(self.model)
        return self._stop_data

    def _stopped(self, out: StepOutput) -> StepOutput:
        """Zero torque for a fault the redundancy does not cover (or that cannot be isolated)."""
        self._needs_reset = True
        self.last_command = np.zeros(self._n)
        out = dataclasses.replace(out, status=FAULT, torques=np.zeros(self._n), message=self.monitor.fatal)
        self._last_output = out
        return out

    def _set_strategy_drives(self) -> None:
        """The failed drives to the strategy (one without ``set_failed_drives`` has its
        failed drives zeroed after its step)."""
        setter = getattr(self.strategy, "set_failed_drives", None)
        if setter is not None:
            setter(self._failed_applied.copy() if self._failed_applied.any() else None)
        self._masked_strategy = self.strategy

    def _apply_drive_faults(self, messages: list[str]) -> None:
        """Hand a newly failed drive to the strategy (and to a strategy switched in since)."""
        failed = self.monitor.failed_drives
        if self.monitor.drive_faults != self._drive_faults:
            self._failed_applied = failed.copy()
            self._drive_faults = self.monitor.drive_faults
            names = self.mechanism.drive_names
            lost = ", ".join(names[i] for i in np.flatnonzero(failed))
            messages.append(f"drive fault on {lost}: the remaining drives carry the platform")
            if self.settings.redundancy in ("antibacklash", "preload"):
                messages.append(f"{self.settings.redundancy} dropped: with {lost} failed the null space is gone")
            self._set_strategy_drives()
        elif self._failed_applied.any() and self._masked_strategy is not self.strategy:
            self._set_strategy_drives()

    def strategy_limit(self) -> np.ndarray:
        """The drive limit in force (n,): the settings' or the robot file's."""
        s = self.settings
        key = (s.torque_limit, id(self.model))
        if getattr(self, "_limit_key", None) != key:
            self._limit_key = key
            self._limit = (self.mechanism.effort_limit(self.model) if s.torque_limit is None
                           else np.full(self._n, float(s.torque_limit)))
        return self._limit


def _efforts(efforts, n: int) -> np.ndarray | None:
    """The reported efforts as (n,) floats, None when absent or not (n,) finite numbers."""
    if efforts is None:
        return None
    try:
        e = np.asarray(efforts, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return e if e.shape == (n,) and np.isfinite(e).all() else None
