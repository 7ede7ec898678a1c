"""The GPC's prediction model: linearise, discretise, predict (paper 000, eqs. 4-8).

The platform dynamics in independent coordinates (``crosshead_model.dynamics``)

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

the paper's eq. 8, with f including the drift. The kernels are compiled (numba): every
control step calls them once, and numpy on 6x6 matrices would spend its time in call
overhead.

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
    """Zero-order-hold discretisation over h [s]: fills Phi (6, 6), B_d (6, 4), d_d (6,)."""
    aug = np.zeros((11, 11))
    for r in range(6):
        for c in range(6):
            aug[r, c] = a_c[r, c] * h
        for c in range(4):
            aug[r, 6 + c] = b_c[r, c] * h
        aug[r, 10] = drift[r] * h
    e = np.empty((11, 11))
    expm_small(aug, e)
    for r in range(6):
        for c in range(6):
            phi[r, c] = e[r, c]
        for c in range(4):
            b_d[r, c] = e[r, 6 + c]
        d_d[r] = e[r, 10]


@njit(cache=True)
def markov_and_free(phi, b_d, d_d, q0, markov, free):
    """Blocks C Phi^k B_d for k = 0..N-1 into markov (N, 3, 4) and the free response into free (N, 3).

    free[i] = q0 + C x_(i+1) with u = 0 from x_0 = 0 (drift only). The powers are never formed:
    W_k = Phi^k B_d is advanced by one product per step.
    """
    n_steps = markov.shape[0]
    w = b_d.copy()
    w_next = np.empty((6, 4))
    x = np.zeros(6)
    x_next = np.empty(6)
    for s in range(n_steps):
        for r in range(3):
            for c in range(4):
                markov[s, r, c] = w[r, c]
        for r in range(6):
            acc = d_d[r]
            for c in range(6):
                acc += phi[r, c] * x[c]
            x_next[r] = acc
        for r in range(6):
            x[r] = x_next[r]
        for r in range(3):
            free[s, r] = q0[r] + x[r]
        if s + 1 < n_steps:
            _matmul_into(phi, w, w_next)
            for r in range(6):
                for c in range(4):
                    w[r, c] = w_next[r, c]


def toeplitz_indices(horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays that scatter the Markov blocks (N, 3, 4) into G (3N, 4N) (row-major flat).

    ``G.reshape(-1)[dest] = markov.reshape(-1)[src]`` fills the block lower triangle; the
    upper triangle stays zero (set once when G is allocated).
    """
    n = horizon
    i, j, r, c = np.meshgrid(np.arange(n), np.arange(n), np.arange(3), np.arange(4), indexing="ij")
    keep = i >= j
    i, j, r, c = i[keep], j[keep], r[keep], c[keep]
    dest = (3 * i + r) * (4 * n) + 4 * j + c
    src = ((i - j) * 3 + r) * 4 + c
    return dest.astype(np.intp), src.astype(np.intp)


