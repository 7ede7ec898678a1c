"""The plant simulator: integrates the true robot at the control period.

The state is the independent coordinates (q, q_dot) = (x, y, psi, and rates); drive and passive
angles always come from closed-form IK of the true geometry, so the loop constraints never
drift. Each ``step`` holds the torques constant for one period (zero-order hold, as a drive
applies a command), saturates them at the drive limit, applies the drive faults, and
integrates with fixed RK4 substeps chosen from the friction stiffness
(``dynamics.stable_substeps``) and, with a locked drive, from its brake's stiffness
(:func:`brake_substeps`). Extra integrated states keep the work done by the drive torques,
the energy lost to friction and the energy taken by brakes, so energy balance can be checked
exactly.

Faults (``plant.DriveFault``) live in the sensor/actuator array of the step kernel as a table
of (kind, drive, start, end, value) rows. Torque faults act on the torques of the steps that
start within [start, end); encoder faults on the readings sampled within it. A locked drive's
brake is a stiff spring-damper (natural frequency ``BRAKE_FREQUENCY`` against the drive's own
inertia, ``BRAKE_DAMPING``) between the drive and an anchor, set where the drive was when the
brake engaged, with a slip element in series that moves the anchor whenever the brake would
have to hold more than its capacity: the torque is clip(k (phi - anchor) + c phi_dot, +-cap)
and the anchor slips at the rate that keeps it so. The brake's work counts as a loss (less the
energy its spring holds).

Speed: one step is a single compiled call (``_plant_step``) that saturates, applies faults,
integrates with preallocated scratch arrays and computes the encoder readings and drive
rates. Without faults the arithmetic is the same as ``kernels.integrate_rk4`` followed by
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
from .plant import FAULT_KINDS, FAULT_TIME_TOLERANCE, PlantSpec


class PlantError(CrossheadError, RuntimeError):
    """The simulated robot left its workspace (a leg stretched or folded)."""


@dataclass(frozen=True)
class DriveReadings:
    """What the drives report at one instant.

    Attributes:
        positions: encoder readings (n,) [rad or m], continuous (NaN: no reading).
        velocities: drive rates (n,) [rad/s or m/s], true or differenced per the plant (NaN: no
            reading).
        efforts: torques or forces the drives applied during the last period (n,) [N m or N].
        reported_efforts: what the drives report they applied (n,): the same except for a
            faulty drive (``PlantSpec.failed_effort``, torque_gain); None: the same.
    """

    positions: np.ndarray
    velocities: np.ndarray
    efforts: np.ndarray
    reported_efforts: np.ndarray | None = None


# -- faults in the step kernels (shared with the other mechanisms' simulators) --------------
K_TORQUE_LOSS, K_TORQUE_GAIN, K_LOCKED, K_FREEZE, K_JUMP, K_NOISE, K_DROPOUT = range(len(FAULT_KINDS))
#: a row of the fault table: kind code, drive (0-based), start [s], end [s], value
F_KIND, F_DRIVE, F_START, F_END, F_VALUE = 0, 1, 2, 3, 4
F_SIZE = 5
#: the brake of a locked drive: natural frequency [Hz] against the drive's own inertia, and
#: damping ratio. Stiff next to the control loop, yet a few RK4 substeps resolve it.
BRAKE_FREQUENCY = 100.0
BRAKE_DAMPING = 1.0


def fault_table(faults, limit: np.ndarray) -> np.ndarray:
    """The (len(faults), F_SIZE) table the kernels read (start and end moved by the time
    tolerance, as ``DriveFault.active``); a locked fault without a value holds up to the
    drive's effort limit ``limit[drive]``."""
    table = np.zeros((len(faults), F_SIZE))
    for row, f in zip(table, faults, strict=True):
        value = f.value if f.value is not None else (limit[f.drive] if f.kind == "locked" else 0.0)
        row[:] = (FAULT_KINDS.index(f.kind), f.drive, f.time - FAULT_TIME_TOLERANCE, f.end - FAULT_TIME_TOLERANCE,
                  value)
    return table


def fault_noise_seed(seed: int) -> tuple[int, int]:
    """The seed of the encoder_noise faults' stream: the plant's seed, apart from its own noise."""
    return (int(seed), 0xFA17)


