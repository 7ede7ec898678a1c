"""The GPC's prediction model: linearise, discretise, predict (paper 000, eqs. 4-8).

The platform dynamics in the task coordinates q (m,) of a mechanism with n drives
(``crosshead_model.mechanism``; the Crosshead: m = 3, n = 4)

    q_ddot = M(q)^-1 (g(q) - c(q, q_dot) + J(q)^T (u - friction))

are linearised about the current state X0 = (q0, q_dot0) and the torque u0 expected to be
applied, keeping the affine drift term. In the deviation x = X - X0 this is exact to first
order:

    x_dot = A_c x + B_c u + a,    A_c = dF/dX (X0, u0),  B_c = dF/du (X0),  a = F(X0, 0)

(F is affine in u at a fixed state, so F(X0, u0) + B_c (u - u0) = a + B_c u). Held over a
prediction step h (zero-order hold) the model is x_{k+1} = Phi x_k + B_d u_k + d_d with
[Phi, B_d, d_d] the top rows of expm([[A_c, B_c, a], [0, 0, 0]] h) (computed exactly, no Euler
step), and y = q = q0 + C x with C = [I 0]. From x_0 = 0 the outputs over N steps are

    y_hat = G u + f,   G block (i, j) = C Phi^(i-j) B_d  (j <= i),   f_i = q0 + C x_free,i

the paper's eq. 8, with f including the drift: G is (mN, nN), f (mN,). The kernels are
compiled (numba): every control step calls them once, and numpy on 6x6 matrices would spend
its time in call overhead.

Two linearisations feed the same compiled discretisation and prediction:

- ``PredictionModel``: the Crosshead's, fully compiled on its packed model (``linearise``);
- ``MechanismPredictionModel``: any mechanism, through ``Mechanism.dynamics_into`` and
  ``Mechanism.friction`` in numpy (``MechanismDynamics``, the same central differences).
  It costs call overhead, not arithmetic: on the Delta 3-PRS the linearisation takes about
  0.1 ms and the feedforward's inverse dynamics 0.07 ms, a whole GPC step (N = 10) about
  0.3 ms against the compiled Crosshead's 0.12 ms.

Friction modes (how the friction torque enters the linearisation):
    ``frozen``: the friction torque at the current drive rates is held constant over the
        horizon (a known disturbance). The smoothed Coulomb term has a slope of
        c_C / w ~ 5 N m s/rad at rest, valid only within w = 0.01 rad/s; linearising it
        would tell the predictor the robot is heavily damped whenever it starts or reverses.
    ``linearised``: friction(J q_dot) is linearised with everything else.
    ``none``: the predictor ignores friction.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from crosshead_model import kernels as k

FRICTION_MODES = ("frozen", "linearised", "none")
_FRICTION_CODE = {"frozen": 0, "linearised": 1, "none": 2}

#: Central-difference steps for A_c: pose [m, m, rad] and velocity [m/s, m/s, rad/s]. The
#: dynamics are smooth on scales of centimetres and the friction smoothing width is
#: 0.01 rad/s (about 3e-3 m/s at the platform), so both steps sit far below the scales of
#: curvature and far above the rounding floor (relative error ~1e-9).
POSE_STEP = 1e-6
RATE_STEP = 1e-6


def friction_code(mode: str) -> int:
    """Integer code of a friction mode for the kernels."""
    return _FRICTION_CODE[mode]


@njit(cache=True)
def _accel(p, q, qd, u, fric_fixed, mode, out):
    """q_ddot (3,) with friction per mode; returns the number of unreachable legs."""
    table = np.empty((4, k.L_SIZE))
    jac = np.empty((4, 3))
    phid = np.empty(4)
    jdqd = np.empty(4)
    mass = np.empty((3, 3))
    bias = np.empty(3)
    gen = np.empty(3)
    bad = k.dynamics_terms(p, q, qd, table, jac, phid, jdqd, mass, bias, gen)
    rhs = np.empty(3)
    for r in range(3):
        rhs[r] = gen[r] - bias[r]
    for i in range(4):
        if mode == 0:
            f = fric_fixed[i]
        elif mode == 1:
            f = k.friction_torque(p, i, phid[i])
        else:
            f = 0.0
        for r in range(3):
            rhs[r] += jac[i, r] * (u[i] - f)
    k.solve3_spd(mass, rhs, out)
    return bad


@njit(cache=True)
def linearise(p, q0, qd0, u0, mode, a_c, b_c, drift):
    """Continuous affine model about (q0, qd0, u0): fills A_c (6, 6), B_c (6, 4), a (6,).

    Returns the number of unreachable-leg evaluations met (non-zero: the model is invalid).
    """
    table = np.empty((4, k.L_SIZE))
    jac = np.empty((4, 3))
    phid = np.empty(4)
    jdqd = np.empty(4)
    mass = np.empty((3, 3))
    bias = np.empty(3)
    gen = np.empty(3)
    bad = k.dynamics_terms(p, q0, qd0, table, jac, phid, jdqd, mass, bias, gen)
    fric0 = np.zeros(4)
    if mode == 0:
        for i in range(4):
            fric0[i] = k.friction_torque(p, i, phid[i])
    # B_c lower block = M^-1 J^T, one column per drive
    col = np.empty(3)
    rhs = np.empty(3)
    for i in range(4):
        for r in range(3):
            rhs[r] = jac[i, r]
        k.solve3_spd(mass, rhs, col)
        for r in range(3):
            b_c[r, i] = 0.0
            b_c[3 + r, i] = col[r]
    # drift a = F(X0, u = 0)
    zero_u = np.zeros(4)
    acc = np.empty(3)
    bad += _accel(p, q0, qd0, zero_u, fric0, mode, acc)
    for r in range(3):
        drift[r] = qd0[r]
        drift[3 + r] = acc[r]
    # A_c = dF/dX at u0 by central differences (upper block: d q/dt = q_dot exactly)
    for r in range(6):
        for c in range(6):
            a_c[r, c] = 0.0
    for r in range(3):
        a_c[r, 3 + r] = 1.0
    qp = q0.copy()
    qdp = qd0.copy()
    ap = np.empty(3)
    am = np.empty(3)
    for c in range(6):
        h = POSE_STEP if c < 3 else RATE_STEP
        if c < 3:
            qp[c] = q0[c] + h
            bad += _accel(p, qp, qd0, u0, fric0, mode, ap)
            qp[c] = q0[c] - h
            bad += _accel(p, qp, qd0, u0, fric0, mode, am)
            qp[c] = q0[c]
        else:
            qdp[c - 3] = qd0[c - 3] + h
            bad += _accel(p, q0, qdp, u0, fric0, mode, ap)
            qdp[c - 3] = qd0[c - 3] - h
            bad += _accel(p, q0, qdp, u0, fric0, mode, am)
            qdp[c - 3] = qd0[c - 3]
        for r in range(3):
            a_c[3 + r, c] = (ap[r] - am[r]) / (2.0 * h)
    return bad


@njit(cache=True)
def _matmul_into(a, b, out):
    n, m = a.shape
    p = b.shape[1]
    for i in range(n):
        for j in range(p):
            s = 0.0
            for q in range(m):
                s += a[i, q] * b[q, j]
            out[i, j] = s


@njit(cache=True)
def expm_small(mat, out):
    """Matrix exponential of a small dense matrix by scaling and squaring of a Taylor series.

    The matrix is scaled by 2^-s until its 1-norm is at most 1/4; the degree-12 Taylor
    polynomial then has a remainder below 0.25^13 / 13! ~ 3e-18 relative, so the result is
    accurate to rounding (checked against scipy.linalg.expm in the tests).
    """
    n = mat.shape[0]
    norm = 0.0
    for j in range(n):
        s = 0.0
        for i in range(n):
            s += abs(mat[i, j])
        norm = max(norm, s)
    sq = 0
    if norm > 0.25:
        sq = int(math.ceil(math.log2(norm / 0.25)))
    scale = 2.0 ** (-sq)
    a = mat * scale
    term = np.eye(n)
    tmp = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            out[i, j] = 1.0 if i == j else 0.0
    for deg in range(1, 13):
        _matmul_into(term, a, tmp)
        inv = 1.0 / deg
        for i in range(n):
            for j in range(n):
                term[i, j] = tmp[i, j] * inv
                out[i, j] += term[i, j]
    for _ in range(sq):
        _matmul_into(out, out, tmp)
        for i in range(n):
            for j in range(n):
                out[i, j] = tmp[i, j]


@njit(cache=True)
def discretise(a_c, b_c, drift, h, phi, b_d, d_d):
    """Zero-order-hold discretisation over h [s]: fills Phi (2m, 2m), B_d (2m, n), d_d (2m,)
    (the sizes are the arrays'; the Crosshead: 6 states, 4 drives)."""
    ns = a_c.shape[0]
    ni = b_c.shape[1]
    size = ns + ni + 1
    aug = np.zeros((size, size))
    for r in range(ns):
        for c in range(ns):
            aug[r, c] = a_c[r, c] * h
        for c in range(ni):
            aug[r, ns + c] = b_c[r, c] * h
        aug[r, ns + ni] = drift[r] * h
    e = np.empty((size, size))
    expm_small(aug, e)
    for r in range(ns):
        for c in range(ns):
            phi[r, c] = e[r, c]
        for c in range(ni):
            b_d[r, c] = e[r, ns + c]
        d_d[r] = e[r, ns + ni]


@njit(cache=True)
def markov_and_free(phi, b_d, d_d, q0, markov, free):
    """Blocks C Phi^k B_d for k = 0..N-1 into markov (N, m, n) and the free response into free (N, m).

    free[i] = q0 + C x_(i+1) with u = 0 from x_0 = 0 (drift only). The powers are never formed:
    W_k = Phi^k B_d is advanced by one product per step.
    """
    n_steps, m, ni = markov.shape
    ns = phi.shape[0]
    w = b_d.copy()
    w_next = np.empty((ns, ni))
    x = np.zeros(ns)
    x_next = np.empty(ns)
    for s in range(n_steps):
        for r in range(m):
            for c in range(ni):
                markov[s, r, c] = w[r, c]
        for r in range(ns):
            acc = d_d[r]
            for c in range(ns):
                acc += phi[r, c] * x[c]
            x_next[r] = acc
        for r in range(ns):
            x[r] = x_next[r]
        for r in range(m):
            free[s, r] = q0[r] + x[r]
        if s + 1 < n_steps:
            _matmul_into(phi, w, w_next)
            for r in range(ns):
                for c in range(ni):
                    w[r, c] = w_next[r, c]


def toeplitz_indices(horizon: int, outputs: int = 3, inputs: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays that scatter the Markov blocks (N, m, n) into G (mN, nN) (row-major flat),
    m = ``outputs`` task coordinates, n = ``inputs`` drives (the Crosshead's by default).

    ``G.reshape(-1)[dest] = markov.reshape(-1)[src]`` fills the block lower triangle; the
    upper triangle stays zero (set once when G is allocated).
    """
    n, mo, ni = horizon, outputs, inputs
    i, j, r, c = np.meshgrid(np.arange(n), np.arange(n), np.arange(mo), np.arange(ni), indexing="ij")
    keep = i >= j
    i, j, r, c = i[keep], j[keep], r[keep], c[keep]
    dest = (mo * i + r) * (ni * n) + ni * j + c
    src = ((i - j) * mo + r) * ni + c
    return dest.astype(np.intp), src.astype(np.intp)


class _Prediction:
    """The buffers of a prediction over a fixed horizon, for m task coordinates and n drives.

    Attributes (after ``update``):
        a_c (2m, 2m), b_c (2m, n), drift (2m,): continuous affine model of the deviation.
        phi (2m, 2m), b_d (2m, n), d_d (2m,): its discretisation over ``step``.
        G (mN, nN), f (mN,): the prediction y_hat = G u + f (u stacked u_0..u_(N-1)).
    """

    def __init__(self, num_task: int, num_drives: int, horizon: int, step: float, friction: str):
        if friction not in FRICTION_MODES:
            raise ValueError(f"friction must be one of {FRICTION_MODES}, got {friction!r}")
        self.num_task = m = int(num_task)
        self.num_drives = nd = int(num_drives)
        self.horizon = n = int(horizon)
        self.step = float(step)
        self.friction = friction
        self.mode_code = friction_code(friction)
        self.a_c = np.zeros((2 * m, 2 * m))
        self.b_c = np.zeros((2 * m, nd))
        self.drift = np.zeros(2 * m)
        self.phi = np.zeros((2 * m, 2 * m))
        self.b_d = np.zeros((2 * m, nd))
        self.d_d = np.zeros(2 * m)
        self.markov = np.zeros((n, m, nd))
        self.free = np.zeros((n, m))
        self.G = np.zeros((m * n, nd * n))
        self.f = self.free.reshape(-1)      # a view: f is the flattened free response
        self.dest, self.src = toeplitz_indices(n, m, nd)
        self._g_flat = self.G.reshape(-1)
        self._m_flat = self.markov.reshape(-1)
        self.q0 = np.zeros(m)

    def _predict(self, q0: np.ndarray) -> None:
        """Discretise the linearised model and fill G and f."""
        discretise(self.a_c, self.b_c, self.drift, self.step, self.phi, self.b_d, self.d_d)
        markov_and_free(self.phi, self.b_d, self.d_d, q0, self.markov, self.free)
        self._g_flat[self.dest] = self._m_flat[self.src]
        self.q0[:] = q0

    def simulate(self, u_seq: np.ndarray) -> np.ndarray:
        """Outputs (N, m) of the discrete model for an effort sequence (N, n), step by step.

        A reference implementation of the recursion (paper 000 eq. 6) for checking G and f.
        """
        m = self.num_task
        x = np.zeros(2 * m)
        out = np.empty((self.horizon, m))
        for s in range(self.horizon):
            x = self.phi @ x + self.b_d @ u_seq[s] + self.d_d
            out[s] = self.q0 + x[:m]
        return out


class PredictionModel(_Prediction):
    """The Crosshead's prediction, compiled: a preallocated workspace that turns a state into
    (G, f) for a fixed horizon.

    Args:
        packed: the controller model's packed array (``RobotModel.packed``).
        horizon: N >= 1 prediction steps.
        step: prediction step h [s].
        friction: one of ``FRICTION_MODES``.

    After ``update(q0, qd0, u0)`` the attributes hold the model at that state (see
    ``_Prediction``; here m = 3, n = 4).
    """

    def __init__(self, packed: np.ndarray, horizon: int, step: float, friction: str = "frozen"):
        super().__init__(3, 4, horizon, step, friction)
        self.packed = packed

    def update(self, q0: np.ndarray, qd0: np.ndarray, u0: np.ndarray) -> int:
        """Linearise at (q0, qd0) with expected torque u0, discretise and predict.

        Returns:
            The count of unreachable-leg evaluations (0 when the model is valid).
        """
        bad = linearise(self.packed, q0, qd0, u0, self.mode_code, self.a_c, self.b_c, self.drift)
        self._predict(q0)
        return int(bad)

    def assemble(self, q0, qd0, u0, weights, w, u_ff, use_ff, u_prev, penalty, increment_penalty, relative,
                 power_vec, power_iters, wg, target, stacked) -> tuple[int, float, float, float]:
        """One control step's least-squares problem (``assemble``, one compiled call)."""
        return assemble(self.packed, q0, qd0, u0, self.mode_code, self.step, self.dest, self.src, weights, w,
                        u_ff, use_ff, u_prev, penalty, increment_penalty, relative, power_vec, power_iters,
                        self.a_c, self.b_c, self.drift, self.phi, self.b_d, self.d_d, self.markov, self.free,
                        self.G, wg, target, stacked)


class MechanismDynamics:
    """The affine model about a state of any mechanism, through its interface (numpy).

    F(X, u) = M(q)^-1 (g(q) - c(q, q_dot) + J(q)^T (u - friction)) from
    ``Mechanism.dynamics_into`` and ``Mechanism.friction``, linearised as ``linearise``
    does it: B_c = [0; M^-1 J^T] exactly, the drift a = F(X0, 0), and dF/dX at u0 by central
    differences with the steps ``POSE_STEP`` and ``RATE_STEP``. Friction per mode: held at
    the rates J(q0) q_dot0 (frozen), evaluated at each state (linearised), or left out (none).

    Args:
        mechanism, model: the controller's mechanism and robot model.
        friction: one of ``FRICTION_MODES``.
    """

    def __init__(self, mechanism, model, friction: str = "frozen"):
        if friction not in FRICTION_MODES:
            raise ValueError(f"friction must be one of {FRICTION_MODES}, got {friction!r}")
        self.mechanism = mechanism
        self.model = model
        self.friction = friction
        self.data = mechanism.create_data(model)
        m = mechanism.num_task
        self._masses = np.empty((4 * m, m, m))
        self._rhs = np.empty((4 * m, m, 1))

    def _force(self, q, qd, u, held) -> np.ndarray | None:
        """The task force g - c + J^T (u - f) (m,) at (q, q_dot), the data buffers filled
        there; None if the state is unreachable."""
        mech, d = self.mechanism, self.data
        if not mech.dynamics_into(self.model, d, q, qd):
            return None
        if self.friction == "frozen":
            effort = u - held
        elif self.friction == "linearised":
            effort = u - mech.friction(self.model, d.drive_rates)
        else:
            effort = u
        return d.gravity - d.bias + d.jacobian.T @ effort

    def linearise(self, q0, qd0, u0, a_c, b_c, drift) -> int:
        """Fill A_c (2m, 2m), B_c (2m, n) and a (2m,) about (q0, qd0) with expected efforts u0.

        Returns:
            The number of unreachable (or singular) evaluations; non-zero: the model is
            invalid and the arrays are not to be used.
        """
        mech, d = self.mechanism, self.data
        m = mech.num_task
        q0 = np.asarray(q0, dtype=float)
        qd0 = np.asarray(qd0, dtype=float)
        u0 = np.asarray(u0, dtype=float)
        if not mech.dynamics_into(self.model, d, q0, qd0):
            return 1
        # the friction of the present rates: held over the horizon (frozen), and in the
        # drift of both friction modes
        held = mech.friction(self.model, d.drive_rates) if self.friction != "none" else np.zeros(mech.num_drives)
        try:
            acc0 = np.linalg.solve(d.mass, d.gravity - d.bias - d.jacobian.T @ held)
            b_c[:m] = 0.0
            b_c[m:] = np.linalg.solve(d.mass, d.jacobian.T)
        except np.linalg.LinAlgError:
            return 1
        drift[:m] = qd0
        drift[m:] = acc0
        a_c[:] = 0.0
        a_c[:m, m:] = np.eye(m)
        # every perturbed state first, then one batched solve of the 4m systems
        qp, qdp = q0.copy(), qd0.copy()
        row = 0
        for c in range(2 * m):
            x, h = (qp, POSE_STEP) if c < m else (qdp, RATE_STEP)
            i = c % m
            base = x[i]
            for sign in (1.0, -1.0):
                x[i] = base + sign * h
                force = self._force(qp, qdp, u0, held)
                if force is None:
                    return 1
                self._masses[row] = d.mass
                self._rhs[row, :, 0] = force
                row += 1
            x[i] = base
        try:
            acc = np.linalg.solve(self._masses, self._rhs)[:, :, 0]
        except np.linalg.LinAlgError:
            return 1
        steps = np.concatenate([np.full(m, POSE_STEP), np.full(m, RATE_STEP)])
        a_c[m:] = ((acc[0::2] - acc[1::2]) / (2.0 * steps[:, None])).T
        if not (np.all(np.isfinite(a_c)) and np.all(np.isfinite(b_c)) and np.all(np.isfinite(drift))):
            return 1
        return 0


    def inverse_dynamics(self, poses, velocities, accelerations) -> np.ndarray:
        """Efforts (K, n) [N m or N] that give the accelerations (K, m) at the states (K, m),
        friction included: ``Mechanism.inverse_dynamics`` (minimum-norm with redundant drives)
        in this object's buffers, solved in one batch; a row at an unreachable state is NaN."""
        mech, d = self.mechanism, self.data
        qs = np.asarray(poses, dtype=float)
        vs = np.asarray(velocities, dtype=float)
        accs = np.asarray(accelerations, dtype=float)
        rows, m, n = qs.shape[0], mech.num_task, mech.num_drives
        jac = np.empty((rows, n, m))
        force = np.empty((rows, m, 1))
        fric = np.empty((rows, n))
        ok = np.ones(rows, dtype=bool)
        for r in range(rows):
            if not mech.dynamics_into(self.model, d, qs[r], vs[r]):
                ok[r] = False
                jac[r] = np.eye(n, m)       # a solvable stand-in; the row becomes NaN
                force[r] = 0.0
                fric[r] = 0.0
                continue
            jac[r] = d.jacobian
            force[r, :, 0] = d.mass @ accs[r] + d.bias - d.gravity
            fric[r] = mech.friction(self.model, d.drive_rates)
        try:
            if n == m:
                u = np.linalg.solve(jac.transpose(0, 2, 1), force)[:, :, 0]
            else:
                # minimum norm: u = J (J^T J)^-1 F
                y = np.linalg.solve(jac.transpose(0, 2, 1) @ jac, force)
                u = (jac @ y)[:, :, 0]
        except np.linalg.LinAlgError:
            return np.full((rows, n), np.nan)
        u += fric
        u[~ok] = np.nan
        return u


class MechanismPredictionModel(_Prediction):
    """The prediction of any mechanism (``MechanismDynamics`` linearising, the compiled
    discretisation and prediction); the interface of ``PredictionModel``.

    Args:
        mechanism, model: the controller's mechanism and robot model.
        horizon: N >= 1 prediction steps. step: prediction step h [s].
        friction: one of ``FRICTION_MODES``.
    """

    def __init__(self, mechanism, model, horizon: int, step: float, friction: str = "frozen"):
        super().__init__(mechanism.num_task, mechanism.num_drives, horizon, step, friction)
        self.dynamics = MechanismDynamics(mechanism, model, friction)

    def update(self, q0: np.ndarray, qd0: np.ndarray, u0: np.ndarray) -> int:
        """Linearise at (q0, qd0) with expected efforts u0, discretise and predict.

        Returns:
            The count of unreachable evaluations (0 when the model is valid; otherwise G
            and f are left as they were).
        """
        bad = self.dynamics.linearise(q0, qd0, u0, self.a_c, self.b_c, self.drift)
        if bad == 0:
            self._predict(np.asarray(q0, dtype=float))
        return bad

    def assemble(self, q0, qd0, u0, weights, w, u_ff, use_ff, u_prev, penalty, increment_penalty, relative,
                 power_vec, power_iters, wg, target, stacked) -> tuple[int, float, float, float]:
        """One control step's least-squares problem (as ``assemble``): the linearisation in
        numpy, the rest in one compiled call."""
        bad = self.dynamics.linearise(q0, qd0, u0, self.a_c, self.b_c, self.drift)
        if bad != 0:
            return bad, math.nan, math.nan, math.nan
        q0 = np.asarray(q0, dtype=float)
        sigma, lam, rho = predict_and_stack(q0, self.step, self.dest, self.src, weights, w, u_ff, use_ff, u_prev,
                                            penalty, increment_penalty, relative, power_vec, power_iters,
                                            self.a_c, self.b_c, self.drift, self.phi, self.b_d, self.d_d,
                                            self.markov, self.free, self.G, wg, target, stacked)
        self.q0[:] = q0
        return 0, sigma, lam, rho


@njit(cache=True)
def assemble(p, q0, qd0, u0, mode, step, dest, src, weights, w, u_ff, use_ff, u_prev,
             penalty, increment_penalty, relative, power_vec, power_iters,
             a_c, b_c, drift, phi, b_d, d_d, markov, free, g_mat, wg, target, stacked):
    """One control step's least-squares problem of the Crosshead, fused into one compiled call.

    Linearise (``linearise``), then ``predict_and_stack``.

    Returns:
        (bad, sigma, lam, rho): unreachable-leg count, sigma_max(W G), and the penalties in
        absolute units.
    """
    bad = linearise(p, q0, qd0, u0, mode, a_c, b_c, drift)
    sigma, lam, rho = predict_and_stack(q0, step, dest, src, weights, w, u_ff, use_ff, u_prev,
                                        penalty, increment_penalty, relative, power_vec, power_iters,
                                        a_c, b_c, drift, phi, b_d, d_d, markov, free, g_mat, wg, target, stacked)
    return bad, sigma, lam, rho


@njit(cache=True)
def predict_and_stack(q0, step, dest, src, weights, w, u_ff, use_ff, u_prev,
                      penalty, increment_penalty, relative, power_vec, power_iters,
                      a_c, b_c, drift, phi, b_d, d_d, markov, free, g_mat, wg, target, stacked):
    """From the linearised model (a_c, b_c, drift) to the stacked least-squares problem.

    Discretise, predict (G, f as ``PredictionModel.update``), weight the outputs (w (N, m)
    the reference, weights (m,)), estimate sigma_max(W G) by ``power_iters`` power
    iterations on (W G)^T W G from ``power_vec`` (updated in place), and fill the augmented
    stacked matrix [S | b] (Fortran-ordered, rows: W G, sqrt(lambda) I, [sqrt(rho) D]) of
    ``gpc_qp``. Sizes come from the arrays (markov (N, m, n)).

    Returns:
        (sigma, lam, rho): sigma_max(W G) and the penalties in absolute units.
    """
    discretise(a_c, b_c, drift, step, phi, b_d, d_d)
    markov_and_free(phi, b_d, d_d, q0, markov, free)
    n_steps = markov.shape[0]
    mo = markov.shape[1]
    m3 = mo * n_steps
    n = g_mat.shape[1]
    g_flat = g_mat.reshape(-1)
    m_flat = markov.reshape(-1)
    for e in range(dest.size):
        g_flat[dest[e]] = m_flat[src[e]]
    for i in range(m3):
        wi = weights[i % mo]
        target[i] = wi * (w[i // mo, i % mo] - free[i // mo, i % mo])
        for j in range(n):
            wg[i, j] = wi * g_mat[i, j]
    # power iteration for the largest singular value
    tmp = np.empty(m3)
    v = power_vec
    for _ in range(power_iters):
        for i in range(m3):
            s = 0.0
            for j in range(n):
                s += wg[i, j] * v[j]
            tmp[i] = s
        norm = 0.0
        for j in range(n):
            s = 0.0
            for i in range(m3):
                s += wg[i, j] * tmp[i]
            v[j] = s
            norm += s * s
        norm = math.sqrt(norm)
        if norm == 0.0:
            break
        for j in range(n):
            v[j] /= norm
    sigma2 = 0.0
    for i in range(m3):
        s = 0.0
        for j in range(n):
            s += wg[i, j] * v[j]
        sigma2 += s * s
    sigma = math.sqrt(sigma2)
    scale = sigma2 if relative else 1.0
    lam = penalty * scale
    rho = increment_penalty * scale
    fill_stacked(wg, target, lam, rho, u_ff, use_ff, u_prev, stacked)
    return sigma, lam, rho


@njit(cache=True)
def fill_stacked(wg, target, lam, rho, u_ff, use_ff, u_prev, stacked):
    """[S | b] for penalties lam, rho (see ``gpc_qp``); stacked (rows, nN + 1), rows >= mN + nN,
    with n = u_prev.size drives per step."""
    m3, n = wg.shape
    blk = u_prev.shape[0]
    rows = stacked.shape[0]
    for j in range(n + 1):
        for i in range(rows):
            stacked[i, j] = 0.0
    for j in range(n):
        for i in range(m3):
            stacked[i, j] = wg[i, j]
    for i in range(m3):
        stacked[i, n] = target[i]
    sl = math.sqrt(lam)
    for j in range(n):
        stacked[m3 + j, j] = sl
        if use_ff:
            stacked[m3 + j, n] = sl * u_ff[j]
    if rows >= m3 + 2 * n:
        sr = math.sqrt(rho)
        base = m3 + n
        for j in range(n):
            stacked[base + j, j] = sr
            if j + blk < n:
                stacked[base + blk + j, j] = -sr
        for j in range(blk):
            stacked[base + j, n] = sr * u_prev[j]
