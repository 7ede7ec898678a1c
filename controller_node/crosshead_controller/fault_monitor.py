"""Fault detection and isolation from what the drives report: one drive or one encoder.

The monitor sees what a controller on real drives sees: the encoder readings, the drive
rates, the efforts when the drives report them, and the commands it sent; never the
plant's ground truth. It keeps two residuals beside the controller.

Encoders (with one degree of redundancy, n = m + 1; a robot without redundancy, the Delta
3-PRS, has no encoder test and only the drive test, whose faults it cannot accommodate).
The n readings carry one consistency
equation: the loop-closure residual along the unit null vector n of J^T,

    s = n^T (phi - IK(q)),

which does not depend on the pose q to first order (n^T J = 0), so any nearby pose will do.
An error e_i of encoder i adds n_i e_i to it (|n_i| >= 0.26 over the Crosshead's
workspace). The nominal model's geometry error gives a healthy robot an s of tens of counts
that changes smoothly with the pose, so the test compares s with a quadratic fitted to its
recent past (``BASELINE_SAMPLES``): on stadium, stadium_fast and calibration the healthy
deviation stays below 1.9 counts; a freeze, a jump or noise of a few counts' effect breaks
it at once. One sample cannot tell which encoder it was (each single-encoder error explains
s equally); the time history can. Each drive's second difference phi(k) - 2 phi(k-1) +
phi(k-2) is predicted by the model's dynamics under the commands sent (J q_ddot dt^2 +
J_dot q_dot dt^2), and under "encoder j is bad" the innovations of the other encoders must
be what quantization and the model allow: the pose track from those encoders stays
consistent with the motion. The generalised likelihood ratio of these hypotheses over the
samples since the break names the encoder (usually at the break itself); when the drives
report rates that agree with their positions (true rates), each increment's agreement with
its rates adds evidence of the same kind. The named encoder is left out of the estimate
from then on (the estimator's missing-reading path); its kind (freeze, jump, noise) is told
over the next few samples. A reading missing (NaN) for ``DROPOUT_TIME`` is declared a
dropout; the estimate does without it while it is missing, as for any missing reading.

Drives. A disturbance observer, the sampled counterpart of a generalised-momentum observer:
per task coordinate a steady-state Kalman filter of (q, q_dot, a_d) whose input is the
model's acceleration M^-1 (J^T (u_sent - f) + g - c) and whose measurement is the pose of the
encoders in use, so it works alike with true and with differenced rates. A drive i that
delivers (1 - g) u_i instead of u_i adds the acceleration -M^-1 J^T e_i g u_i, whose effect on
the filter's innovations follows from the filter's pulse response and the commands sent. The
generalised likelihood ratio of "drive i lost the fraction g of its commands from command
r0 on" (and, for an older fault the filter has partly taken up, "its deficit changed by
g (u_i - u_i(r0 - 1)) since r0"), maximised over the onsets r0 and the drives, names the
drive, the onset and g: the n directions M^-1 J^T e_i are distinct with four drives on three
DOF. A fault is declared when the ratio is decisive against the runner-up drive, the
drive's direction explains the evidence, the deficit exceeds what the model's error can
make (below: the model's share of the commands' change smaller for a whole loss, which the
model's error does not mimic) and g is a whole loss confirmed by the next step at the same
onset (its fraction, or the mean of the two, a loss; a partial loss must hold for
``GAIN_STEPS``). The drive is commanded zero at once; the filter's
estimate is corrected by its known response to the deficit, and the next
``DRIVE_CLASSIFY_STEPS`` innovations refine g, which tells torque_loss from torque_gain. When
the drives report their efforts, an effort that differs from the command is a direct sign
of the same fault (used, never needed).

Locked drives. A drive whose arm a brake holds fails the drive test like a loss (its motor
delivers nothing, and the brake opposes the motion besides), but it also takes a degree of
freedom from the platform: the other three drives cannot follow a path with three. What
tells it from a loss is its reading. A drive that only lost torque moves as the model moves
a free drive: its commands zero (as the observer's input has them from the declaration on),
the others' as sent, from its angle and rate at the fault's onset; a braked arm stands still
(its brake's deflection and slip aside) whatever the other drives do. So from
``LOCK_SETTLE`` steps after the onset the reading of the failed drive is compared with the
reference's IK angle (``record_command`` takes it) and with the model's free drive (the
second difference the model predicts for each reading, the drive's own commands taken out):
when it stayed within ``LOCK_SHARE`` of the way both asked, the drive is declared ``locked``
(``locked_drives``), at its declaration as a rule, or while its kind is told, or later (then
after the loss it was recorded as). Where the drives left cannot follow the reference (they
saturate), the platform lags it and a free drive's reading moves far less than the
reference asks, but as the model's free drive: no lock. The controller stops the platform
and holds it after a lock.

Thresholds follow from the encoder resolution and the model's uncertainty (see the
constants): the quantization noise of every residual from ``encoder_resolution``; the
model's share from the nominal geometry's error, which makes the filter see forces the
model does not predict: its Jacobian (a few tenths of a per cent) acting on all the
torques, its pose error's slope and curvature along the path, its psi dynamics (a few per
cent). The filter takes up what changes slowly, so the bound on a deficit grows with how
much the commands changed within the window and with the speed. Measured on 420 healthy
runs (seeds 1-10, seven strategies, stadium, stadium_fast and calibration, true and
differenced rates): no fault declared. A fault is declared once, latched, with its kind,
drive, time and the residual that showed it (``Fault``); the controller accommodates it
(``excluded_encoders``, ``failed_drives``), or stops when it goes beyond the redundancy or
cannot be isolated (``fatal``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from crosshead_model.mechanism import mechanism_of

#: Fault kinds the monitor declares (DESIGN §10 names), and the two that stop the controller.
ENCODER_KINDS = ("encoder_freeze", "encoder_jump", "encoder_noise", "encoder_dropout")
DRIVE_KINDS = ("torque_loss", "torque_gain", "locked")
UNISOLABLE, BEYOND = "unisolable", "beyond_redundancy"

#: A reading missing this long is an encoder dropout [s] (shorter gaps are only missing).
#: Declared once per encoder; the estimate does without the reading while it is missing.
DROPOUT_TIME = 0.05
#: Consistency: |s - baseline| above this many encoder counts breaks it (healthy: < 1.9).
CONSISTENCY_COUNTS = 5.0
#: Samples of the quadratic baseline, and the newest samples left out of it (so that a slow
#: start of a fault does not drag the baseline along).
BASELINE_SAMPLES, BASELINE_GUARD = 20, 2
#: Model acceleration uncertainty of the encoder test [m/s^2, psi per 0.1 m]: the geometry
#: error's share is ~0.01 m/s^2 on the presets; this allows friction and mass errors of a
#: few per cent at stadium_fast's 25 m/s^2.
ACCEL_SIGMA = 0.5
#: The runner-up hypothesis must be worse by this much (twice the log-likelihood ratio).
ISOLATION_MARGIN = 40.0
#: An inconsistency no single encoder explains within this time is not isolable [s].
ISOLATION_TIME = 0.1
#: Samples after an encoder's isolation that tell its kind (freeze, jump, noise).
CLASSIFY_SAMPLES = 4
#: Samples before a break that its isolation also weighs (a fault may start a sample early).
RECENT = 2

#: Disturbance observer bandwidth [rad/s]: slow enough that a step keeps showing in the
#: innovations over the GLR window, fast enough to follow the model's slow errors.
OBSERVER_BANDWIDTH = 100.0
#: The drive GLR weighs the innovations of the last this many steps, for onsets within them
#: and ``EARLY_ONSETS`` steps before them (a fault whose command grows slowly from zero has
#: been partly taken up by the observer by the time it shows: its onset lies further back).
GLR_WINDOW = 12
EARLY_ONSETS = (4, 10, 24)
#: Commands kept: the window and the earliest onset before it.
COMMAND_HISTORY = GLR_WINDOW + max(EARLY_ONSETS)
#: The deficit is sized by the command this many steps back: a command shows in the
#: innovations as its double integral, so the last ones are hardly seen yet.
SEEN_STEPS = 3
#: After a drive is declared failed (and commanded zero at once) the innovations of this
#: many more steps still show the deficit before the declaration (the observer is linear);
#: they refine the fraction lost, which tells a loss from a gain fault, before the fault is
#: recorded (the first samples hardly tell the onset by a step, which biases the fraction).
DRIVE_CLASSIFY_STEPS = 10
#: Two successive candidates agree on the onset within this many periods, or this share of
#: the steps since the onset when that is more (with a small command at the onset, the
#: estimates of a whole loss scatter by a quarter of their age: 8, 12, 10 steps ago).
ONSET_AGREEMENT, ONSET_AGREEMENT_SHARE = 1.5, 0.25
#: Drive fault: twice the log-likelihood ratio of the best (onset, drive) at least this ...
DRIVE_LR = 25.0
#: ... a deficit of at least this [N m]: twice the Coulomb friction (0.05 N m) the model can
#: get wrong on a drive for a period about a start or a reversal ...
DRIVE_MIN_DEFICIT = 0.1
#: ... plus this fraction of how much the commands changed since the onset (sum over the
#: drives, largest over the window) [N m per N m]. The observer takes up a model error that
#: changes slowly; what reaches the ratio is its change over the window, which follows the
#: commands': the Jacobian's error (< 0.85 % on eight seeds) and the slope of the pose error
#: (< 0.75 % in torque terms) act on all the torques, and projected on one drive with a small
#: command they can reach a few per cent of the others' change ...
DRIVE_MODEL_ERROR = 0.1
#: For a whole loss (a fraction of at least ``LOSS_FRACTION``) the share is this instead,
#: still above the Jacobian's and the pose error's (0.85 % + 0.75 %): the model's error is
#: linear in all the torques, and while they change together it looks like a fraction of one
#: drive's command, not like all of it (on healthy plants, stadium, stadium_fast and
#: calibration with idc, GPC and drive PIDs, true and differenced rates, no candidate for a
#: whole loss had a deficit beyond the minimum and the speed's share). So a whole loss of a
#: small command just after a large change of the others' (a step of the path's
#: acceleration) is named within 10 ms, where 0.1 of that change held it back until the
#: drive's command had grown past it.
LOSS_MODEL_ERROR = 0.03
#: ... plus this times |v|^2 [N m / (m/s)^2]: the nominal model's pose error (up to 0.4 mm)
#: bends over a few centimetres, so the measured pose carries an acceleration of about its
#: curvature (~0.2 1/m) times v^2 that no model term predicts ...
DRIVE_SPEED_ERROR = 0.2
#: ... the runner-up drive worse by this much ...
DRIVE_ISOLATION = 16.0
#: ... and the drive's direction explaining the evidence: what it leaves is chi^2 with two
#: degrees of freedom under the hypothesis (16: p = 3e-4), plus a share for the model's
#: direction error (5 % of the ratio: about 20 % in direction). The nominal model's error is
#: mostly in psi (3-5 % of its acceleration against 0.2 % in x, y), a direction no single
#: drive's loss has.
DRIVE_FIT, DRIVE_FIT_SHARE = 16.0, 0.05
#: A loss estimated at this fraction of the command or more is a torque loss, declared at
#: once. Less is a partial loss (torque_gain), which the model's error can mimic: its force
#: error is linear in all the torques, and while the drives' commands move together (an
#: acceleration) it looks like a fraction of one drive's command, never like all of it. So
#: a partial loss must hold, within ``GAIN_SPREAD``, for ``GAIN_STEPS`` steps in a row.
LOSS_FRACTION = 0.7
#: The largest loss estimate taken for a loss: all of the command and the estimate's noise.
MAX_LOSS = 1.5
GAIN_STEPS, GAIN_SPREAD = 10, 0.15
#: A partial loss smaller than this share of the command is no fault: a motor's torque
#: constant is known to a few per cent, and a drive held at its limit while the others fight
#: it (a law without a redundancy resolution) showed 3 % for tens of steps on a healthy plant.
MIN_GAIN_LOSS = 0.1
#: Steps without drive decisions after the observer (re)starts or its measurement changes.
DRIVE_SETTLE = 15
#: A reported effort off the command by more than this [N m] plus 5 % of the command, for
#: two steps in a row, is the drive's own sign of a fault.
EFFORT_TOLERANCE = 0.05
EFFORT_STEPS = 2
#: Efforts that are, within the same tolerance, a command sent up to this many steps before
#: the last (answers that came late: the drives held the last one that arrived) are taken
#: as the command applied, not as a fault.
LATE_DEPTH = 4
#: A locked drive (a brake holds its arm). Once a drive is declared failed, its reading is
#: watched from ``LOCK_SETTLE`` steps after the fault's onset on (the brake's ringing): it is
#: locked when, over at least ``LOCK_STEPS`` steps, it stayed within ``LOCK_SHARE`` of the
#: farthest the reference asked it to go from there, and of the farthest the model's free
#: drive went (predicted from the onset with the others' commands as sent, less the model's
#: acceleration error ``ACCEL_SIGMA`` over the prediction and one count), and both were at
#: least ``LOCK_COUNTS`` encoder counts. A drive that only lost torque is carried by the other
#: three: its reading follows the reference to the tracking error where they can follow it
#: (measured on stadium, at the declaration: 0.98-1.03 of the way with the centralized laws
#: and GPC, 0.90-1.35 with drive PIDs that do not redistribute), and the model's free drive
#: always (idc and GPC on stadium and stadium_fast: 0.96-1.01 of its way; where the three
#: saturate on stadium_fast, 0.17-0.22 of the reference's); a braked arm stands still but for
#: its brake's deflection as the forces on it change, and its slip where the other drives
#: overpower it (0.01-0.40 of the reference's way, 0.01-0.20 of the free drive's). The watch
#: ends when the reading has gone ``MOVED_SHARE`` of either way.
LOCK_SETTLE, LOCK_STEPS, LOCK_SHARE, MOVED_SHARE, LOCK_COUNTS = 5, 5, 0.5, 0.75, 25.0
#: Readings and reference angles kept: back to the earliest onset the drive test finds.
LOCK_HISTORY = COMMAND_HISTORY + 1


@dataclass
class Fault:
    """One declared fault.

    Attributes:
        kind: one of ``ENCODER_KINDS`` or ``DRIVE_KINDS`` (``locked``: a brake holds the
            drive, the controller stops and holds); ``unisolable`` or
            ``beyond_redundancy`` when the controller stopped.
        drive: the drive's index (0-based), -1 when none could be named.
        time: stamp of the step that declared it [s] (that step is already accommodated).
        onset: stamp from which the residual shows it [s] (an estimate).
        residual: what showed it: the consistency deviation [rad] of an encoder fault, the
            missing time [s] of a dropout, the deficit [N m, or N] of a drive fault, how far
            a locked drive's reading moved while watched [rad].
        unit: the residual's unit. threshold: the bound it crossed, same unit.
        value: what was estimated of the fault: the jump [rad], the noise RMS [rad], the
            frozen reading [rad], the delivered fraction of a torque_gain, the locked
            drive's reading where the watch began [rad]; NaN otherwise.
        source: the residual that named it: ``consistency``, ``dropout``, ``observer``,
            ``effort`` or ``stillness`` (a locked drive's reading against the reference and
            the model's free drive).
        message: one line for the log and /diagnostics.
    """

    kind: str
    drive: int
    time: float
    onset: float
    residual: float
    unit: str
    threshold: float
    value: float = math.nan
    source: str = ""
    message: str = ""

    def as_dict(self, drive_names=None) -> dict:
        """The fault for a report: ``drive`` 1-based as in plant files (0: none), its name."""
        named = self.drive >= 0 and drive_names is not None
        return {"kind": self.kind, "drive": self.drive + 1, "drive_name": drive_names[self.drive] if named else "",
                "time_detected": self.time, "onset": self.onset, "residual": self.residual, "unit": self.unit,
                "threshold": self.threshold, "value": self.value, "source": self.source, "message": self.message}


def observer_gains(period: float, bandwidth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The observer of one coordinate: x = (p, v, a_d), x+ = A x + [h^2/2, h, 0] a_model,
    measured p with unit noise, a_d a random walk whose intensity puts the filter's
    bandwidth near ``bandwidth`` [rad/s] (a triple integrator's Kalman bandwidth is
    (q/r)^(1/6)).

    Returns:
        The steady-state gains (3,); the innovations (``COMMAND_HISTORY`` +
        ``DRIVE_CLASSIFY_STEPS``,) at 1, 2, ... steps after a unit acceleration pulse of one
        period; the estimate's error (same length, 3) after such a pulse (true minus
        estimated p, v, a_d); and the innovation variance per unit measurement variance.
    """
    h = float(period)
    a = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    q = np.zeros((3, 3))
    q[2, 2] = bandwidth ** 6 * h * h
    p = np.eye(3)
    for _ in range(20000):
        pm = a @ p @ a.T + q
        k = pm[:, 0] / (pm[0, 0] + 1.0)
        p_new = pm - np.outer(k, pm[0])
        if np.allclose(p_new, p, rtol=1e-13, atol=0.0):
            break
        p = p_new
    pm = a @ p @ a.T + q
    gains = pm[:, 0] / (pm[0, 0] + 1.0)
    lags = COMMAND_HISTORY + DRIVE_CLASSIFY_STEPS
    pulse = np.empty(lags)
    pulse_error = np.empty((lags, 3))
    err = np.array([0.5 * h * h, h, 0.0])
    for lag in range(lags):
        pulse[lag] = err[0]
        err = err - gains * err[0]
        pulse_error[lag] = err
        err = a @ err
    return gains, pulse, pulse_error, float(pm[0, 0] + 1.0)


class FaultMonitor:
    """Detect, isolate and latch one drive or encoder fault; see the module docstring.

    Args:
        model: the controller's robot model.
        period: control period Ts [s].

    Per step the controller calls, in this order: ``check_encoders`` with the raw sample
    (before the estimate: an encoder isolated now is already left out of this step's
    estimate), ``check_drives`` with the estimate (before the law: a drive isolated now is
    already left out of this step's torques), and ``record_command`` with the torques sent.
    ``reset`` forgets the short histories (a gap in the stamps, a cold start, a refused
    step); the latched faults stay until ``clear``.

    Attributes:
        faults: the declared faults, in order.
        excluded_encoders: (n,) bool, encoders the estimate leaves out.
        failed_drives: (n,) bool, drives commanded zero.
        locked_drives: (n,) bool, failed drives whose arm is held by a brake (the platform
            must stop: it can no longer follow a path with three DOF).
        fatal: why the controller must stop ("" while it may run).
        trace: None, or a list that receives each step's residuals (for studies).
    """

    def __init__(self, model, period: float):
        self.mechanism = mech = mechanism_of(model)
        self._n, self._m = mech.num_drives, mech.num_task
        self.faults: list[Fault] = []
        self.excluded_encoders = np.zeros(self._n, dtype=bool)
        self.failed_drives = np.zeros(self._n, dtype=bool)
        self.locked_drives = np.zeros(self._n, dtype=bool)
        self.fatal = ""
        self.trace: list | None = None
        self.late_answers = 0
        self._reading = np.full(self._n, np.nan)
        self._missing_since = np.full(self._n, np.nan)
        self._missing = False
        self._dropout_declared = np.zeros(self._n, dtype=bool)
        self._excluded_bits = 0
        self._failed_count = 0
        self._consistency_ok = mech.redundancy == 1
        self.period = float(period)
        self.set_model(model)

    # -- setup -----------------------------------------------------------------------------------
    def set_model(self, model) -> None:
        """Use another model (a new geometry); the short histories restart."""
        mech = self.mechanism
        self.model = model
        self._dyn = mech.create_data(model)
        self._res = float(mech.encoder_resolution(model))
        self._limit = np.asarray(mech.effort_limit(model), dtype=float)
        self.set_period(self.period)

    def set_period(self, period: float) -> None:
        """Another control period [s]; the short histories restart."""
        self.period = h = float(period)
        n, m, w = self._n, self._m, GLR_WINDOW
        self._gains, self._pulse, self._pulse_error, innovation_var = observer_gains(h, OBSERVER_BANDWIDTH)
        self._early = np.array(EARLY_ONSETS, dtype=np.int64)
        # the pose of quantized encoders has the information J^T J 12 / res^2; the filter's
        # innovations carry it divided by their variance
        self._info_scale = 12.0 / (self._res * self._res * innovation_var)
        # quadratic baseline of s through samples -(B + G) .. -(G + 1): its value now
        t = np.arange(BASELINE_SAMPLES, dtype=float) - BASELINE_SAMPLES - BASELINE_GUARD
        self._fit = np.linalg.pinv(np.vander(t, 3, increasing=True))          # (3, B): coefficients
        self._fit0 = np.ascontiguousarray(self._fit[0])
        q = self._res * self._res / 12.0                 # quantization: uniform in +-res/2
        self._var_second = 6.0 * q                       # phi(k) - 2 phi(k-1) + phi(k-2)
        self._var_first = 2.0 * q                        # phi(k) - phi(k-1) - h (r(k) + r(k-1)) / 2
        self._scale = scale = np.asarray(self.mechanism.task_scale, dtype=float)
        self._accel_var = (ACCEL_SIGMA / scale) ** 2 * h ** 4
        self._threshold = CONSISTENCY_COUNTS * self._res
        # buffers the kernels write
        self._x = np.zeros((3, m))                       # observer: p, v, a_d per task coordinate
        self._innov = np.zeros((w, m))                   # innovations, newest last
        self._cmds = np.zeros((COMMAND_HISTORY, n))      # commands sent, newest last
        self._accel = np.zeros(m)                        # model acceleration under the last command
        self._jac = np.zeros((n, m))
        self._mass = np.eye(m)
        self._ik = np.zeros(n)                           # IK and J_dot q_dot at the last estimate
        self._jdqd = np.zeros(n)
        self._null = np.zeros(n)                         # n there, oriented continuously
        self._pred_second = np.zeros(n)                  # predicted second difference of the next sample
        self._prev_phi = np.zeros((2, n))
        self._prev_rates = np.zeros(n)
        self._s_hist = np.zeros(BASELINE_SAMPLES + BASELINE_GUARD)
        self._second = np.zeros(n)
        self._first = np.zeros(n)
        self._glr_out = np.zeros(9)
        # the evidence of the last samples before an inconsistency (newest last)
        self._ev_second = np.zeros((RECENT, n))
        self._ev_first = np.zeros((RECENT, n))
        self._ev_phi = np.zeros((RECENT, n))
        self._ev_jac = np.zeros((RECENT, n, m))
        self._ev_null = np.zeros((RECENT, n))
        self._ev_scalars = np.zeros((RECENT, 4))        # stamp, s, has_second, has_first
        # the readings and the reference's drive angles of the last steps (newest last)
        # and the model's free-drive second difference of each reading and the estimate's drive rates
        self._lock_hist = np.full((LOCK_HISTORY, 4, n), np.nan)     # a ring: row _lock_next is the oldest
        self._lock_stamps = np.full(LOCK_HISTORY, np.nan)
        self._lock_next = 0
        self._lock_watch: dict | None = None               # a failed drive watched for a lock
        self._sent = np.zeros((LATE_DEPTH + 1, n))       # the last commands sent, newest last
        self._accel_before = np.zeros(m)                 # the model acceleration before the last command
        self._accel_before_ok = False
        self._fric = np.zeros(n)                         # the friction the last prediction took
        self._own = np.zeros(n)                          # a drive's own command's share of its second difference
        self._pred_mid = False                           # the prediction averaged two commands
        self.reset()

    def reset(self) -> None:
        """Forget the short histories (the latched faults and the dropout timers stay; a
        fault whose kind was still being told is recorded with what is known)."""
        if getattr(self, "_drive_classify", None) is not None:
            self._record_drive_fault(self._drive_classify)
        if getattr(self, "_classify", None) is not None:
            self._finish_encoder_kind()
        self._last_stamp: float | None = None
        # encoders
        self._prev_count = 0
        self._prev_rates_ok = False
        self._s_count = 0
        self._recent = 0                                  # samples in the evidence ring
        self._suspect: dict | None = None
        self._classify: dict | None = None
        self._rate_ms = 0.0                               # mean square of the rate agreement
        self._rate_count = 0
        # drives and the model's prediction
        self._x_ok = False
        self._innov_count = 0
        self._cmd_count = 0
        self._accel_ok = False
        self._null_ok = False
        self._pred_ok = False
        self._used = -1
        self._settle = DRIVE_SETTLE
        self._effort_steps = np.zeros(self._n, dtype=int)
        self._partial: list[tuple[int, float]] = []      # consecutive partial-loss estimates
        self._candidate: tuple[int, float, float] | None = None  # last step's (drive, onset, fraction)
        self._drive_classify: dict | None = None           # a declared drive fault being told
        self._lock_count = 0
        self._sent_count = 0
        self._late = False                                  # this step's efforts are the earlier command

    def clear(self) -> None:
        """Forget the latched faults too: a fresh monitor (after the operator's restart)."""
        self.faults.clear()
        self.excluded_encoders[:] = False
        self.failed_drives[:] = False
        self.locked_drives[:] = False
        self._lock_watch = None
        self.fatal = ""
        self._missing_since[:] = np.nan
        self._missing = False
        self._dropout_declared[:] = False
        self._excluded_bits = 0
        self._failed_count = 0
        self._consistency_ok = self.mechanism.redundancy == 1
        self.reset()

    def _exclude(self, i: int) -> None:
        self.excluded_encoders[i] = True
        self._excluded_bits = _bits(self.excluded_encoders)
        self._consistency_ok = self.mechanism.redundancy == 1 and self.spare_encoders == 1

    @property
    def encoder_faults(self) -> int:
        """How many encoders are left out."""
        return int(self.excluded_encoders.sum()) if self._excluded_bits else 0

    @property
    def drive_faults(self) -> int:
        """How many drives are commanded zero."""
        return self._failed_count

    @property
    def in_use_key(self) -> tuple[int, int]:
        """Changes exactly when the encoders left out or the drives commanded zero change
        (drives are only added until ``clear``), for a caller that checks it every step."""
        return self._excluded_bits, self._failed_count

    @property
    def spare_encoders(self) -> int:
        """Encoders in use beyond the task's degrees of freedom."""
        return self.mechanism.redundancy - int(self.excluded_encoders.sum())

    @property
    def spare_drives(self) -> int:
        """Working drives beyond the task's degrees of freedom."""
        return self.mechanism.redundancy - int(self.failed_drives.sum())

    def _stop(self, kind: str, drive: int, stamp: float, onset: float, residual: float, unit: str,
              threshold: float, source: str, message: str) -> None:
        self.faults.append(Fault(kind, drive, stamp, onset, residual, unit, threshold, source=source,
                                 message=message))
        self.fatal = message

    # -- encoders -----------------------------------------------------------------------------------
    def check_encoders(self, stamp: float, positions: np.ndarray, rates: np.ndarray | None,
                       efforts: np.ndarray | None = None) -> None:
        """The consistency test on a raw sample, before the estimate; may exclude an encoder.

        Args:
            stamp: the sample's stamp [s]. positions: the readings (n,), NaN = none.
            rates: the drive rates (n,) or None.
            efforts: the efforts the drives report for the last period (n,), or None: when
                they are the command sent a step earlier (the answer came late and the drives
                held it), the model's prediction takes that command.
        """
        if self.fatal:
            return
        self._late = False
        if efforts is not None:
            self._held_command(efforts)
        self._reading = positions
        if self._last_stamp is not None and abs(stamp - self._last_stamp - self.period) > 0.25 * self.period:
            self.reset()            # the differences below need evenly spaced samples
        self._last_stamp = stamp
        phi = positions
        finite = _finite(phi)
        if not finite or self._missing:
            self._check_dropouts(stamp, phi)
            if self.fatal:
                return
        if self._classify is not None:
            self._classify_step(stamp, phi, finite)
        if not (finite and self._null_ok and self._consistency_ok):
            # no consistency equation in this sample: the differences start again
            self._prev_count = 0
            self._prev_rates_ok = False
            self._recent = 0
            if self._suspect is None:
                self._s_count = 0
            return
        rates_ok = rates is not None and _finite(rates)
        sus = self._suspect
        s, deviation, has_second, has_first, first_ms = _encoder_sample(
            phi, rates if rates_ok else phi, rates_ok, self._prev_phi, self._prev_count, self._prev_rates,
            self._prev_rates_ok, self._pred_second, self._pred_ok, self._ik, self._jdqd, self._null, self.period,
            self._s_hist, self._s_count, self._fit0, self._second, self._first, self._threshold, sus is not None,
            stamp, self._jac, self._ev_second, self._ev_first, self._ev_phi, self._ev_jac, self._ev_null,
            self._ev_scalars)
        if sus is not None:
            lag = (stamp - sus["start"]) / self.period
            coef = sus["coef"]
            deviation = s - (coef[0] + lag * (coef[1] + lag * coef[2]))
        if self.trace is not None:
            self.trace.append(("encoder", stamp, s, deviation, self._second.copy() if has_second else None,
                               self._first.copy() if has_first else None))
        if sus is None and not abs(deviation) > self._threshold:
            # kept by the kernel: the baseline and the evidence ring moved on
            self._s_count = min(self._s_count + 1, self._s_hist.size)
            self._recent = min(self._recent + 1, RECENT)
            if has_first:
                # do the reported rates agree with the positions? (true rates: to quantization)
                self._rate_count += 1
                w = 1.0 / min(self._rate_count, 500)
                self._rate_ms += w * (first_ms - self._rate_ms)
        elif sus is None:
            coef = self._fit @ self._s_hist[:BASELINE_SAMPLES]
            recent = [self._evidence(k) for k in range(RECENT - self._recent, RECENT)]
            self._suspect = {"start": stamp, "coef": coef, "quiet": 0,
                             "samples": [*recent, self._sample(stamp, s, phi, has_second, has_first)]}
            self._isolate(stamp)
        else:
            sus["samples"].append(self._sample(stamp, s, phi, has_second, has_first))
            sus["quiet"] = sus["quiet"] + 1 if abs(deviation) <= self._threshold else 0
            self._isolate(stamp)
            if self._suspect is not None and self._suspect["quiet"] >= 3:
                # consistent again before one was named: a transient, not a fault
                self._suspect = None
                self._s_count = 0
        _push(self._prev_phi, phi)
        self._prev_count = min(self._prev_count + 1, 2)
        self._prev_rates_ok = rates_ok
        if rates_ok:
            self._prev_rates[:] = rates

    def _sample(self, stamp: float, s: float, phi: np.ndarray, has_second: bool, has_first: bool) -> tuple:
        """One sample's evidence, kept while an inconsistency is being isolated."""
        return (stamp, self._second.copy() if has_second else None, self._first.copy() if has_first else None,
                self._jac.copy(), self._null.copy(), s, phi.copy())

    def _evidence(self, k: int) -> tuple:
        """Entry k of the evidence ring, as ``_sample`` gives it."""
        stamp, s, has_second, has_first = self._ev_scalars[k]
        return (float(stamp), self._ev_second[k].copy() if has_second else None,
                self._ev_first[k].copy() if has_first else None, self._ev_jac[k].copy(), self._ev_null[k].copy(),
                float(s), self._ev_phi[k].copy())

    def _check_dropouts(self, stamp: float, phi: np.ndarray) -> None:
        """A reading missing for ``DROPOUT_TIME`` is declared (once per encoder). The estimate
        already does without it while it is missing and uses it again when it returns: a
        dropout gives no wrong readings. Too few encoders for that long stop the controller."""
        names = self.mechanism.drive_names
        silent = ~np.isfinite(phi)
        since = self._missing_since
        since[silent & np.isnan(since)] = stamp
        since[~silent] = np.nan
        self._missing = bool(silent.any())
        long = silent & (stamp - np.where(silent, since, stamp) >= DROPOUT_TIME - 1e-9)
        if not long.any():
            return
        if int((~(silent | self.excluded_encoders)).sum()) < self._m:
            i = int(np.flatnonzero(long)[0])
            lasted = stamp - since[i]
            self._stop(BEYOND, i, stamp, since[i], lasted, "s", DROPOUT_TIME, "dropout",
                       f"no reading from {', '.join(names[j] for j in np.flatnonzero(silent))} for "
                       f"{lasted * 1e3:.0f} ms: too few encoders for the pose, zero torque")
            return
        for i in np.flatnonzero(long & ~self._dropout_declared):
            lasted = stamp - since[i]
            self._dropout_declared[i] = True
            self.faults.append(Fault("encoder_dropout", int(i), stamp, since[i], lasted, "s", DROPOUT_TIME,
                                     source="dropout",
                                     message=f"{names[i]}: no encoder reading for {lasted * 1e3:.0f} ms: pose "
                                             "from the other encoders while it is missing"))

    def _isolate(self, stamp: float) -> None:
        """Twice the negative log-likelihood of 'encoder j is bad' over the suspect samples;
        name the encoder when one is decisively the most likely."""
        sus = self._suspect
        n = self._n
        lam = np.zeros(n)
        dof = 0
        eye = np.eye(n - 1)
        # the rates count only where they agree with the positions in health (true rates)
        use_rates = self._rate_count >= 50 and self._rate_ms < 4.0 * self._var_first
        for _stamp, second, first, jac, _nvec, _s, _phi in sus["samples"]:
            if second is not None:
                for j in range(n):
                    keep = np.arange(n) != j
                    rows = jac[keep]
                    cov = self._var_second * eye + (rows * self._accel_var) @ rows.T
                    v = second[keep]
                    lam[j] += float(v @ np.linalg.solve(cov, v))
                dof += n - 1
            if first is not None and use_rates:
                sq = first * first / self._var_first
                lam += sq.sum() - sq
                dof += n - 1
        if self.trace is not None:
            self.trace.append(("encoder_glr", stamp, lam.copy(), dof))
        if dof > 0:
            order = np.argsort(lam)
            best, runner = int(order[0]), int(order[1])
            explained = lam[best] <= dof + 6.0 * math.sqrt(2.0 * dof) + 20.0
            if explained and lam[runner] - lam[best] >= ISOLATION_MARGIN:
                self._name_encoder(stamp, best)
                return
        if stamp - sus["start"] >= ISOLATION_TIME - 1e-9:
            last = sus["samples"][-1][5]
            self._stop(UNISOLABLE, -1, stamp, sus["start"], float(last), "rad", self._threshold, "consistency",
                       f"the encoders disagree and no single encoder explains it within "
                       f"{ISOLATION_TIME * 1e3:.0f} ms: the drives brake, then zero torque")

    def _name_encoder(self, stamp: float, i: int) -> None:
        """Leave encoder i out from now on; its kind is told over the next samples."""
        sus = self._suspect
        self._suspect = None
        self._exclude(i)
        self._s_count = 0
        self._settle = DRIVE_SETTLE
        start, coef = sus["start"], sus["coef"]
        errors, readings, deviations = [], [], []
        before = math.nan
        for t, _second, _first, _jac, nvec, s, phi in sus["samples"]:
            lag = (t - start) / self.period
            if lag < -0.5:
                before = phi[i]
                continue
            dev = s - (coef[0] + lag * (coef[1] + lag * coef[2]))
            deviations.append(dev)
            errors.append(dev / nvec[i])
            readings.append(phi[i])
        self._classify = {"drive": i, "time": stamp, "start": start, "coef": coef, "errors": errors,
                          "readings": readings, "before": before, "residual": deviations[0]}

    def _classify_step(self, stamp: float, phi: np.ndarray, finite: bool) -> None:
        """The excluded encoder's error against the others: a freeze, a jump or noise."""
        c = self._classify
        i = c["drive"]
        if finite and self._null_ok:
            expected = self._ik + (0.5 * self.period * self.period) * self._jdqd
            s = float(self._null @ (phi - expected))
            lag = (stamp - c["start"]) / self.period
            coef = c["coef"]
            c["errors"].append((s - (coef[0] + lag * (coef[1] + lag * coef[2]))) / self._null[i])
            c["readings"].append(phi[i])
        if len(c["errors"]) < CLASSIFY_SAMPLES + 1 and stamp - c["time"] < CLASSIFY_SAMPLES * self.period + 1e-9:
            return
        self._finish_encoder_kind()

    def _finish_encoder_kind(self) -> None:
        """Record the excluded encoder's fault with the kind its errors since the onset show."""
        c = self._classify
        self._classify = None
        i = c["drive"]
        err = np.asarray(c["errors"])
        reading = np.asarray(c["readings"])
        res = self._res
        steps = np.abs(np.diff(err)) if err.size > 1 else np.zeros(1)
        frozen = (reading.size >= 2 and np.all(np.abs(reading - reading[0]) <= 0.5 * res)
                  and (math.isnan(c["before"]) or abs(reading[0] - c["before"]) <= 0.5 * res)
                  and abs(err[-1] - err[0]) > 3.0 * res)
        if frozen:
            kind, value, what = "encoder_freeze", float(reading[0]), "frozen reading"
        elif steps.max() <= max(4.0 * res, 0.25 * abs(err.mean())):
            value = float(err.mean())
            kind, what = "encoder_jump", f"jump of {value * 1e3:.3f} mrad"
        else:
            value = float(np.sqrt(np.mean(err * err)))
            kind, what = "encoder_noise", f"noise of {value * 1e3:.3f} mrad RMS"
        names = self.mechanism.drive_names
        first = float(c["residual"])
        self.faults.append(Fault(kind, i, c["time"], c["start"], first, "rad", self._threshold, value, "consistency",
                                 f"{names[i]}: {what} (readings inconsistent by {abs(first) / res:.0f} counts, "
                                 f"bound {CONSISTENCY_COUNTS:g}): pose from the other encoders from now on"))

    # -- drives ---------------------------------------------------------------------------------------
    def check_drives(self, stamp: float, estimate, efforts: np.ndarray | None) -> None:
        """The disturbance observer on this step's estimate; may declare a drive fault.

        Args:
            stamp: the step's stamp [s]. estimate: the state estimate of this step.
            efforts: the efforts the drives report for the last period (n,), or None.
        """
        if self.fatal:
            return
        if self._lock_watch is not None:
            self._watch_locked(stamp)
        vel = estimate.velocity * self._scale
        self._speed2 = float(vel @ vel)
        # the encoders the pose came from, as bits
        missing = estimate.missing
        used = self._excluded_bits if missing is None else self._excluded_bits | _bits(missing)
        # the readings' own pose (an estimate blending an encoder switch in carries an offset
        # the commands do not move)
        pose = estimate.pose if getattr(estimate, "measured", None) is None else estimate.measured
        if not (self._x_ok and self._accel_ok):
            _start_observer(self._x, pose, estimate.velocity)
            self._x_ok, self._innov_count = True, 0
            self._used, self._settle = used, DRIVE_SETTLE
            return
        # a suspect sample, or the pose of other encoders: the pose state restarts there
        reseed = self._suspect is not None or used != self._used
        settled = self._settle == 0
        out = self._glr_out
        self._innov_count = _observer(self._x, self._accel, pose, self._gains, self.period, self._innov,
                                      self._innov_count, reseed, self._suspect is None, settled and not reseed,
                                      self._pulse, self._early, self._cmds, self._cmd_count, self._jac, self._mass,
                                      self._info_scale, used, self.failed_drives, out)
        if self._drive_classify is not None:
            self._refine_drive_fault(not reseed)
        if reseed:
            self._used, self._settle = used, DRIVE_SETTLE
            return
        if not settled:
            self._settle -= 1
            self._innov_count = 0
            self._candidate = None
            return
        if efforts is not None and self._effort_test(stamp, efforts):
            return
        if out[0] >= DRIVE_LR or self.trace is not None:
            self._drive_decision(stamp)
        else:
            self._partial = []
            self._candidate = None

    def _held_command(self, efforts: np.ndarray) -> None:
        """Drives whose reported efforts are a command sent earlier (up to ``LATE_DEPTH``
        steps) held it over the last period (late answers): the model's acceleration and
        prediction of that period and the command history take it instead of the one sent."""
        if self._sent_count < 2 or not self._accel_ok:
            return
        row = _held_row(efforts, self._sent, self._sent_count, self.failed_drives, EFFORT_TOLERANCE)
        if row < 0:
            return
        before = self._sent[row]
        self._late = True
        self.late_answers += 1
        d, h = self._dyn, self.period
        accel = np.linalg.solve(d.mass, d.gravity - d.bias + d.jacobian.T @ (before - self._fric))
        prev = self._accel_before if self._accel_before_ok else accel
        self._pred_second[:] = h * h * (d.jacobian @ (0.5 * (prev + accel)) + d.jdot_qdot)
        self._accel[:] = accel
        self._cmds[-1] = before

    def _effort_test(self, stamp: float, efforts: np.ndarray) -> bool:
        """The drives' own report: an effort that differs from the command sent (and from
        the one before it: a late answer)."""
        if self._cmd_count == 0 or self._late:
            self._effort_steps[:] = 0
            return False
        sent = self._cmds[-1]
        i = _effort_count(efforts, sent, self._limit, self.failed_drives, self._effort_steps, EFFORT_TOLERANCE,
                          EFFORT_STEPS)
        if i < 0:
            return False
        delivered = float(efforts[i] / sent[i]) if abs(sent[i]) > 1e-9 else 0.0
        unit = self.mechanism.drive_units[2]
        self._drive_fault(stamp, i, EFFORT_STEPS, float(sent[i] - efforts[i]),
                          EFFORT_TOLERANCE + 0.05 * abs(sent[i]), delivered, "effort",
                          f"reports {efforts[i]:.3f} {unit} for a command of {sent[i]:.3f} {unit}")
        return True

    def _drive_decision(self, stamp: float) -> None:
        """Declare a drive fault when the likelihood ratio of 'drive i delivers only (1 - g) of
        its commands from command o on' (``_drive_glr``, maximised over the onsets o of the
        window and the drives) is decisive, its deficit beyond the model's share and g a loss."""
        best, runner, steps, i, lost, _lost_next, command, change, unexplained = self._glr_out
        if not np.isfinite(best):
            return
        steps, i = int(steps), int(i)
        deficit = lost * command
        # the model's share grows with every torque, internal torque included, and with speed
        share = LOSS_MODEL_ERROR if lost >= LOSS_FRACTION else DRIVE_MODEL_ERROR
        bound = DRIVE_MIN_DEFICIT + share * change + DRIVE_SPEED_ERROR * self._speed2
        if self.trace is not None:
            self.trace.append(("drive_glr", stamp, best, runner, i, steps, deficit, command, bound, lost,
                               unexplained, change, self._speed2))
        # a loss of up to all of the command (a little more for the estimate's noise)
        previous, self._candidate = self._candidate, None
        if not (best >= DRIVE_LR and best - runner >= DRIVE_ISOLATION and abs(deficit) >= bound
                and unexplained <= DRIVE_FIT + DRIVE_FIT_SHARE * best):
            self._partial = []
            return
        onset = stamp - steps * self.period
        self._candidate = (i, onset, lost)
        # a loss is confirmed by the next step's agreeing on the drive and the onset, with this
        # step's fraction or the mean of the two a loss (the first estimates scatter with the
        # onset, which they hardly tell by a step yet; on a small command, by about a quarter
        # of the steps since it)
        tolerance = max(ONSET_AGREEMENT, ONSET_AGREEMENT_SHARE * steps) * self.period
        agree = previous is not None and previous[0] == i and abs(previous[1] - onset) <= tolerance + 1e-9
        mean = 0.5 * (previous[2] + lost) if agree else lost
        if agree and lost < LOSS_FRACTION <= mean:
            lost = mean
        elif lost >= LOSS_FRACTION and not agree:
            return
        if lost < MIN_GAIN_LOSS:
            self._partial = []
            return
        if lost < LOSS_FRACTION:
            partial = self._partial
            if partial and partial[0][0] != i:
                partial.clear()
            partial.append((i, lost))
            spread = max(g for _, g in partial) - min(g for _, g in partial)
            if spread > GAIN_SPREAD:
                self._partial = [(i, lost)]
                return
            if len(partial) < GAIN_STEPS:
                return
            lost = float(np.mean([g for _, g in partial]))
        unit = self.mechanism.drive_units[2]
        self._drive_fault(stamp, i, steps, deficit, bound, 1.0 - lost, "observer",
                          f"delivers {deficit:+.3f} {unit} less than its command of {command:+.3f} {unit} "
                          f"(likelihood ratio {best:.0f}, bound {DRIVE_LR:g})")

    def _drive_fault(self, stamp: float, i: int, steps: int, residual: float, threshold: float,
                     delivered: float, source: str, what: str) -> None:
        """Declare drive i failed ``steps`` commands ago, delivering that fraction of them: it
        is commanded zero from now on; the fault is recorded once its kind is told (at once
        when the drive reported its effort, after ``DRIVE_CLASSIFY_STEPS`` otherwise)."""
        names = self.mechanism.drive_names
        unit = self.mechanism.drive_units[2]
        if source == "observer" and self._innov_count > 0:
            # the drive test weighs only a few onsets before its window; one between them
            # leaves out deficits (or takes in commands before the fault), which the fraction
            # makes up for: now that the drive is named, its onset and fraction from every
            # onset the commands kept
            fit = np.empty(3)
            _onset_fit(self._pulse, self._cmds, self._cmd_count, self._innov, self._innov_count, self._jac,
                       self._mass, self._info_scale, self._used, i, fit)
            if fit[0] >= self._glr_out[0]:
                steps, delivered = int(fit[1]), 1.0 - float(fit[2])
        onset = stamp - steps * self.period
        if self.spare_drives <= 0:
            self._stop(BEYOND, i, stamp, onset, residual, unit, threshold, source,
                       f"{names[i]}: {what}; no spare drive left: the drives left brake, then zero torque")
            return
        self.failed_drives[i] = True
        self._failed_count += 1
        lost = 1.0 - max(0.0, min(1.0, delivered))
        steps = min(steps, self._cmd_count, COMMAND_HISTORY)
        pending = {"drive": i, "time": stamp, "onset": onset, "residual": residual, "unit": unit,
                   "threshold": threshold, "source": source, "what": what, "lost": lost, "done": 0,
                   "deficit": self._cmds[-steps:, i].copy(), "corr": 0.0, "energy": 0.0,
                   "direction": np.linalg.solve(self._mass, -self._jac[i]),
                   "info": (self._jac.T @ self._jac) * self._info_scale}
        self._drive_classify = pending
        self._start_lock_watch(i, onset)
        self._watch_locked(stamp)
        if source == "effort" and self._drive_classify is not None:
            self._drive_classify = None
            self._record_drive_fault(pending)
        # the deficit stops now; what the observer made of it so far is known (it is linear):
        # its estimate becomes what it would be had it known the fault from the onset
        _correct_observer(self._x, self._pulse_error, self._cmds, steps, self._jac, self._mass, i, lost)
        self._innov_count = 0
        self._settle = DRIVE_SETTLE
        self._effort_steps[:] = 0

    def _refine_drive_fault(self, measured: bool) -> None:
        """One more innovation after a drive's declaration: it shows the error of the fraction
        lost that the observer was corrected with, times the deficit's known response."""
        c = self._drive_classify
        c["done"] += 1
        if measured:
            lags = np.arange(c["done"] + c["deficit"].size - 1, c["done"] - 1, -1)   # oldest command first
            shape = float(self._pulse[lags] @ c["deficit"]) * c["direction"]
            c["corr"] += float(shape @ c["info"] @ self._innov[-1])
            c["energy"] += float(shape @ c["info"] @ shape)
        if c["done"] >= DRIVE_CLASSIFY_STEPS or not measured:
            if c["energy"] > 0.0:
                c["lost"] = max(0.0, min(MAX_LOSS, c["lost"] + c["corr"] / c["energy"]))
            self._record_drive_fault(c)
            self._drive_classify = None

    def _record_drive_fault(self, c: dict) -> None:
        lost = min(1.0, c["lost"])
        loss = lost >= LOSS_FRACTION
        name = self.mechanism.drive_names[c["drive"]]
        share = "" if loss else f", {(1.0 - lost) * 100:.0f} % of its command delivered"
        self.faults.append(Fault("torque_loss" if loss else "torque_gain", c["drive"], c["time"], c["onset"],
                                 c["residual"], c["unit"], c["threshold"], math.nan if loss else 1.0 - lost,
                                 c["source"], f"{name}: {c['what']}{share}: commanded zero from now on, the "
                                 "other drives carry the platform"))

    def _start_lock_watch(self, i: int, onset: float) -> None:
        """Watch drive i's reading from ``LOCK_SETTLE`` steps after ``onset`` on (the steps
        already kept count at once), against the model's free drive from ``onset`` on."""
        h = self.period
        # the model's acceleration error on this drive's reading, in its second difference
        sigma = ACCEL_SIGMA * float(np.linalg.norm(self._jac[i] / self._scale)) * h * h
        watch = {"drive": i, "onset": onset - 0.5 * h, "from": onset + (LOCK_SETTLE - 0.5) * h, "anchor": None,
                 "span": 0.0, "asked": 0.0, "steps": 0, "h": h, "sigma": sigma, "free": None, "free_asked": 0.0}
        self._lock_watch = watch
        hist, stamps = self._lock_hist, self._lock_stamps
        for j in range(self._lock_count, 0, -1):
            k = (self._lock_next - j) % LOCK_HISTORY
            self._lock_fold(watch, stamps[k], hist[k, 0, i], hist[k, 1, i], hist[k, 2, i], hist[k, 3, i])

    @staticmethod
    def _lock_fold(watch: dict, stamp: float, reading: float, reference: float, free: float, rate: float) -> None:
        """One step's reading, reference angle and free-drive prediction into the watch.

        The free drive's prediction starts at the fault's onset, at the reading and the
        estimate's drive rate there, and adds the model's second differences of a free
        drive (its commands zero, the others' as sent); a step without one (the model's
        prediction restarted) goes on from the predicted angle at that step's rate. The
        reading, the reference and the prediction are compared from the watch's anchor on."""
        if not (stamp >= watch["onset"] and math.isfinite(reading)):
            return
        h, f = watch["h"], watch["free"]
        if f is None or not math.isfinite(free):
            watch["free"] = f = [reading if f is None else f[0], h * rate, 0] if math.isfinite(rate) else None
        else:
            # angle, increment over the next period, steps predicted (the first increment
            # carries half the period's second difference: the rate is the one at its start)
            f[1] += free if f[2] else 0.5 * free
            f[0] += f[1]
            f[2] += 1
        if not (stamp >= watch["from"] and math.isfinite(reference)):
            return
        predicted = math.nan if f is None else f[0]
        if watch["anchor"] is None:
            watch["anchor"] = (reading, reference, predicted)
            return
        watch["span"] = max(watch["span"], abs(reading - watch["anchor"][0]))
        watch["asked"] = max(watch["asked"], abs(reference - watch["anchor"][1]))
        watch["steps"] += 1
        if math.isfinite(predicted) and not math.isfinite(watch["anchor"][2]):
            watch["anchor"] = (*watch["anchor"][:2], predicted)       # a prediction from here on
        if math.isfinite(predicted):
            watch["free_asked"] = max(watch["free_asked"], abs(predicted - watch["anchor"][2]))

    def _free_way(self, watch: dict) -> float:
        """How far the model's free drive went from the anchor on, less what the model's
        error and the encoder's resolution make of the prediction (0 without one)."""
        f = watch["free"]
        if f is None:
            return 0.0
        return max(0.0, watch["free_asked"] - self._res - 0.5 * watch["sigma"] * f[2] ** 2)

    def _watch_locked(self, stamp: float) -> None:
        """The watched drive is locked when its reading stood still where the reference moved
        it and where the model would have moved it had it been free (its commands zero, the
        others' as sent: a drive that only lost torque moves so, a braked one does not); the
        watch ends when it moved."""
        watch = self._lock_watch
        i = watch["drive"]
        if self.excluded_encoders[i]:
            self._lock_watch = None          # its reading tells nothing
            return
        asked, span = watch["asked"], watch["span"]
        if watch["steps"] < LOCK_STEPS or asked < LOCK_COUNTS * self._res:
            return
        free = self._free_way(watch)
        if self.trace is not None:
            self.trace.append(("lock_watch", stamp, i, span, asked, free, watch["steps"], watch["free_asked"]))
        if span >= MOVED_SHARE * asked or (free >= LOCK_COUNTS * self._res and span >= MOVED_SHARE * free):
            self._lock_watch = None
        elif free >= LOCK_COUNTS * self._res and span <= LOCK_SHARE * min(asked, free):
            self._declare_locked(stamp, i, watch)

    def _declare_locked(self, stamp: float, i: int, watch: dict) -> None:
        """Record drive i (already commanded zero) as locked; the controller stops and holds."""
        c = self._drive_classify
        if c is not None and c["drive"] == i:
            self._drive_classify = None           # a lock, not a loss of some fraction
            onset = c["onset"]
        else:
            earlier = [f.onset for f in self.faults if f.drive == i]
            onset = earlier[-1] if earlier else stamp
        self.locked_drives[i] = True
        self._lock_watch = None
        res, name = self._res, self.mechanism.drive_names[i]
        span, asked, free = watch["span"], watch["asked"], self._free_way(watch)
        self.faults.append(Fault(
            "locked", i, stamp, onset, span, "rad", LOCK_SHARE * min(asked, free), float(watch["anchor"][0]),
            "stillness",
            f"{name} locked at t = {stamp:.3f} s: controlled stop, holding (its reading stayed within "
            f"{span / res:.0f} counts over {watch['steps'] * self.period * 1e3:.0f} ms where the reference asked "
            f"up to {asked / res:.0f} and a free drive would have gone {free / res:.0f}; commanded zero)"))

    def record_command(self, torques: np.ndarray, estimate, reference_angles: np.ndarray | None = None) -> None:
        """The torques sent at this step and the model's acceleration under them.

        Args:
            torques: (n,) the efforts sent [N m or N].
            estimate: this step's state estimate.
            reference_angles: (n,) the drive angles of this step's reference (its IK), None
                when the step ran no law.
        """
        if self.fatal:
            return
        mech, d = self.mechanism, self._dyn
        dynamics_ok = mech.dynamics_into(self.model, d, estimate.pose, estimate.velocity)
        k = self._lock_next
        stamp = math.nan if self._last_stamp is None else self._last_stamp
        _keep_row(self._lock_hist, self._lock_stamps, k, self._reading,
                  self._reading if reference_angles is None else reference_angles, reference_angles is not None, stamp,
                  self._pred_second, self._pred_ok, self._own, self._cmds, self._cmd_count, self._pred_mid)
        row = self._lock_hist[k]
        row[3] = d.drive_rates if dynamics_ok else np.nan
        self._lock_next = (k + 1) % LOCK_HISTORY
        self._lock_count = min(self._lock_count + 1, LOCK_HISTORY)
        watch = self._lock_watch
        if watch is not None:
            i = watch["drive"]
            self._lock_fold(watch, stamp, row[0, i], row[1, i], row[2, i], row[3, i])
        if not dynamics_ok:
            self._accel_ok = self._null_ok = self._pred_ok = False
            return
        rates = d.drive_rates
        if self._accel_ok:
            # friction at the period's middle: a start or a reversal switches Coulomb friction
            # within the period, which the rate at its start does not know
            rates = _mid_rates(rates, d.jacobian, self._accel, d.jdot_qdot, self.period)
        fric = mech.friction(self.model, rates)
        u = np.asarray(torques, dtype=float)
        self._accel_before_ok = self._accel_ok
        self._fric = fric
        _keep_sent(self._sent, u, self._accel_before, self._accel)
        self._sent_count = min(self._sent_count + 1, LATE_DEPTH + 1)
        self._pred_mid = self._accel_ok
        _free_gain(d.mass, d.jacobian, self.period, self._own)
        _after_command(d.mass, d.bias, d.gravity, d.jacobian, d.drive_positions, d.jdot_qdot, u, fric, self.period,
                       self._accel_ok, self._null_ok, self.mechanism.redundancy == 1, self._accel, self._jac,
                       self._mass, self._ik, self._jdqd, self._null, self._pred_second, self._cmds)
        self._accel_ok = self._pred_ok = True
        self._null_ok = self.mechanism.redundancy == 1
        self._cmd_count = min(self._cmd_count + 1, COMMAND_HISTORY)


# -- compiled kernels -------------------------------------------------------------------------------
@njit(cache=True)
def _keep_row(hist, stamps, k, reading, reference, has_reference, stamp, pred, pred_ok, gain, cmds, cmd_count,
              mid):  # pragma: no cover - compiled
    """Row k of the lock watch's ring: the readings, the reference's angles (NaN without),
    and the second difference the model predicts for each drive's reading had its own
    commands been zero (a free drive: ``pred`` less the drive's commands times ``gain``,
    the diagonal of J M^-1 J^T h^2; NaN without a prediction)."""
    for i in range(reading.size):
        hist[k, 0, i] = reading[i]
        hist[k, 1, i] = reference[i] if has_reference else np.nan
        if pred_ok and cmd_count >= 1:
            last = cmds[cmds.shape[0] - 1, i]
            before = cmds[cmds.shape[0] - 2, i] if mid and cmd_count >= 2 else last
            hist[k, 2, i] = pred[i] - gain[i] * 0.5 * (before + last)
        else:
            hist[k, 2, i] = np.nan
    stamps[k] = stamp


@njit(cache=True)
def _free_gain(mass, jac, h, out):  # pragma: no cover - compiled
    """h^2 times the diagonal of J M^-1 J^T: a drive's own command's share of its second
    difference over a period."""
    n, m = jac.shape
    sol = np.empty((m, n))
    _solve_small(mass, np.ascontiguousarray(jac.T), sol)
    for i in range(n):
        acc = 0.0
        for r in range(m):
            acc += jac[i, r] * sol[r, i]
        out[i] = h * h * acc


@njit(cache=True)
def _keep_sent(sent, u, accel_before, accel):  # pragma: no cover - compiled
    """The command sent joins ``sent`` (newest last); the model acceleration before it is kept."""
    for k in range(sent.shape[0] - 1):
        for i in range(u.size):
            sent[k, i] = sent[k + 1, i]
    for i in range(u.size):
        sent[-1, i] = u[i]
    for r in range(accel.size):
        accel_before[r] = accel[r]


@njit(cache=True)
def _held_row(efforts, sent, count, failed, tolerance):  # pragma: no cover - compiled
    """The row of ``sent`` (commands, newest last, ``count`` valid) that the efforts are, on
    every working drive, within ``tolerance`` plus 5 % of; -1 when it is the newest (the
    answer came in time) or none is."""
    rows, n = sent.shape
    for k in range(1, count + 1):
        row = rows - k
        match = True
        for i in range(n):
            if not failed[i] and abs(efforts[i] - sent[row, i]) > tolerance + 0.05 * abs(sent[row, i]):
                match = False
                break
        if match:
            return row if k > 1 else -1
    return -1


@njit(cache=True)
def _effort_count(efforts, sent, limit, failed, steps, tolerance, needed):  # pragma: no cover - compiled
    """Count, per working drive, the steps in a row whose reported effort is off the command
    sent (beyond ``tolerance`` plus 5 %; a drive at its limit reports the limit, which is no
    fault); the drive whose count reached ``needed``, when it is the only one, else -1."""
    named, count = -1, 0
    for i in range(sent.size):
        e, u = efforts[i], sent[i]
        clipped = abs(e) >= min(abs(u), limit[i]) - tolerance and e * u >= 0
        off = abs(u - e) > tolerance + 0.05 * abs(u) and not clipped and not failed[i]
        steps[i] = steps[i] + 1 if off else 0
        if steps[i] >= needed:
            named, count = i, count + 1
    return named if count == 1 else -1


@njit(cache=True)
def _push(buf, value):  # pragma: no cover - compiled
    """Shift the rows (or entries) of buf one up and put value last."""
    for k in range(buf.shape[0] - 1):
        buf[k] = buf[k + 1]
    buf[-1] = value


def _bits(mask: np.ndarray) -> int:
    """A drive mask as an integer (bit i: drive i)."""
    return int(np.dot(mask, 1 << np.arange(mask.size)))


@njit(cache=True)
def _finite(values):  # pragma: no cover - compiled
    """All entries finite (no allocation)."""
    bad = 0
    for v in values:
        bad += 0 if np.isfinite(v) else 1
    return bad == 0


@njit(cache=True)
def _mid_rates(rates, jac, accel, jdqd, h):  # pragma: no cover - compiled
    """Drive rates half a period on: rates + h/2 (J q_ddot + J_dot q_dot)."""
    out = np.empty(rates.size)
    for i in range(rates.size):
        acc = jdqd[i]
        for r in range(accel.size):
            acc += jac[i, r] * accel[r]
        out[i] = rates[i] + 0.5 * h * acc
    return out


@njit(cache=True)
def _encoder_sample(phi, rates, rates_ok, prev, prev_count, prev_rates, prev_rates_ok, pred, pred_ok, ik, jdqd,
                    null, h, s_hist, s_count, fit0, second, first, threshold, suspect, stamp, jac, ev_second,
                    ev_first, ev_phi, ev_jac, ev_null, ev_scalars):  # pragma: no cover - compiled
    """One sample of the encoder test.

    s = n^T (phi - IK - J_dot q_dot h^2 / 2) (IK, J_dot q_dot and n at the last estimate), its
    deviation from the baseline (NaN until the history is full), the second differences'
    innovations (into second) and the rates' agreement (into first). A consistent sample
    (deviation within the threshold, no inconsistency being isolated) joins the baseline
    history and the evidence ring. Returns (s, deviation, has_second, has_first, the mean
    square of first).
    """
    n = phi.size
    s = 0.0
    for i in range(n):
        s += null[i] * (phi[i] - ik[i] - 0.5 * h * h * jdqd[i])
    deviation = np.nan
    size = fit0.size
    if s_count >= s_hist.size:
        base = 0.0
        for k in range(size):
            base += fit0[k] * s_hist[k]
        deviation = s - base
    has_second = prev_count >= 2 and pred_ok
    if has_second:
        for i in range(n):
            second[i] = phi[i] - 2.0 * prev[1, i] + prev[0, i] - pred[i]
    has_first = rates_ok and prev_rates_ok and prev_count >= 1
    first_ms = 0.0
    if has_first:
        for i in range(n):
            first[i] = phi[i] - prev[1, i] - 0.5 * h * (rates[i] + prev_rates[i])
            first_ms += first[i] * first[i] / n
    if not suspect and not abs(deviation) > threshold:
        _push(s_hist, s)
        _push(ev_second, second)
        _push(ev_first, first)
        _push(ev_phi, phi)
        _push(ev_jac, jac)
        _push(ev_null, null)
        for k in range(ev_scalars.shape[0] - 1):
            for c in range(4):
                ev_scalars[k, c] = ev_scalars[k + 1, c]
        ev_scalars[-1, 0] = stamp
        ev_scalars[-1, 1] = s
        ev_scalars[-1, 2] = 1.0 if has_second else 0.0
        ev_scalars[-1, 3] = 1.0 if has_first else 0.0
    return s, deviation, has_second, has_first, first_ms


@njit(cache=True)
def _solve_small(a, b, out):  # pragma: no cover - compiled
    """out = a^-1 b (columns of b) for a small square a, by elimination with partial pivoting
    (no allocation beyond two copies; LAPACK's call costs more than the arithmetic here)."""
    m = a.shape[0]
    k = b.shape[1]
    w = a.copy()
    out[:, :] = b
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(w[r, c]) > abs(w[p, c]):
                p = r
        if p != c:
            for j in range(m):
                w[c, j], w[p, j] = w[p, j], w[c, j]
            for j in range(k):
                out[c, j], out[p, j] = out[p, j], out[c, j]
        for r in range(c + 1, m):
            f = w[r, c] / w[c, c]
            for j in range(c, m):
                w[r, j] -= f * w[c, j]
            for j in range(k):
                out[r, j] -= f * out[c, j]
    for c in range(m - 1, -1, -1):
        for j in range(k):
            acc = out[c, j]
            for q in range(c + 1, m):
                acc -= w[c, q] * out[q, j]
            out[c, j] = acc / w[c, c]


@njit(cache=True)
def _det_small(a):  # pragma: no cover - compiled
    """Determinant of a small square matrix by elimination with partial pivoting."""
    m = a.shape[0]
    w = a.copy()
    det = 1.0
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(w[r, c]) > abs(w[p, c]):
                p = r
        if w[p, c] == 0.0:
            return 0.0
        if p != c:
            for j in range(m):
                w[c, j], w[p, j] = w[p, j], w[c, j]
            det = -det
        det *= w[c, c]
        for r in range(c + 1, m):
            f = w[r, c] / w[c, c]
            for j in range(c, m):
                w[r, j] -= f * w[c, j]
    return det


@njit(cache=True)
def _start_observer(x, pose, vel):  # pragma: no cover - compiled
    for r in range(pose.size):
        x[0, r] = pose[r]
        x[1, r] = vel[r]
        x[2, r] = 0.0


@njit(cache=True)
def _observer(x, accel, pose, gains, h, innov, count, reseed, measure, glr, pulse, early, cmds, cmd_count, jac,
              mass, info_scale, unused, failed, out):  # pragma: no cover - compiled
    """Predict the observer with the model's acceleration, then correct it with the pose and
    keep the innovation (newest last); reseed: take the pose as it is (measure False: keep
    the prediction). With ``glr``, then ``_drive_glr`` into out (out[0] = -inf when it did
    not run). Returns the number of innovations kept."""
    out[0] = -np.inf
    count = _observe(x, accel, pose, gains, h, innov, count, reseed, measure)
    if glr and count > 0 and cmd_count >= count:
        _drive_glr(pulse, early, SEEN_STEPS, cmds, cmd_count, innov, count, jac, mass, info_scale, unused, failed,
                   out)
    return count


@njit(cache=True)
def _observe(x, accel, pose, gains, h, innov, count, reseed, measure):  # pragma: no cover - compiled
    m = pose.size
    for r in range(m):
        a = accel[r] + x[2, r]
        x[0, r] += h * x[1, r] + 0.5 * h * h * a
        x[1, r] += h * a
    if reseed:
        if measure:
            for r in range(m):
                x[0, r] = pose[r]
        return 0
    for k in range(innov.shape[0] - 1):
        for r in range(m):
            innov[k, r] = innov[k + 1, r]
    for r in range(m):
        g = pose[r] - x[0, r]
        innov[-1, r] = g
        for c in range(3):
            x[c, r] += gains[c] * g
    return min(count + 1, innov.shape[0])


@njit(cache=True)
def _correct_observer(x, pulse_error, cmds, steps, jac, mass, drive, lost):  # pragma: no cover - compiled
    """Add to the observer's estimate its error from drive ``drive`` losing the fraction
    ``lost`` of its last ``steps`` commands (the acceleration -M^-1 J^T e_i lost u_i each)."""
    n, m = jac.shape
    rhs = np.empty((m, 1))
    for r in range(m):
        rhs[r, 0] = -jac[drive, r]
    per_nm = np.empty((m, 1))
    _solve_small(mass, rhs, per_nm)
    w = cmds.shape[0]
    for j in range(steps):
        u = cmds[w - 1 - j, drive] * lost       # the command j + 1 steps ago
        for r in range(m):
            acc = per_nm[r, 0] * u
            for c in range(3):
                x[c, r] += pulse_error[j, c] * acc


@njit(cache=True)
def _null_vector(jac, out):  # pragma: no cover - compiled
    """Unit n with J^T n = 0 for J (m + 1, m): the signed m x m minors."""
    rows, m = jac.shape
    sub = np.empty((m, m))
    norm = 0.0
    for i in range(rows):
        r2 = 0
        for r in range(rows):
            if r == i:
                continue
            for c in range(m):
                sub[r2, c] = jac[r, c]
            r2 += 1
        v = _det_small(sub) * (1.0 if i % 2 == 0 else -1.0)
        out[i] = v
        norm += v * v
    norm = np.sqrt(norm)
    for i in range(rows):
        out[i] /= norm


@njit(cache=True)
def _after_command(mass, bias, gravity, jac, ik, jdqd, u, fric, h, accel_ok, null_ok, redundant_one, accel, jac_out,
                   mass_out, ik_out, jdqd_out, null, pred, cmds):  # pragma: no cover - compiled
    """The model's acceleration M^-1 (g - c + J^T (u - f)) under the command, the second
    difference it predicts for the next sample (the accelerations either side of this
    sample, averaged, plus J_dot q_dot), the oriented null vector n, and the command kept."""
    n, m = jac.shape
    rhs = np.empty((m, 1))
    for r in range(m):
        acc = gravity[r] - bias[r]
        for i in range(n):
            acc += jac[i, r] * (u[i] - fric[i])
        rhs[r, 0] = acc
    sol = np.empty((m, 1))
    _solve_small(mass, rhs, sol)
    new = sol[:, 0]
    for i in range(n):
        mid = 0.0
        for r in range(m):
            mid += jac[i, r] * 0.5 * ((accel[r] if accel_ok else new[r]) + new[r])
        pred[i] = h * h * (mid + jdqd[i])
    for r in range(m):
        accel[r] = new[r]
    jac_out[:, :] = jac
    mass_out[:, :] = mass
    ik_out[:] = ik
    jdqd_out[:] = jdqd
    if redundant_one:
        prev = null.copy()
        _null_vector(jac, null)
        if null_ok:
            dot = 0.0
            for i in range(n):
                dot += null[i] * prev[i]
            if dot < 0.0:
                for i in range(n):
                    null[i] = -null[i]     # the orientation follows the motion
    for k in range(cmds.shape[0] - 1):
        for i in range(n):
            cmds[k, i] = cmds[k + 1, i]
    for i in range(n):
        cmds[-1, i] = u[i]


@njit(cache=True)
def _onset_fit(pulse, cmds, cmd_count, innov, size, jac, mass, info_scale, unused, drive,
               out):  # pragma: no cover - compiled
    """For one drive, twice the log-likelihood ratio of 'it delivers (1 - g) of its commands
    from command r0 on' at every onset r0 the kept commands allow (``_drive_glr``'s terms,
    one drive, the fresh fault only). Writes out = (lr, commands since the onset, g) of the
    best with 0 < g <= MAX_LOSS; out[0] = -inf when none."""
    c_rows = cmds.shape[0]
    w, m = innov.shape
    lo = w - size
    first = c_rows - size
    out[0], out[1], out[2] = -np.inf, 0.0, 0.0
    info = np.zeros((m, m))
    for r in range(m):
        for c in range(m):
            acc = 0.0
            for i in range(jac.shape[0]):
                if not (unused >> i) & 1:
                    acc += jac[i, r] * jac[i, c]
            info[r, c] = info_scale * acc
    rhs = np.empty((m, 1))
    for r in range(m):
        rhs[r, 0] = -jac[drive, r]
    direction = np.empty((m, 1))                        # -M^-1 J^T e_drive
    _solve_small(mass, rhs, direction)
    pull = np.zeros(m)                                  # info d
    weight = 0.0
    for r in range(m):
        for c in range(m):
            pull[r] += info[r, c] * direction[c, 0]
        weight += direction[r, 0] * pull[r]
    proj = np.zeros(size)
    for a in range(size):
        for r in range(m):
            proj[a] += innov[lo + a, r] * pull[r]
    for r0 in range(c_rows - cmd_count, c_rows):
        corr = 0.0
        energy = 0.0
        for a in range(size):
            last = first + a
            if last < r0:
                continue
            e = 0.0
            for b in range(r0, last + 1):
                e += pulse[last - b] * cmds[b, drive]
            corr += e * proj[a]
            energy += e * e
        if energy <= 0.0:
            continue
        en = energy * weight + 1e-300
        lr = corr * corr / en
        g = corr / en
        if lr > out[0] and 0.0 < g <= MAX_LOSS:
            out[0], out[1], out[2] = lr, float(c_rows - r0), g


@njit(cache=True)
def _drive_glr(pulse, early, seen, cmds, cmd_count, innov, size, jac, mass, info_scale, unused, failed,
               out):  # pragma: no cover - compiled
    """Twice the log-likelihood ratio of 'drive i delivers (1 - g) of its commands from command
    r0 on' against no fault, over the newest ``size`` innovations (rows W - size .. W - 1 of
    innov), maximised over the drives and the onsets r0: each command of the window, and
    ``early`` steps before it (rows of cmds, newest last, ``cmd_count`` of them valid); and
    of 'its deficit changes by g (u_i(b) - u_i(r0 - 1)) from r0 on' (an older fault the
    observer has taken up).

    pulse (C,): the innovation l + 1 steps after a unit acceleration pulse. The innovations'
    information is info_scale J_r^T J_r with J_r the rows of the encoders the pose came from
    (bit i of ``unused`` set: encoder i left out); a lost N m of drive i accelerates by
    -M^-1 J^T e_i. Only losses 0 < g <= MAX_LOSS count.

    Writes out = (lr, runner-up lr at that onset, commands since the onset, i, g, g of the
    onset one later, the largest of drive i's commands from the onset to ``seen`` steps ago (its
    change since the command before the onset for an older fault), the largest change of the
    commands since the one before the onset (sum of |u_j(b) - u_j(r0 - 1)|), and what drive
    i's direction leaves unexplained: the ratio of the same history in any direction minus
    lr, chi^2 with m - 1 degrees of freedom under the hypothesis); out[0] = -inf: none.
    """
    c_rows, n = cmds.shape
    w, m = innov.shape
    lo = w - size                        # first innovation used
    first = c_rows - size                # the command before it
    out[:] = 0.0
    out[0] = -np.inf
    info = np.zeros((m, m))
    for r in range(m):
        for c in range(m):
            acc = 0.0
            for i in range(n):
                if not (unused >> i) & 1:
                    acc += jac[i, r] * jac[i, c]
            info[r, c] = info_scale * acc
    direction = np.empty((m, n))                        # -M^-1 J^T
    _solve_small(mass, -jac.T.copy(), direction)
    proj = np.zeros((size, n))                          # d_i^T info innovation
    weight = np.zeros(n)                                # d_i^T info d_i
    for i in range(n):
        for r in range(m):
            acc = 0.0
            for c in range(m):
                acc += info[r, c] * direction[c, i]
            weight[i] += direction[r, i] * acc
            for a in range(size):
                proj[a, i] += innov[lo + a, r] * acc
    onsets = np.empty(size + early.size, dtype=np.int64)
    count = 0
    for k in range(early.size - 1, -1, -1):
        if first - early[k] >= c_rows - cmd_count:
            onsets[count] = first - early[k]
            count += 1
    for a in range(size):
        onsets[count] = first + a
        count += 1
    slot = np.full(c_rows, -1, dtype=np.int64)          # command row -> onset slot
    for o in range(count):
        slot[onsets[o]] = o
    lowest = onsets[0]
    # each onset twice: the deficit from the onset on (a fresh fault; slots 0..count-1), and
    # its change since the onset (an older one the observer has taken up: only the commands'
    # change shows; slots count..2 count - 1)
    total = 2 * count
    lr = np.full((total, n), -np.inf)
    gain = np.zeros((total, n))
    full = np.zeros((total, n))
    corr = np.zeros(total)
    energy = np.zeros(total)
    vec = np.zeros((total, m))
    best, bo, bi = -np.inf, 0, 0
    for i in range(n):
        if failed[i]:
            continue
        corr[:] = 0.0
        energy[:] = 0.0
        vec[:, :] = 0.0
        for a in range(size):
            last = first + a             # the newest command innovation a shows
            run = 0.0                    # sum of pulse[last - b] u(b) for b = r .. last
            step = 0.0                   # sum of pulse[last - b]: the step response
            for r in range(last, lowest - 1, -1):
                run += pulse[last - r] * cmds[r, i]
                step += pulse[last - r]
                o = slot[r]
                if o < 0:
                    continue
                for kind in range(2):
                    if kind == 0:
                        e, q = run, o
                    elif r > c_rows - cmd_count:
                        e, q = run - step * cmds[r - 1, i], o + count
                    else:
                        continue
                    corr[q] += e * proj[a, i]
                    energy[q] += e * e
                    for c in range(m):
                        vec[q, c] += e * innov[lo + a, c]
        for q in range(total):
            if energy[q] <= 0.0:
                continue
            # the same command history in any direction: what a single drive must explain
            quad = 0.0
            for r in range(m):
                for c in range(m):
                    quad += vec[q, r] * info[r, c] * vec[q, c]
            full[q, i] = quad / energy[q]
            en = energy[q] * weight[i] + 1e-300
            lr[q, i] = corr[q] * corr[q] / en
            gain[q, i] = corr[q] / en
            # only a loss of some of the command, up to all of it (and the estimate's noise)
            if lr[q, i] > best and 0.0 < gain[q, i] <= MAX_LOSS:
                best, bo, bi = lr[q, i], q, i
    if best == -np.inf:
        return
    runner = -np.inf
    for i in range(n):
        if i != bi and lr[bo, i] > runner:
            runner = lr[bo, i]
    r0 = onsets[bo % count]
    # the commands the innovations have seen well: from the onset to ``seen`` steps back (the
    # newest hardly show yet); the largest of them, as the deficit is held against what the
    # model's error can make at any one step; of an older fault only its change since the
    # onset shows
    command = 0.0
    for b in range(r0, max(r0, c_rows - 1 - seen) + 1):
        value = cmds[b, bi] - (cmds[r0 - 1, bi] if bo >= count else 0.0)
        if abs(value) > abs(command):
            command = value
    change = 0.0
    ref = r0 - 1 if r0 > c_rows - cmd_count else r0
    for b in range(r0, c_rows):
        step = 0.0
        for i in range(n):
            step += abs(cmds[b, i] - cmds[ref, i])
        change = max(change, step)
    out[0] = best
    out[1] = runner
    out[2] = c_rows - r0
    out[3] = bi
    out[4] = gain[bo, bi]
    out[5] = gain[bo + 1, bi] if bo + 1 < count or count <= bo < 2 * count - 1 else gain[bo, bi]
    out[6] = command
    out[7] = change
    out[8] = full[bo, bi] - best