def brake_gains(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stiffness [N m/rad or N/m] and damping [N m s/rad or N s/m] of the brakes of drives
    with these own inertias [kg m^2 or kg]."""
    omega = 2.0 * math.pi * BRAKE_FREQUENCY
    inertia = np.asarray(inertia, dtype=float)
    return inertia * omega ** 2, 2.0 * BRAKE_DAMPING * inertia * omega


def brake_substeps(inertia, friction_slope, period: float, *, safety: float = 0.5) -> int:
    """RK4 substeps that resolve the stiffest mode of a braked drive (as ``stable_substeps``
    does for friction): a drive sees at least its own inertia I, so its modes have rates at
    most the roots of I s^2 + (c + f') s + k with the brake's k and c and the friction's
    slope f' at rest."""
    inertia = np.asarray(inertia, dtype=float)
    k, c = brake_gains(inertia)
    damping = c + np.asarray(friction_slope, dtype=float)
    disc = damping ** 2 - 4.0 * inertia * k
    rate = np.where(disc > 0.0, (damping + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * inertia),
                    np.sqrt(k / inertia))
    return max(1, int(np.ceil(period * float(np.max(rate)) / safety)))


@njit(cache=True)
def fault_active(row, drive, t):
    """Does fault row ``row`` act on ``drive`` at time t?"""
    return int(row[F_DRIVE]) == drive and row[F_START] <= t < row[F_END]


@njit(cache=True)
def torque_faults(faults, drive, t, ui, zero_failed):
    """(applied, reported) effort of ``drive`` over a step starting at t for the saturated
    command ``ui``, with the fault table ``faults`` (F_SIZE columns)."""
    applied = ui
    reported = ui
    for j in range(faults.shape[0]):
        row = faults[j]
        if not fault_active(row, drive, t):
            continue
        kind = int(row[F_KIND])
        if kind in (K_TORQUE_LOSS, K_LOCKED):
            applied = 0.0
            if zero_failed:
                reported = 0.0
        elif kind == K_TORQUE_GAIN:
            applied = applied * row[F_VALUE]
    return applied, reported


@njit(cache=True)
def brake_at(faults, drive, t):
    """(engaged, capacity) of ``drive``'s brake at time t (the strongest locked fault acting)."""
    on = False
    cap = 0.0
    for j in range(faults.shape[0]):
        row = faults[j]
        if int(row[F_KIND]) == K_LOCKED and fault_active(row, drive, t):
            on = True
            cap = max(cap, row[F_VALUE])
    return on, cap


@njit(cache=True)
def brake_torque(k, c, cap, deflection, rate):
    """(brake effort, anchor slip rate): the spring-damper clipped at +-cap, and the slip
    that keeps it there (zero while it holds)."""
    trial = k * deflection + c * rate
    tb = min(max(trial, -cap), cap)
    return tb, (trial - tb) / c


@njit(cache=True)
def encoder_faults(faults, fnoise, t, period, first, differenced, n, out, o_read, o_last, o_rates):
    """Apply the encoder faults acting at sample time t to the readings out[o_read:o_read+n]
    and rates out[o_rates:o_rates+n] (out[o_last:] holds the previous readings); ``fnoise``
    one standard normal draw per fault row."""
    for i in range(n):
        reading = out[o_read + i]
        frozen = False
        dropped = False
        touched = False
        for j in range(faults.shape[0]):
            row = faults[j]
            if not fault_active(row, i, t):
                continue
            kind = int(row[F_KIND])
            if kind == K_JUMP:
                reading += row[F_VALUE]
                touched = True
            elif kind == K_NOISE:
                reading += row[F_VALUE] * fnoise[j]
                touched = True
            elif kind == K_FREEZE:
                frozen = True
            elif kind == K_DROPOUT:
                dropped = True
        last = out[o_last + i]
        if frozen and not first:
            reading = last
        if dropped:
            reading = math.nan
        out[o_read + i] = reading
        if dropped:
            out[o_rates + i] = math.nan
        elif differenced:
            if first or not math.isfinite(last):
                out[o_rates + i] = 0.0      # no previous reading to difference against
            elif frozen or touched:
                out[o_rates + i] = (reading - last) / period
        elif frozen:
            out[o_rates + i] = 0.0


# -- layout of the integrated state: pose, rates, work of u, friction loss, brake anchors [rad],
# -- work taken by the brakes -------------------------------------------------------------
Y_WORK, Y_FRICTION, Y_ANCHOR, Y_BRAKE = 6, 7, 8, 12
Y_SIZE = 13
# -- layout of the sensor/actuator parameter array of the step kernel ----------------------
S_LIMIT, S_OFF, S_ECC, S_PHASE, S_BRAKE_K, S_BRAKE_C = 0, 4, 8, 12, 16, 20   # (4,) each
S_RES, S_QUANT, S_HAS_ECC, S_DIFF = 24, 25, 26, 27           # scalars (flags as 0.0/1.0)
S_ZERO_FAILED, S_HAS_LOCK, S_HAS_ENC = 28, 29, 30            # flags
S_NFAULT = 31                                                # rows of the fault table
S_FAULTS = 32                                                # the table, F_SIZE per row
S_SIZE = S_FAULTS
# -- layout of the output array: applied torques, clipped mask, readings, previous, rates,
# -- reported torques ----------------------------------------------------------------------
O_APPLIED, O_CLIPPED, O_READ, O_LAST, O_RATES, O_REPORTED = 0, 4, 8, 12, 16, 20
O_SIZE = 24
# -- layout of the scratch array ----------------------------------------------------------
W_TABLE = 0
W_JAC = W_TABLE + 4 * kernels.L_SIZE
W_PHID, W_JDQD, W_MASS, W_BIAS, W_GEN = W_JAC + 12, W_JAC + 16, W_JAC + 20, W_JAC + 29, W_JAC + 32
W_RHS, W_QDD, W_K = W_JAC + 35, W_JAC + 38, W_JAC + 41        # W_K: k1..k4 and tmp, Y_SIZE each
# the brakes during a step: engaged flags, capacity, stiffness, damping (4,) each, any engaged
W_BRAKE_ON = W_K + 5 * Y_SIZE
W_BRAKE_CAP, W_BRAKE_K, W_BRAKE_C, W_BRAKE_ANY = W_BRAKE_ON + 4, W_BRAKE_ON + 8, W_BRAKE_ON + 12, W_BRAKE_ON + 16
W_SIZE = W_BRAKE_ANY + 1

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
    power_b = 0.0
    full = dy.shape[0] == Y_SIZE         # brake states integrated (only with a locked drive)
    braking = full and w[W_BRAKE_ANY] != 0.0
    for r in range(3):
        rhs[r] = gen[r] - bias[r]
    for i in range(4):
        f = kernels.friction_torque(p, i, phid[i])
        power_u += u[i] * phid[i]
        power_f += f * phid[i]
        net = u[i] - f
        if full:
            dy[Y_ANCHOR + i] = 0.0
        if braking and w[W_BRAKE_ON + i] != 0.0:
            tb, slip = brake_torque(w[W_BRAKE_K + i], w[W_BRAKE_C + i], w[W_BRAKE_CAP + i],
                                    table[i, kernels.L_ARM] - y[Y_ANCHOR + i], phid[i])
            dy[Y_ANCHOR + i] = slip
            power_b += tb * phid[i]
            net -= tb
        for r in range(3):
            rhs[r] += jac[i, r] * net
    kernels.solve3_spd(mass, rhs, qdd)
    for r in range(3):
        dy[r] = y[3 + r]
        dy[3 + r] = qdd[r]
    dy[Y_WORK] = power_u
    dy[Y_FRICTION] = power_f
    if full:
        dy[Y_BRAKE] = power_b
    return bad


@njit(cache=True)
def _rk4(p, y, u, dt, substeps, w):
    """kernels.integrate_rk4 without per-call allocation."""
    h = dt / substeps
    n = y.shape[0]
    k1 = w[W_K:W_K + n]
    k2 = w[W_K + n:W_K + 2 * n]
    k3 = w[W_K + 2 * n:W_K + 3 * n]
    k4 = w[W_K + 3 * n:W_K + 4 * n]
    tmp = w[W_K + 4 * n:W_K + 5 * n]
    bad = 0
    for _ in range(substeps):
        bad += _derivative(p, y, u, k1, w)
        for j in range(n):
            tmp[j] = y[j] + 0.5 * h * k1[j]
        bad += _derivative(p, tmp, u, k2, w)
        for j in range(n):
            tmp[j] = y[j] + 0.5 * h * k2[j]
        bad += _derivative(p, tmp, u, k3, w)
        for j in range(n):
            tmp[j] = y[j] + h * k3[j]
        bad += _derivative(p, tmp, u, k4, w)
        for j in range(n):
            y[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return bad


@njit(cache=True)
def _faults(s):
    """The fault table inside the sensor/actuator array (a view)."""
    nf = int(s[S_NFAULT])
    return s[S_FAULTS:S_FAULTS + nf * F_SIZE].reshape((nf, F_SIZE))


@njit(cache=True)
def _sense(p, s, y, noise, fnoise, t, period, first, out, w):
    """Encoder readings and drive rates at state y (sampled at time t) into out (the previous
    readings kept), the encoder faults applied."""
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
    if s[S_HAS_ENC] != 0.0:
        encoder_faults(_faults(s), fnoise, t, period, first, s[S_DIFF] != 0.0, 4, out, O_READ, O_LAST, O_RATES)
    return bad


@njit(cache=True)
def _engage_brakes(p, s, y, time, w):
    """Set the brakes of the locked drives for the step starting at ``time``: a brake that
    engages anchors where its drive is now."""
    faults = _faults(s)
    table = w[W_TABLE:W_JAC].reshape((4, kernels.L_SIZE))
    kernels.leg_table(p, y[0:3], table)
    engaged = 0.0
    for i in range(4):
        on, cap = brake_at(faults, i, time)
        if on and w[W_BRAKE_ON + i] == 0.0:
            y[Y_ANCHOR + i] = table[i, kernels.L_ARM]
        w[W_BRAKE_ON + i] = 1.0 if on else 0.0
        w[W_BRAKE_CAP + i] = cap
        w[W_BRAKE_K + i] = s[S_BRAKE_K + i]
        w[W_BRAKE_C + i] = s[S_BRAKE_C + i]
        if on:
            engaged = 1.0
    w[W_BRAKE_ANY] = engaged


@njit(cache=True)
def _plant_step(p, s, y, u_cmd, time, t_next, period, substeps, noise, fnoise, out, w):
    """One control period from ``time`` to ``t_next``: saturate, apply faults, integrate,
    sense. Returns a STEP_* code."""
    for i in range(4):
        if not math.isfinite(u_cmd[i]):
            return STEP_BAD_TORQUE
    faults = _faults(s)
    zero_failed = s[S_ZERO_FAILED] != 0.0
    for i in range(4):
        lim = s[S_LIMIT + i]
        ui = u_cmd[i]
        out[O_CLIPPED + i] = 1.0 if abs(ui) > lim else 0.0
        ui = min(max(ui, -lim), lim)
        applied, reported = torque_faults(faults, i, time, ui, zero_failed)
        out[O_APPLIED + i] = applied
        out[O_REPORTED + i] = reported
    if s[S_HAS_LOCK] != 0.0:
        _engage_brakes(p, s, y, time, w)
    bad = _rk4(p, y, out[O_APPLIED:O_APPLIED + 4], period, substeps, w)
    if bad:
        return STEP_LEFT_WORKSPACE
    _sense(p, s, y, noise, fnoise, t_next, period, False, out, w)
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

    The plant's faults act from their times on (see ``plant.DriveFault``); ``read`` gives
    both the efforts the drives applied and those they report.
    """

    def __init__(self, plant: PlantSpec, *, period: float = 0.002, substeps: int | None = None,
                 initial_pose=(0.0, 0.0, 0.0), initial_velocity=(0.0, 0.0, 0.0),
                 spring_stiffness=None, spring_rest=None):
        if not np.isfinite(period) or period <= 0:
            raise ValueError(f"period must be positive [s], got {period}")
        self.plant = plant
        self.period = float(period)
        self._packed = kernels.pack_model(plant.model, spring_stiffness=spring_stiffness, spring_rest=spring_rest)
        inertia = self._packed[kernels.P_IOUT:kernels.P_IOUT + 4]
        drives = plant.model.drives
        locked = any(f.kind == "locked" for f in plant.faults)
        if substeps is None:
            self.substeps = stable_substeps(plant.model, period)
            if locked:
                slope = drives.viscous + drives.coulomb / drives.coulomb_smoothing
                self.substeps = max(self.substeps, brake_substeps(inertia, slope, period))
        else:
            self.substeps = int(substeps)
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self._limit = drives.torque_limit.copy()
        table = fault_table(plant.faults, self._limit)
        s = np.zeros(S_SIZE + table.size)
        s[S_LIMIT:S_LIMIT + 4] = self._limit
        s[S_BRAKE_K:S_BRAKE_K + 4], s[S_BRAKE_C:S_BRAKE_C + 4] = brake_gains(inertia)
        s[S_ZERO_FAILED] = float(plant.failed_effort == "zero")
        s[S_HAS_LOCK] = float(locked)
        s[S_HAS_ENC] = float(any(f.kind.startswith("encoder_") for f in plant.faults))
        s[S_NFAULT] = len(plant.faults)
        s[S_FAULTS:] = table.ravel()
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
        self._fault_noise = any(f.kind == "encoder_noise" for f in plant.faults)
        self._no_fault_noise = np.zeros(max(1, len(plant.faults)))
        self._y = np.zeros(Y_SIZE)
        # what a step integrates: the brake states only with a locked drive
        self._y_step = self._y if locked else self._y[:Y_ANCHOR]
        self._out = np.zeros(O_SIZE)
        self._work = np.zeros(W_SIZE)
        self._rng = np.random.default_rng(plant.seed + 7919)
        self._fault_rng = np.random.default_rng(fault_noise_seed(plant.seed))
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
        self._work[:] = 0.0         # every brake released
        self.step_index = 0
        self._start_time = float(time)
        self._rng = np.random.default_rng(self.plant.seed + 7919)
        self._fault_rng = np.random.default_rng(fault_noise_seed(self.plant.seed))
        _sense(self._packed, self._sensor, self._y, self._draw_noise(), self._draw_fault_noise(), self._start_time,
               self.period, True, self._out, self._work)
        self._out[O_LAST:O_LAST + 4] = self._out[O_READ:O_READ + 4]

    def _draw_noise(self) -> np.ndarray:
        if self._noise_sigma > 0.0:
            return self._rng.normal(0.0, self._noise_sigma, 4)
        return self._no_noise

    def _draw_fault_noise(self) -> np.ndarray:
        # one draw per fault row every sample, used or not: the stream does not depend on timing
        if self._fault_noise:
            return self._fault_rng.standard_normal(len(self.plant.faults))
        return self._no_fault_noise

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
        return float(self._y[Y_WORK])

    @property
    def friction_loss(self) -> float:
        """Energy dissipated by drive friction since reset [J]."""
        return float(self._y[Y_FRICTION])

    @property
    def brake_work(self) -> float:
        """Work taken by the brakes of locked drives since reset [J] (what they dissipated plus
        what their springs hold: ``brake_loss + brake_energy``)."""
        return float(self._y[Y_BRAKE])

    @property
    def brake_energy(self) -> float:
        """Energy held in the springs of the engaged brakes now [J]."""
        on = self._work[W_BRAKE_ON:W_BRAKE_ON + 4] != 0.0
        if not on.any():
            return 0.0
        table = np.empty((4, kernels.L_SIZE))
        kernels.leg_table(self._packed, self._y[0:3], table)
        deflection = table[:, kernels.L_ARM] - self._y[Y_ANCHOR:Y_ANCHOR + 4]
        stiffness = self._sensor[S_BRAKE_K:S_BRAKE_K + 4]
        return float(np.sum(np.where(on, 0.5 * stiffness * deflection ** 2, 0.0)))

    @property
    def brake_loss(self) -> float:
        """Energy the brakes of locked drives dissipated since reset [J] (slip and damping;
        a brake that releases loses what its spring held)."""
        return self.brake_work - self.brake_energy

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
        t_next = self._start_time + (self.step_index + 1) * self.period
        code = _plant_step(self._packed, self._sensor, self._y_step, u, self.time, t_next, self.period, self.substeps,
                           noise, self._draw_fault_noise(), self._out, self._work)
        if code != STEP_OK:
            if code == STEP_BAD_TORQUE:
                raise ValueError(f"torques must be finite [N m], got {u.tolist()}")
            raise PlantError(f"the platform left the workspace at t = {self.time + self.period:.4f} s "
                             f"(pose {np.round(self._y[0:3], 5).tolist()})")
        self.step_index += 1
        return self._out[O_CLIPPED:O_CLIPPED + 4] != 0.0

    def read(self) -> DriveReadings:
        """The drives' report of the current state (encoders, rates, applied and reported torques)."""
        out = self._out
        return DriveReadings(out[O_READ:O_READ + 4].copy(), out[O_RATES:O_RATES + 4].copy(),
                             out[O_APPLIED:O_APPLIED + 4].copy(), out[O_REPORTED:O_REPORTED + 4].copy())

    def read_into(self, positions: np.ndarray, velocities: np.ndarray, efforts: np.ndarray, *,
                  reported: bool = False) -> None:
        """Like :meth:`read`, into caller-owned (4,) arrays (no allocation; for hot loops);
        ``efforts`` the applied torques, or with ``reported`` those the drives report."""
        out = self._out
        positions[:] = out[O_READ:O_READ + 4]
        velocities[:] = out[O_RATES:O_RATES + 4]
        at = O_REPORTED if reported else O_APPLIED
        efforts[:] = out[at:at + 4]

    def leg_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True drive pivots A, elbows C and platform points B, each (4, 2) [m] (for markers)."""
        table = np.empty((4, kernels.L_SIZE))
        kernels.leg_table(self._packed, self._y[0:3], table)
        base = self.plant.model.geometry.base
        return (np.asarray(base, dtype=float).copy(), table[:, [kernels.L_CX, kernels.L_CY]].copy(),
                table[:, [kernels.L_BX, kernels.L_BY]].copy())
