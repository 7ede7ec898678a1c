"""State estimation from the four encoders: pose, velocity and a health signal.

The pose is the forward kinematics of the encoder readings with the controller's model,
warm-started from the previous pose (a cold start searches the workspace at power-up, after
a reset or when the warm start fails). Four readings over-determine three DOF; the FK
residual (inner-arm length errors at the least-squares pose) measures their inconsistency:
a few micrometres from geometric errors of the model, much more for a failing encoder.

Velocity: least squares on phi_dot = J q_dot from the drives' reported rates, or (rates
absent, fewer than three of them, or ``velocity_source="differenced"``) a first-order
low-pass filter of the differenced FK poses.

Missing readings: a NaN position or rate is "no reading from that drive" (an encoder
dropout). Three encoders still fix the three DOF: the pose is then the Gauss-Newton solution
of the three drive-angle equations phi_i = IK_i(q) (exact, no redundancy left), warm-started
like the four-encoder solve, and the velocity comes from the remaining rates. With fewer
than three encoders there is no pose (``MissingReadingsError``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crosshead_model import kernels
from crosshead_model.errors import ForwardKinematicsError
from crosshead_model.geometry import RobotModel
from crosshead_model.kinematics import SINGULAR_COS, forward_kinematics, packed_geometry

VELOCITY_SOURCES = ("rates", "differenced")

#: A warm start that moved less than this from the previous pose [m, m, rad] cannot have
#: switched assembly mode (that needs a leg through a singularity), so the compiled solver's
#: answer is taken without the slower mode check of ``forward_kinematics``.
_SMALL_STEP = np.array([2e-3, 2e-3, 2e-2])
_FK_TOLERANCE = 1e-12
_FK_ITERATIONS = 30
#: Starting poses of a three-encoder solve without a previous pose: home first, then a
#: coarse grid of the workspace (the solution nearest home is taken).
_THREE_ENCODER_STARTS = [np.zeros(3)] + [np.array([x, y, r]) for r in (0.0, -0.4, 0.4)
                                         for x in (-0.1, 0.0, 0.1) for y in (-0.1, 0.0, 0.1)]


class MissingReadingsError(ForwardKinematicsError):
    """Fewer than three encoders report: the pose cannot be estimated."""


@dataclass(frozen=True)
class Estimate:
    """The platform state estimated at one sample.

    Attributes:
        pose: (3,) [m, m, rad]. velocity: (3,) [m/s, m/s, rad/s].
        jacobian: J (4, 3) of the model at ``pose``.
        residual: FK residual per leg (4,) [m]; ``residual_norm`` its norm.
        cold_start: this sample needed a cold start.
        velocity_from_rates: the velocity came from the drive rates (else from differences).
        drive_angles: the encoder readings (4,) [rad] with a missing one replaced by the
            model's drive angle at ``pose``; None when all four reported.
        missing: (4,) bool, the drives whose position reading was missing (None: none was).
    """

    pose: np.ndarray
    velocity: np.ndarray
    jacobian: np.ndarray
    residual: np.ndarray
    cold_start: bool
    velocity_from_rates: bool
    drive_angles: np.ndarray | None = None
    missing: np.ndarray | None = None

    @property
    def residual_norm(self) -> float:
        r = self.residual
        return float(np.sqrt(r @ r))


class StateEstimator:
    """Pose and velocity of the platform from encoder readings.

    Args:
        model: the controller's robot model (nominal or calibrated).
        velocity_source: "rates" (least squares on the drive rates, falling back to
            differences when a rate is NaN) or "differenced".
        filter_time_constant: of the low-pass filter on differenced poses [s] (0: none).
    """

    def __init__(self, model: RobotModel, *, velocity_source: str = "rates",
                 filter_time_constant: float = 0.004):
        if velocity_source not in VELOCITY_SOURCES:
            raise ValueError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, "
                             f"got {velocity_source!r}")
        if not np.isfinite(filter_time_constant) or filter_time_constant < 0:
            raise ValueError(f"filter_time_constant must be >= 0 [s], got {filter_time_constant}")
        self.model = model
        self.velocity_source = velocity_source
        self.filter_time_constant = float(filter_time_constant)
        self.cold_starts = 0
        self._fk_pose = np.empty(3)
        self._fk_resid = np.empty(4)
        self._table = np.empty((4, kernels.L_SIZE))
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next update cold-starts the forward kinematics."""
        self._pose: np.ndarray | None = None
        self._time: float | None = None
        self._velocity = np.zeros(3)

    def set_model(self, model: RobotModel) -> None:
        """Use another geometry from the next update on (the warm start stays valid)."""
        self.model = model

    @property
    def pose(self) -> np.ndarray | None:
        """The last estimated pose (3,), None before the first update."""
        return None if self._pose is None else self._pose.copy()

    def update(self, time: float, positions: np.ndarray, velocities: np.ndarray | None = None) -> Estimate:
        """Estimate the state from one sample.

        Args:
            time: the sample's stamp [s].
            positions: encoder readings (4,) [rad]; NaN = no reading from that drive.
            velocities: drive rates (4,) [rad/s], or None / NaN entries when absent.

        Raises:
            MissingReadingsError: fewer than three encoders report.
            ForwardKinematicsError: no pose in the robot's assembly mode matches the readings.
        """
        phi = np.asarray(positions, dtype=float)
        present = np.isfinite(phi)
        if present.all():
            pose, resid, cold = self._four_encoder_pose(phi)
        elif present.sum() >= 3:
            pose, resid, cold = self._three_encoder_pose(phi, present)
        else:
            missing = ", ".join(f"drive_{i + 1}" for i in np.flatnonzero(~present))
            raise MissingReadingsError(f"only {int(present.sum())} of 4 encoders report ({missing} missing): "
                                       "the pose cannot be estimated")
        if cold:
            self.cold_starts += 1
        packed = packed_geometry(self.model.geometry)
        bad = kernels.leg_table(packed, pose, self._table)
        if bad or (np.abs(self._table[:, kernels.L_COSG]) >= SINGULAR_COS).any():
            raise ForwardKinematicsError(f"forward kinematics gave an unreachable pose {pose.tolist()}")
        jac = np.empty((4, 3))
        kernels.jacobian_from_table(self._table, jac)
        rate_ok = None if velocities is None else np.isfinite(velocities)
        use_rates = self.velocity_source == "rates" and rate_ok is not None and rate_ok.sum() >= 3
        if use_rates and rate_ok.all():
            rates = np.asarray(velocities, dtype=float)
            vel = np.empty(3)
            kernels.solve3_spd(jac.T @ jac, jac.T @ rates, vel)
        elif use_rates:
            # three rates: the least squares of the remaining rows (exact for three)
            rows = jac[rate_ok]
            vel = np.empty(3)
            kernels.solve3_spd(rows.T @ rows, rows.T @ np.asarray(velocities, dtype=float)[rate_ok], vel)
        elif self._pose is None or self._time is None or time <= self._time:
            vel = np.zeros(3) if cold else self._velocity
        else:
            dt = time - self._time
            raw = (pose - self._pose) / dt
            alpha = dt / (dt + self.filter_time_constant)
            vel = self._velocity + alpha * (raw - self._velocity)
        self._pose = pose
        self._time = float(time)
        self._velocity = vel
        if present.all():
            return Estimate(pose.copy(), vel.copy(), jac, resid, cold, bool(use_rates))
        filled = np.where(present, phi, self._table[:, kernels.L_DRIVE])
        return Estimate(pose.copy(), vel.copy(), jac, resid, cold, bool(use_rates), filled, ~present)

    def _four_encoder_pose(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Least-squares FK of all four readings: (pose, residual per leg, cold start)."""
        geometry = self.model.geometry
        packed = packed_geometry(geometry)
        cold = self._pose is None
        if not cold:
            it = kernels.forward_kinematics_lm(packed, phi, self._pose, _FK_ITERATIONS, _FK_TOLERANCE,
                                               self._fk_pose, self._fk_resid)
            if it > 0 and (np.abs(self._fk_pose - self._pose) < _SMALL_STEP).all():
                return self._fk_pose.copy(), self._fk_resid.copy(), False
        fk = forward_kinematics(geometry, phi, guess=self._pose)
        if not cold and np.linalg.norm(fk.pose[:2] - self._pose[:2]) > 0.05:
            # a warm start that jumped 5 cm in one sample found another solution branch
            fk = forward_kinematics(geometry, phi)
            cold = True
        return fk.pose, fk.residual, cold

    def _three_encoder_pose(self, phi: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The pose that the three reporting encoders fix: (pose, residual per leg, cold start).

        The residual is the inner-arm length error of each reporting leg at the solution
        (zero up to the tolerance: three equations, three unknowns), 0 for the missing one.
        """
        packed = packed_geometry(self.model.geometry)
        cold = self._pose is None
        pose = None if cold else self._solve_three(packed, phi, present, self._pose)
        if pose is not None and not (np.abs(pose - self._pose) < _SMALL_STEP).all() \
                and np.linalg.norm(pose[:2] - self._pose[:2]) > 0.05:
            pose = None         # another solution branch: search like a cold start
        if pose is None:
            cold = True
            found = [q for q in (self._solve_three(packed, phi, present, start)
                                 for start in _THREE_ENCODER_STARTS) if q is not None]
            if not found:
                raise ForwardKinematicsError(
                    f"no pose in the robot's assembly mode matches the drive angles {np.round(phi, 6).tolist()} "
                    "of the three reporting encoders")
            ref = np.zeros(3) if self._pose is None else self._pose
            pose = min(found, key=lambda q: float(np.linalg.norm(q[:2] - ref[:2])))
        kernels.leg_table(packed, pose, self._table)
        geometry = self.model.geometry
        arm = np.where(present, phi, 0.0) - geometry.encoder_offset
        elbow_x = geometry.base_x + geometry.outer_length * np.cos(arm)
        elbow_y = geometry.base_y + geometry.outer_length * np.sin(arm)
        length = np.hypot(self._table[:, kernels.L_BX] - elbow_x, self._table[:, kernels.L_BY] - elbow_y)
        resid = np.where(present, length - geometry.inner_length, 0.0)
        return pose, resid, cold

    def _solve_three(self, packed: np.ndarray, phi: np.ndarray, present: np.ndarray,
                     start: np.ndarray) -> np.ndarray | None:
        """Gauss-Newton on phi_i = IK_i(q) over the reporting drives; None if it does not converge."""
        q = np.array(start, dtype=float)
        jac = np.empty((4, 3))
        for _ in range(_FK_ITERATIONS):
            bad = kernels.leg_table(packed, q, self._table)
            if bad or (np.abs(self._table[:, kernels.L_COSG]) >= SINGULAR_COS).any():
                return None
            kernels.jacobian_from_table(self._table, jac)
            diff = phi[present] - self._table[present, kernels.L_DRIVE]
            diff = (diff + np.pi) % (2.0 * np.pi) - np.pi      # readings are continuous, IK may wrap
            try:
                dq = np.linalg.solve(jac[present], diff)
            except np.linalg.LinAlgError:
                return None
            if not np.all(np.isfinite(dq)):
                return None
            q += dq
            if np.sqrt(dq[0] ** 2 + dq[1] ** 2 + (0.1 * dq[2]) ** 2) < _FK_TOLERANCE:
                return q
        return None
