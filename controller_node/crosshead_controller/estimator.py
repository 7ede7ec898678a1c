"""State estimation from the drive encoders: pose, velocity and a health signal.

The pose is the forward kinematics of the encoder readings with the controller's model,
warm-started from the previous pose (a cold start searches the workspace at power-up, after
a reset or when the warm start fails). On a redundant robot (the Crosshead: four readings,
three DOF) the FK residual per leg (the mechanism's ``leg_residuals``) measures the
readings' inconsistency: a few micrometres from geometric errors of the model, much more for
a failing encoder. Without redundancy it is zero.

Velocity: least squares on phi_dot = J q_dot from the drives' reported rates, or (rates
absent, fewer than the task's degrees of freedom of them, or ``velocity_source="differenced"``)
a first-order low-pass filter of the differenced FK poses.

Missing readings: a NaN position or rate is "no reading from that drive" (an encoder
dropout). As long as as many encoders as degrees of freedom report, they fix the pose: the
Gauss-Newton solution of the drive equations phi_i = IK_i(q) of the reporting drives,
warm-started like the full solve, and the velocity comes from the remaining rates. With
fewer there is no pose (``MissingReadingsError``).

Switching encoders (``switch_time`` > 0): the FK of another set of encoders differs from the
last one by the model's geometry error seen through them (up to a few tenths of a millimetre
on the Crosshead's nominal model), so when the set of reporting encoders changes (an encoder
left out or missing, or back) the pose would step by that much, and a control law answers a
step in its measured pose with a transient. Instead the estimate carries the offset between
the last estimate and the new set's FK at the last readings (the geometric difference alone,
none of the motion), and lets it decay to zero over ``switch_time`` along the quintic
1 - 10 s^3 + 15 s^4 - 6 s^5 (s the elapsed share of ``switch_time``): its rate and
acceleration start and end at zero, so the estimate's position, velocity and acceleration
stay continuous, and a law with a bandwidth well above 1 / switch_time follows it without
overshoot. The velocity carries the offset's rate (with rates: added to their least squares;
differenced: the differences are of the blended poses). After ``switch_time`` the estimate is
the new set's FK again. ``Estimate.measured`` keeps the readings' own FK meanwhile.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crosshead_model import kernels
from crosshead_model.errors import ForwardKinematicsError
from crosshead_model.mechanism import mechanism_of, subset_pose

VELOCITY_SOURCES = ("rates", "differenced")

#: A warm start that moved less than this [m, scaled by the mechanism's task_scale] from the
#: previous pose cannot have switched assembly mode (that needs a leg through a singularity),
#: so the fast solver's answer is taken without the slower mode check of the full FK.
_SMALL_STEP = 2e-3
#: A warm start whose position jumped more than this in one sample found another solution
#: branch [m, over the task coordinates that are lengths].
_BRANCH_JUMP = 0.05


def _solve_spd(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a^-1 b for a small symmetric positive definite a (compiled for 3x3)."""
    if a.shape == (3, 3):
        kernels.solve3_spd(a, b, out)
    else:
        out[:] = np.linalg.solve(a, b)


class MissingReadingsError(ForwardKinematicsError):
    """Fewer than three encoders report: the pose cannot be estimated."""


@dataclass(frozen=True)
class Estimate:
    """The platform state estimated at one sample.

    Attributes:
        pose: (m,) task coordinates. velocity: (m,) their rates.
        jacobian: J (n, m) of the model at ``pose``.
        residual: FK residual per leg (n,) [m]; ``residual_norm`` its norm.
        cold_start: this sample needed a cold start.
        velocity_from_rates: the velocity came from the drive rates (else from differences).
        drive_angles: the encoder readings (n,) with a missing one replaced by the model's
            drive position at ``pose``; None when all reported.
        missing: (n,) bool, the drives whose position reading was missing (None: none was).
        measured: while an encoder switch is blended in, the FK of the readings alone (``pose``
            carries the decaying offset); None otherwise (it is ``pose``).
    """

    pose: np.ndarray
    velocity: np.ndarray
    jacobian: np.ndarray
    residual: np.ndarray
    cold_start: bool
    velocity_from_rates: bool
    drive_angles: np.ndarray | None = None
    missing: np.ndarray | None = None
    measured: np.ndarray | None = None

    @property
    def residual_norm(self) -> float:
        r = self.residual
        return float(np.sqrt(r @ r))


