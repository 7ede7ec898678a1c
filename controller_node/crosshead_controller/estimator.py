"""State estimation from the four encoders: pose, velocity and a health signal.

The pose is the forward kinematics of the encoder readings with the controller's model,
warm-started from the previous pose (a cold start searches the workspace at power-up, after
a reset or when the warm start fails). Four readings over-determine three DOF; the FK
residual (inner-arm length errors at the least-squares pose) measures their inconsistency:
a few micrometres from geometric errors of the model, much more for a failing encoder.

Velocity: least squares on phi_dot = J q_dot from the drives' reported rates, or (rates
absent, NaN, or ``velocity_source="differenced"``) a first-order low-pass filter of the
differenced FK poses.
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


@dataclass(frozen=True)
class Estimate:
    """The platform state estimated at one sample.

    Attributes:
        pose: (3,) [m, m, rad]. velocity: (3,) [m/s, m/s, rad/s].
        jacobian: J (4, 3) of the model at ``pose``.
        residual: FK residual per leg (4,) [m]; ``residual_norm`` its norm.
        cold_start: this sample needed a cold start.
        velocity_from_rates: the velocity came from the drive rates (else from differences).
    """

    pose: np.ndarray
    velocity: np.ndarray
    jacobian: np.ndarray
    residual: np.ndarray
    cold_start: bool
    velocity_from_rates: bool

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
            positions: encoder readings (4,) [rad], finite.
            velocities: drive rates (4,) [rad/s], or None / NaN entries when absent.

        Raises:
            ForwardKinematicsError: no pose in the robot's assembly mode matches the readings.
        """
        geometry = self.model.geometry
        packed = packed_geometry(geometry)
        cold = self._pose is None
        pose = resid = None
        if not cold:
            it = kernels.forward_kinematics_lm(packed, np.asarray(positions, dtype=float), self._pose,
                                               _FK_ITERATIONS, _FK_TOLERANCE, self._fk_pose, self._fk_resid)
            if it > 0 and (np.abs(self._fk_pose - self._pose) < _SMALL_STEP).all():
                pose, resid = self._fk_pose.copy(), self._fk_resid.copy()
        if pose is None:
            fk = forward_kinematics(geometry, positions, guess=self._pose)
            if not cold and np.linalg.norm(fk.pose[:2] - self._pose[:2]) > 0.05:
                # a warm start that jumped 5 cm in one sample found another solution branch
                fk = forward_kinematics(geometry, positions)
                cold = True
            pose, resid = fk.pose, fk.residual
        if cold:
            self.cold_starts += 1
        bad = kernels.leg_table(packed, pose, self._table)
        if bad or (np.abs(self._table[:, kernels.L_COSG]) >= SINGULAR_COS).any():
            raise ForwardKinematicsError(f"forward kinematics gave an unreachable pose {pose.tolist()}")
        jac = np.empty((4, 3))
        kernels.jacobian_from_table(self._table, jac)
        use_rates = (self.velocity_source == "rates" and velocities is not None
                     and np.isfinite(velocities).all())
        if use_rates:
            rates = np.asarray(velocities, dtype=float)
            vel = np.empty(3)
            kernels.solve3_spd(jac.T @ jac, jac.T @ rates, vel)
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
        return Estimate(pose.copy(), vel.copy(), jac, resid, cold, bool(use_rates))