class PredictionModel:
    """Preallocated workspace that turns a state into (G, f) for a fixed horizon.

    Args:
        packed: the controller model's packed array (``RobotModel.packed``).
        horizon: N >= 1 prediction steps.
        step: prediction step h [s].
        friction: one of ``FRICTION_MODES``.

    After ``update(q0, qd0, u0)`` the attributes hold the model at that state:
        a_c (6, 6), b_c (6, 4), drift (6,): continuous affine model of the deviation.
        phi (6, 6), b_d (6, 4), d_d (6,): its discretisation over ``step``.
        G (3N, 4N), f (3N,): the prediction y_hat = G u + f (u stacked u_0..u_(N-1)).
    """

    def __init__(self, packed: np.ndarray, horizon: int, step: float, friction: str = "frozen"):
        if friction not in FRICTION_MODES:
            raise ValueError(f"friction must be one of {FRICTION_MODES}, got {friction!r}")
        self.packed = packed
        self.horizon = int(horizon)
        self.step = float(step)
        self.friction = friction
        self.mode_code = friction_code(friction)
        n = self.horizon
        self.a_c = np.zeros((6, 6))
        self.b_c = np.zeros((6, 4))
        self.drift = np.zeros(6)
        self.phi = np.zeros((6, 6))
        self.b_d = np.zeros((6, 4))
        self.d_d = np.zeros(6)
        self.markov = np.zeros((n, 3, 4))
        self.free = np.zeros((n, 3))
        self.G = np.zeros((3 * n, 4 * n))
        self.f = self.free.reshape(-1)      # a view: f is the flattened free response
        self.dest, self.src = toeplitz_indices(n)
        self._g_flat = self.G.reshape(-1)
        self._m_flat = self.markov.reshape(-1)
        self.q0 = np.zeros(3)

    def update(self, q0: np.ndarray, qd0: np.ndarray, u0: np.ndarray) -> int:
        """Linearise at (q0, qd0) with expected torque u0, discretise and predict.

        Returns:
            The count of unreachable-leg evaluations (0 when the model is valid).
        """
        bad = linearise(self.packed, q0, qd0, u0, self.mode_code, self.a_c, self.b_c, self.drift)
        discretise(self.a_c, self.b_c, self.drift, self.step, self.phi, self.b_d, self.d_d)
        markov_and_free(self.phi, self.b_d, self.d_d, q0, self.markov, self.free)
        self._g_flat[self.dest] = self._m_flat[self.src]
        self.q0[:] = q0
        return int(bad)

    def simulate(self, u_seq: np.ndarray) -> np.ndarray:
        """Outputs (N, 3) of the discrete model for a torque sequence (N, 4), step by step.

        A reference implementation of the recursion (paper 000 eq. 6) for checking G and f.
        """
        x = np.zeros(6)
        out = np.empty((self.horizon, 3))
        for s in range(self.horizon):
            x = self.phi @ x + self.b_d @ u_seq[s] + self.d_d
            out[s] = self.q0 + x[:3]
        return out


@njit(cache=True)
def assemble(p, q0, qd0, u0, mode, step, dest, src, weights, w, u_ff, use_ff, u_prev,
             penalty, increment_penalty, relative, power_vec, power_iters,
             a_c, b_c, drift, phi, b_d, d_d, markov, free, g_mat, wg, target, stacked):
    """One control step's least-squares problem, fused into one compiled call.

    Linearise, discretise, predict (G, f as ``PredictionModel.update``), weight the outputs,
    estimate sigma_max(W G) by ``power_iters`` power iterations on (W G)^T W G from
    ``power_vec`` (updated in place), and fill the augmented stacked matrix [S | b]
    (Fortran-ordered, rows: W G, sqrt(lambda) I, [sqrt(rho) D]) of ``gpc_qp``.

    Returns:
        (bad, sigma, lam, rho): unreachable-leg count, sigma_max(W G), and the penalties in
        absolute units.
    """
    bad = linearise(p, q0, qd0, u0, mode, a_c, b_c, drift)
    discretise(a_c, b_c, drift, step, phi, b_d, d_d)
    markov_and_free(phi, b_d, d_d, q0, markov, free)
    n_steps = markov.shape[0]
    m3 = 3 * n_steps
    n = 4 * n_steps
    g_flat = g_mat.reshape(-1)
    m_flat = markov.reshape(-1)
    for e in range(dest.size):
        g_flat[dest[e]] = m_flat[src[e]]
    for i in range(m3):
        wi = weights[i % 3]
        target[i] = wi * (w[i // 3, i % 3] - free[i // 3, i % 3])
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
    return bad, sigma, lam, rho


@njit(cache=True)
def fill_stacked(wg, target, lam, rho, u_ff, use_ff, u_prev, stacked):
    """[S | b] for penalties lam, rho (see ``gpc_qp``); stacked (rows, n + 1), rows >= 3N + 4N."""
    m3, n = wg.shape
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
            if j + 4 < n:
                stacked[base + 4 + j, j] = -sr
        for j in range(4):
            stacked[base + j, n] = sr * u_prev[j]
