"""The plant simulator: integrates the true robot at the control period.

The state is the independent coordinates (q, q_dot) = (x, y, psi, and rates); drive and passive
angles always come from closed-form IK of the true geometry, so the loop constraints never
drift. Each ``step`` holds the torques constant for one period (zero-order hold, as a drive
applies a command), saturates them at the drive limit, zeroes failed drives, and integrates
with fixed RK4 substeps chosen from the friction stiffness (``dynamics.stable_substeps``).
Two extra integrated states keep the work done by the drive torques and the energy lost to
friction, so energy balance can be checked exactly.

Speed: one step is a single compiled call (``_plant_step``) that saturates, applies faults,
integrates with preallocated scratch arrays and computes the encoder readings and drive
rates. The arithmetic is the same as ``kernels.integrate_rk4`` followed by
``PlantSpec.encoder_readings`` (tests/sim/test_backend.py checks that), but the Python
side makes one call per step instead of a dozen small numpy operations, which had cost
more than the integration itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from . import kernels
from .dynamics import kinetic_energy, stable_substeps
from .errors import CrossheadError
from .kinematics import inverse_kinematics
from .plant import PlantSpec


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


# -- layout of the sensor/actuator parameter array of the step kernel ----------------------
S_LIMIT, S_FAULT, S_OFF, S_ECC, S_PHASE = 0, 4, 8, 12, 16    # (4,) each
S_RES, S_QUANT, S_HAS_ECC, S_DIFF = 20, 21, 22, 23           # scalars (flags as 0.0/1.0)
S_SIZE = 24
# -- layout of the output array: applied torques, clipped mask, readings, previous, rates --
O_APPLIED, O_CLIPPED, O_READ, O_LAST, O_RATES = 0, 4, 8, 12, 16
O_SIZE = 20
# -- layout of the scratch array ----------------------------------------------------------
W_TABLE = 0
W_JAC = W_TABLE + 4 * kernels.L_SIZE
W_PHID, W_JDQD, W_MASS, W_BIAS, W_GEN = W_JAC + 12, W_JAC + 16, W_JAC + 20, W_JAC + 29, W_JAC + 32
W_RHS, W_QDD, W_K = W_JAC + 35, W_JAC + 38, W_JAC + 41        # W_K: k1..k4 and tmp, 8 each
W_SIZE = W_K + 40

STEP_OK, STEP_LEFT_WORKSPACE, STEP_BAD_TORQUE = 0, 1, 2


@njit(cache=True)
def _derivative(p, y, u, dy, w):
    """dy = f(y, u) with the scratch array w; the arithmetic of kernels.forward_dynamics_into."""
    table = w[W_TABLE:W_JAC].reshape((4, kernels.L_SIZE))
    jac = w[W_JAC:W_PHID].reshape((4, 3))
    phid = w[W_PHID:W_JDQD]
    jdqd = w[W_JDQD:W_MASS]
    mass = w[W_MASS:W_BIAS].reshape((3, 3))
    bias = w[W_BIAS:W_GEN]
    gen = w[W_GEN:W_RHS]
    rhs = w[W_RHS:W_QDD]
    qdd = w[W_QDD:W_K]
    bad = kernels.dynamics_terms(p, y[0:3], y[3:6], table, jac, phid, jdqd, mass, bias, gen)
    power_u = 0.0
    power_f = 0.0
    for r in range(3):
        rhs[r] = gen[r] - bias[r]
    for i in range(4):
        f = kernels.friction_torque(p, i, phid[i])
        power_u += u[i] * phid[i]
        power_f += f * phid[i]
        for r in range(3):
            rhs[r] += jac[i, r] * (u[i] - f)
    kernels.solve3_spd(mass, rhs, qdd)
    for r in range(3):
        dy[r] = y[3 + r]
        dy[3 + r] = qdd[r]
    dy[6] = power_u
    dy[7] = power_f
    return bad


@njit(cache=True)
def _rk4(p, y, u, dt, substeps, w):
    """kernels.integrate_rk4 without per-call allocation."""
    h = dt / substeps
    k1 = w[W_K:W_K + 8]
    k2 = w[W_K + 8:W_K + 16]
    k3 = w[W_K + 16:W_K + 24]
    k4 = w[W_K + 24:W_K + 32]
    tmp = w[W_K + 32:W_K + 40]
    bad = 0
    for _ in range(substeps):
        bad += _derivative(p, y, u, k1, w)
        for j in range(8):
            tmp[j] = y[j] + 0.5 * h * k1[j]
        bad += _derivative(p, tmp, u, k2, w)
        for j in range(8):
            tmp[j] = y[j] + 0.5 * h * k2[j]
        bad += _derivative(p, tmp, u, k3, w)
        for j in range(8):
            tmp[j] = y[j] + h * k3[j]
        bad += _derivative(p, tmp, u, k4, w)
        for j in range(8):
            y[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return bad


@njit(cache=True)
def _sense(p, s, y, noise, period, first, out, w):
    """Encoder readings and drive rates at state y into out (the previous readings kept)."""
    table = w[W_TABLE:W_JAC].reshape((4, kernels.L_SIZE))
    jac = w[W_JAC:W_PHID].reshape((4, 3))
    bad = kernels.leg_table(p, y[0:3], table)
    kernels.jacobian_from_table(table, jac)
    res = s[S_RES]
    for i in range(4):
        out[O_LAST + i] = out[O_READ + i]
        arm = table[i, kernels.L_ARM]
        # same order of operations as PlantSpec.encoder_readings
        reading = arm + s[S_OFF + i]
        if s[S_HAS_ECC] != 0.0:
            reading = reading + s[S_ECC + i] * math.sin(arm + s[S_PHASE + i])
        reading = reading + noise[i]
        if s[S_QUANT] != 0.0:
            reading = np.rint(reading / res) * res
        out[O_READ + i] = reading
    for i in range(4):
        if s[S_DIFF] != 0.0:
            out[O_RATES + i] = 0.0 if first else (out[O_READ + i] - out[O_LAST + i]) / period
        else:
            out[O_RATES + i] = jac[i, 0] * y[3] + jac[i, 1] * y[4] + jac[i, 2] * y[5]
    return bad


@njit(cache=True)
def _plant_step(p, s, y, u_cmd, time, period, substeps, noise, out, w):
    """One control period: saturate, apply faults, integrate, sense. Returns a STEP_* code."""
    for i in range(4):
        if not math.isfinite(u_cmd[i]):
            return STEP_BAD_TORQUE
    for i in range(4):
        lim = s[S_LIMIT + i]
        ui = u_cmd[i]
        out[O_CLIPPED + i] = 1.0 if abs(ui) > lim else 0.0
        ui = min(max(ui, -lim), lim)
        if time >= s[S_FAULT + i]:
            ui = 0.0
        out[O_APPLIED + i] = ui
    bad = _rk4(p, y, out[O_APPLIED:O_APPLIED + 4], period, substeps, w)
    if bad:
        return STEP_LEFT_WORKSPACE
    _sense(p, s, y, noise, period, False, out, w)
    return STEP_OK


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

    Time is ``start time + step_index * period`` (not a running sum), so stamps derived from
    it do not drift.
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
        s = np.zeros(S_SIZE)
        s[S_LIMIT:S_LIMIT + 4] = self._limit
        s[S_FAULT:S_FAULT + 4] = np.inf
        for fault in plant.faults:
            s[S_FAULT + fault.drive] = min(s[S_FAULT + fault.drive], fault.time)
        s[S_OFF:S_OFF + 4] = plant.model.geometry.encoder_offset
        s[S_ECC:S_ECC + 4] = plant.eccentricity
        s[S_PHASE:S_PHASE + 4] = plant.eccentricity_phase
        s[S_RES] = plant.model.encoder_resolution
        s[S_QUANT] = float(plant.quantize)
        s[S_HAS_ECC] = float(plant.has_unmodelled_error)
        s[S_DIFF] = float(plant.velocity_source == "differenced")
        self._sensor = s
        self._noise_sigma = float(plant.noise_sigma)
        self._no_noise = np.zeros(4)
        self._y = np.zeros(8)
        self._out = np.zeros(O_SIZE)
        self._work = np.zeros(W_SIZE)
        self._rng = np.random.default_rng(plant.seed + 7919)
        self.reset(initial_pose, initial_velocity)

    # -- state -----------------------------------------------------------------------------
    def reset(self, pose=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), time: float = 0.0) -> None:
        """Put the platform at a pose and velocity at sim time ``time``; work counters zeroed.

        Raises:
            UnreachablePoseError: the pose is outside the workspace (the reason says why).
            ValueError: pose or velocity is not 3 finite numbers.
        """
        pose = np.asarray(pose, dtype=float).reshape(3)
        velocity = np.asarray(velocity, dtype=float).reshape(3)
        if not np.all(np.isfinite(velocity)):
            raise ValueError(f"velocity must be finite, got {velocity.tolist()}")
        inverse_kinematics(self.plant.model.geometry, pose)   # raises if unreachable
        self._y[:] = 0.0
        self._y[0:3] = pose
        self._y[3:6] = velocity
        self._out[:] = 0.0
        self.step_index = 0
        self._start_time = float(time)
        self._rng = np.random.default_rng(self.plant.seed + 7919)
        _sense(self._packed, self._sensor, self._y, self._draw_noise(), self.period, True, self._out, self._work)
        self._out[O_LAST:O_LAST + 4] = self._out[O_READ:O_READ + 4]

    def _draw_noise(self) -> np.ndarray:
        if self._noise_sigma > 0.0:
            return self._rng.normal(0.0, self._noise_sigma, 4)
        return self._no_noise

    @property
    def time(self) -> float:
        """Sim time of the current state [s]."""
        return self._start_time + self.step_index * self.period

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

    @property
    def torque_limit(self) -> np.ndarray:
        """Drive torque limits (4,) [N m]."""
        return self._limit.copy()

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
            ValueError: a torque is NaN or infinite (the state is left unchanged).
            PlantError: the platform left the workspace during the step.
        """
        u = np.asarray(torques, dtype=float).reshape(4)
        noise = self._draw_noise()
        code = _plant_step(self._packed, self._sensor, self._y, u, self.time, self.period, self.substeps,
                           noise, self._out, self._work)
        if code != STEP_OK:
            if code == STEP_BAD_TORQUE:
                raise ValueError(f"torques must be finite [N m], got {u.tolist()}")
            raise PlantError(f"the platform left the workspace at t = {self.time + self.period:.4f} s "
                             f"(pose {np.round(self._y[0:3], 5).tolist()})")
        self.step_index += 1
        return self._out[O_CLIPPED:O_CLIPPED + 4] != 0.0

    def read(self) -> DriveReadings:
        """The drives' report of the current state (encoders, rates, applied torques)."""
        out = self._out
        return DriveReadings(out[O_READ:O_READ + 4].copy(), out[O_RATES:O_RATES + 4].copy(),
                             out[O_APPLIED:O_APPLIED + 4].copy())

    def read_into(self, positions: np.ndarray, velocities: np.ndarray, efforts: np.ndarray) -> None:
        """Like :meth:`read`, into caller-owned (4,) arrays (no allocation; for hot loops)."""
        out = self._out
        positions[:] = out[O_READ:O_READ + 4]
        velocities[:] = out[O_RATES:O_RATES + 4]
        efforts[:] = out[O_APPLIED:O_APPLIED + 4]

    def leg_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True drive pivots A, elbows C and platform points B, each (4, 2) [m] (for markers)."""
        table = np.empty((4, kernels.L_SIZE))
        kernels.leg_table(self._packed, self._y[0:3], table)
        base = self.plant.model.geometry.base
        return (np.asarray(base, dtype=float).copy(), table[:, [kernels.L_CX, kernels.L_CY]].copy(),
                table[:, [kernels.L_BX, kernels.L_BY]].copy())