class StateEstimator:
    """Pose and velocity of the platform from encoder readings.

    Args:
        model: the controller's robot model (nominal or calibrated), of any mechanism.
        velocity_source: "rates" (least squares on the drive rates, falling back to
            differences when a rate is NaN) or "differenced".
        filter_time_constant: of the low-pass filter on differenced poses [s] (0: none).
        switch_time: over this time [s] the step of the pose between two sets of encoders
            decays to zero when the set of reporting encoders changes (0: the new set's FK at
            once).
    """

    def __init__(self, model, *, velocity_source: str = "rates",
                 filter_time_constant: float = 0.004, switch_time: float = 0.0):
        if velocity_source not in VELOCITY_SOURCES:
            raise ValueError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, "
                             f"got {velocity_source!r}")
        if not np.isfinite(filter_time_constant) or filter_time_constant < 0:
            raise ValueError(f"filter_time_constant must be >= 0 [s], got {filter_time_constant}")
        self.velocity_source = velocity_source
        if not np.isfinite(switch_time) or switch_time < 0:
            raise ValueError(f"switch_time must be >= 0 [s], got {switch_time}")
        self.filter_time_constant = float(filter_time_constant)
        self.switch_time = float(switch_time)
        self.cold_starts = 0
        self.set_model(model)
        mech = self.mechanism
        self._small_step = _SMALL_STEP / np.asarray(mech.task_scale)
        self._lengths = np.array([c.unit == "m" for c in mech.task])
        self._fk_pose = np.empty(mech.num_task)
        self._fk_resid = np.empty(mech.num_drives)
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next update cold-starts the forward kinematics."""
        self._pose: np.ndarray | None = None
        self._time: float | None = None
        self._velocity = np.zeros(self.mechanism.num_task)
        self._published: np.ndarray | None = None   # the last estimate (the blended pose)
        self._readings: np.ndarray | None = None    # the last readings (NaN: missing)
        self._offset: np.ndarray | None = None      # the offset at the switch ...
        self._offset_time = 0.0                     # ... measured at this stamp

    def set_model(self, model) -> None:
        """Use another geometry from the next update on (the warm start stays valid)."""
        self.model = model
        self.mechanism = mechanism_of(model)
        self._data = self.mechanism.create_data(model)

    @property
    def pose(self) -> np.ndarray | None:
        """The last estimated pose (m,), None before the first update."""
        return None if self._published is None else self._published.copy()

    def update(self, time: float, positions: np.ndarray, velocities: np.ndarray | None = None) -> Estimate:
        """Estimate the state from one sample.

        Args:
            time: the sample's stamp [s].
            positions: encoder readings (n,); NaN = no reading from that drive.
            velocities: drive rates (n,), or None / NaN entries when absent.

        Raises:
            MissingReadingsError: fewer encoders report than the task has degrees of freedom.
            ForwardKinematicsError: no pose in the robot's assembly mode matches the readings.
        """
        mech = self.mechanism
        dof = mech.num_task
        phi = np.asarray(positions, dtype=float)
        present = np.isfinite(phi)
        if present.all():
            pose, resid, cold = self._full_pose(phi)
        elif present.sum() >= dof:
            pose, resid, cold = self._partial_pose(phi, present)
        else:
            missing = ", ".join(mech.drive_names[i] for i in np.flatnonzero(~present))
            raise MissingReadingsError(f"only {int(present.sum())} of {mech.num_drives} encoders report "
                                       f"({missing} missing): the pose cannot be estimated")
        if cold:
            self.cold_starts += 1
            self._offset = None
        elif self.switch_time > 0 and self._readings is not None and not np.array_equal(
                present, np.isfinite(self._readings)):
            self._start_blend(time, present, pose)
        offset, offset_rate = self._blend(time)
        measured = pose
        if offset is not None:
            pose = pose + offset
        data = self._data
        if not mech.kinematics_into(self.model, data, pose):
            raise ForwardKinematicsError(f"forward kinematics gave an unreachable pose {pose.tolist()}")
        jac = data.jacobian.copy()
        rate_ok = None if velocities is None else np.isfinite(velocities)
        use_rates = self.velocity_source == "rates" and rate_ok is not None and rate_ok.sum() >= dof
        if use_rates and rate_ok.all():
            rates = np.asarray(velocities, dtype=float)
            vel = np.empty(dof)
            _solve_spd(jac.T @ jac, jac.T @ rates, vel)
        elif use_rates:
            # some rates missing: the least squares of the remaining rows (exact for dof rows)
            rows = jac[rate_ok]
            vel = np.empty(dof)
            _solve_spd(rows.T @ rows, rows.T @ np.asarray(velocities, dtype=float)[rate_ok], vel)
        elif self._published is None or self._time is None or time <= self._time:
            vel = np.zeros(dof) if cold else self._velocity
        else:
            dt = time - self._time
            raw = (pose - self._published) / dt
            alpha = dt / (dt + self.filter_time_constant)
            vel = self._velocity + alpha * (raw - self._velocity)
        if offset_rate is not None and use_rates:
            vel = vel + offset_rate
        self._pose = measured
        self._published = pose
        self._readings = phi.copy() if self.switch_time > 0 else None
        self._time = float(time)
        self._velocity = vel
        fk = None if offset is None else measured.copy()
        if present.all():
            return Estimate(pose.copy(), vel.copy(), jac, resid, cold, bool(use_rates), measured=fk)
        filled = np.where(present, phi, data.drive_positions)
        return Estimate(pose.copy(), vel.copy(), jac, resid, cold, bool(use_rates), filled, ~present, fk)

    def _start_blend(self, time: float, present: np.ndarray, pose: np.ndarray) -> None:
        """The set of reporting encoders changed: the offset of the last estimate from the new
        set's FK, both at the last readings where they allow it (else the new FK now against
        the last estimate moved on by its velocity)."""
        assert self._readings is not None and self._published is not None and self._pose is not None
        before = self._readings
        fk = None
        if np.isfinite(before[present]).all():
            if present.all():
                ok = self.mechanism.forward_kinematics_warm(self.model, before, self._pose, self._fk_pose,
                                                            self._fk_resid)
                fk = self._fk_pose.copy() if ok else None
            else:
                fk = self._solve_reporting(before, present, self._pose)
        assert self._time is not None
        if fk is not None and (np.abs(fk - self._pose) < self._small_step).all():
            self._offset, self._offset_time = self._published - fk, self._time
        else:
            self._offset = self._published + self._velocity * max(0.0, time - self._time) - pose
            self._offset_time = float(time)

    def _blend(self, time: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The switch offset at ``time`` and its rate; (None, None) when none is left."""
        if self._offset is None:
            return None, None
        s = (time - self._offset_time) / self.switch_time
        if s >= 1.0:
            self._offset = None
            return None, None
        s = max(s, 0.0)
        weight = 1.0 - s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)
        rate = -30.0 * s * s * (1.0 - s) ** 2 / self.switch_time
        return self._offset * weight, self._offset * rate

    def _jumped(self, pose: np.ndarray) -> bool:
        """The position moved more than a sample can move it: another solution branch."""
        assert self._pose is not None
        return bool(np.linalg.norm((pose - self._pose)[self._lengths]) > _BRANCH_JUMP)

    def _full_pose(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """FK of all readings (least squares when redundant): (pose, residual per leg, cold start)."""
        mech, model = self.mechanism, self.model
        cold = self._pose is None
        if not cold:
            ok = mech.forward_kinematics_warm(model, phi, self._pose, self._fk_pose, self._fk_resid)
            if ok and (np.abs(self._fk_pose - self._pose) < self._small_step).all():
                return self._fk_pose.copy(), self._fk_resid.copy(), False
        fk = mech.forward_kinematics(model, phi, guess=self._pose)
        if not cold and self._jumped(fk.pose):
            fk = mech.forward_kinematics(model, phi)
            cold = True
        return fk.pose, fk.residual, cold

    def _partial_pose(self, phi: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The pose the reporting encoders fix: (pose, residual per leg, cold start).

        The residual is each reporting leg's loop-closure error at the solution (zero up to
        the tolerance when exactly dof encoders report), 0 for the missing ones.
        """
        cold = self._pose is None
        pose = None if cold else self._solve_reporting(phi, present, self._pose)
        if pose is not None and not (np.abs(pose - self._pose) < self._small_step).all() and self._jumped(pose):
            pose = None         # another solution branch: search like a cold start
        if pose is None:
            cold = True
            found = [q for q in (self._solve_reporting(phi, present, start)
                                 for start in self.mechanism.cold_start_poses(self.model)) if q is not None]
            if not found:
                raise ForwardKinematicsError(
                    f"no pose in the robot's assembly mode matches the drive positions {np.round(phi, 6).tolist()} "
                    f"of the {int(present.sum())} reporting encoders")
            ref = self.mechanism.home_pose(self.model) if self._pose is None else self._pose
            pose = min(found, key=lambda q: float(np.linalg.norm((q - ref)[self._lengths])))
        resid = self.mechanism.leg_residuals(self.model, np.where(present, phi, np.nan), pose)
        return pose, resid, cold

    def _solve_reporting(self, phi: np.ndarray, present: np.ndarray, start: np.ndarray) -> np.ndarray | None:
        """Gauss-Newton on phi_i = IK_i(q) over the reporting drives; None if it does not converge."""
        return subset_pose(self.mechanism, self.model, self._data, phi, present, start)
