"""The plant simulator: integrates the true robot at the control period.

The state is the independent coordinates (q, q_dot) = (x, y, psi, and rates); drive and passive
angles always come from closed-form IK of the true geometry, so the loop constraints never
drift. Each ``step`` holds the torques constant for one period (zero-order hold, as a drive
applies a command), saturates them at the drive limit, zeroes failed drives, and integrates
with fixed RK4 substeps chosen from the friction stiffness (``dynamics.stable_substeps``).
Two extra integrated states keep the work done by the drive torques and the energy lost to
friction, so energy balance can be checked exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crosshead_model import kernels
from crosshead_model.dynamics import kinetic_energy, stable_substeps
from crosshead_model.errors import CrossheadError
from crosshead_model.kinematics import inverse_kinematics
from crosshead_model.plant import PlantSpec


class PlantError(CrossheadError, RuntimeError):
    """The simulated robot left its workspace (a leg stretched or folded)."""


@dataclass(frozen=True)
class DriveReadings:
    """What the drives report at one instant.

    Attributes:
        positions: encoder readings (4,) [rad], continuous.
        velocities: drive rates (4,) [rad/s], true or differenced per the plant.
        efforts: torques applied during the last period (4,) [N m].
    """

    positions: np.ndarray
    velocities: np.ndarray
    efforts: np.ndarray


class PlantSimulator:
    """Fixed-step simulator of a :class:`PlantSpec`.

    Args:
        plant: the true robot and sensors.
        period: control period Ts [s].
        substeps: RK4 substeps per period; ``None`` picks the stable count.
        initial_pose, initial_velocity: (3,) each.
        spring_stiffness, spring_rest: an optional platform spring (diagonal stiffness (3,)
            [N/m, N/m, N m/rad] and rest pose), zero by default; used to keep a free motion
            inside the workspace in energy tests.
    """

    def __init__(self, plant: PlantSpec, *, period: float = 0.002, substeps: int | None = None,
                 initial_pose=(0.0, 0.0, 0.0), initial_velocity=(0.0, 0.0, 0.0),
                 spring_stiffness=None, spring_rest=None):
        if not np.isfinite(period) or period <= 0:
            raise ValueError(f"period must be positive [s], got {period}")
        self.plant = plant
        self.period = float(period)
        self.substeps = stable_substeps(plant.model, period) if substeps is None else int(substeps)
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self._packed = kernels.pack_model(plant.model, spring_stiffness=spring_stiffness, spring_rest=spring_rest)
        self._limit = plant.model.drives.torque_limit.copy()
        self._y = np.zeros(8)
        self._applied = np.zeros(4)
        self._table = np.empty((4, kernels.L_SIZE))
        self._jac = np.empty((4, 3))
        self._rng = np.random.default_rng(plant.seed + 7919)
        self.reset(initial_pose, initial_velocity)

    # -- state -----------------------------------------------------------------------------
    def reset(self, pose=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), time: float = 0.0) -> None:
        """Put the platform at a pose and velocity at sim time ``time``; work counters zeroed."""
        pose = np.asarray(pose, dtype=float).reshape(3)
        inverse_kinematics(self.plant.model.geometry, pose)   # raises if unreachable
        self._y[:] = 0.0
        self._y[0:3] = pose
        self._y[3:6] = np.asarray(velocity, dtype=float).reshape(3)
        self._applied[:] = 0.0
        self.step_index = 0
        self.time = float(time)
        self._rng = np.random.default_rng(self.plant.seed + 7919)
        self._last_readings = self._encoder_readings()
        self._readings = self._last_readings

    @property
    def pose(self) -> np.ndarray:
        """True platform pose (3,)."""
        return self._y[0:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        """True platform velocity (3,)."""
        return self._y[3:6].copy()

    @property
    def torque_work(self) -> float:
        """Work done by the applied drive torques since reset [J]."""
        return float(self._y[6])

    @property
    def friction_loss(self) -> float:
        """Energy dissipated by drive friction since reset [J]."""
        return float(self._y[7])

    def kinetic_energy(self) -> float:
        return kinetic_energy(self.plant.model, self.pose, self.velocity)

    # -- stepping ----------------------------------------------------------------------------
    def saturate(self, torques) -> tuple[np.ndarray, np.ndarray]:
        """Torques clipped at the drive limit, and the mask of drives that were clipped."""
        u = np.asarray(torques, dtype=float).reshape(4)
        clipped = np.abs(u) > self._limit
        return np.clip(u, -self._limit, self._limit), clipped

    def step(self, torques) -> np.ndarray:
        """Apply torques (4,) [N m] for one period and advance time; returns the saturation mask.

        Raises:
            PlantError: the platform left the workspace during the step.
        """
        u, clipped = self.saturate(torques)
        for fault in self.plant.faults:
            if self.time >= fault.time:
                u[fault.drive] = 0.0
        bad = kernels.integrate_rk4(self._packed, self._y, u, self.period, self.substeps)
        if bad:
            raise PlantError(f"the platform left the workspace at t = {self.time + self.period:.4f} s "
                             f"(pose {np.round(self._y[0:3], 5).tolist()})")
        self._applied = u
        self.time += self.period
        self.step_index += 1
        self._last_readings = self._readings
        self._readings = self._encoder_readings()
        return clipped

    def _encoder_readings(self) -> np.ndarray:
        # the compiled leg table, not inverse_kinematics(): this runs every step
        kernels.leg_table(self._packed, self._y[0:3], self._table)
        return self.plant.encoder_readings(self._table[:, kernels.L_ARM], self._rng)

    def read(self) -> DriveReadings:
        """The drives' report of the current state (encoders, rates, applied torques)."""
        if self.plant.velocity_source == "differenced":
            rates = (self._readings - self._last_readings) / self.period if self.step_index else np.zeros(4)
        else:
            kernels.jacobian_from_table(self._table, self._jac)
            rates = self._jac @ self._y[3:6]
        return DriveReadings(self._readings.copy(), rates, self._applied.copy())
