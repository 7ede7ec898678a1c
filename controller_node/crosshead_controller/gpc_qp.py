"""Least-squares and QP solvers of the GPC criterion.

The criterion (paper 000 eq. 5, paper 001 eq. 15, with optional terms) is a linear
least-squares problem in the stacked efforts u (nN,) of n drives over N steps (the Crosshead:
n = 4, m = 3 task coordinates):

    |S u - b|^2,   S = [W G; sqrt(lambda) I; sqrt(rho) D],   b = [W (w - f); sqrt(lambda) u_ff; sqrt(rho) e]

with W the output weights, D the block difference operator (u_0 - u_prev, u_1 - u_0, ...)
and e = (u_prev, 0, ...). It is never solved through the normal equations G^T G + lambda I
(whose condition number is the square of S's):

* ``solve_qr``: Householder QR of the augmented [S | b] (one LAPACK dgeqrf) gives R (nN, nN)
  and c = Q^T b, then R u = c. Backward stable for any lambda > 0.
* ``solve_min_norm``: lambda (numerically) zero: G has rank mN of nN columns, so with
  redundant drives (n > m) the problem has a null space of dimension (n - m) N, and the answer
  is the minimum-norm least-squares solution from the complete orthogonal decomposition
  (LAPACK gelsy: QR with column pivoting, rank cut-off, then RZ), finite and smooth however
  small the penalty; without redundancy it is the exact-tracking solution.
* ``TriangularQP``: the constrained problem. With z = R u the criterion becomes
  |z - c|^2, so OSQP gets the identity Hessian (never G^T G) and the constraints
  l <= R^-1 z <= u_max (torque box, anti-backlash signs) and l <= D R^-1 z <= u (increment
  limits). R^-1 is upper triangular and D R^-1 has lower bandwidth n whatever the numbers,
  so the sparsity pattern is fixed: OSQP is set up once and afterwards only Ax, q, l, u
  are updated, warm-started from the previous solution shifted by one step.

OSQP stays silent unless asked (``verbose``): besides ``verbose=False`` its solves run with
``sys.stdout`` dropping what is written, because OSQP 1.1 prints "Polishing not needed"
whatever ``verbose`` says (``osqp_output_silenced``).
"""
from __future__ import annotations

import contextlib
import math
import sys
import threading
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit
from scipy.linalg import lapack


class _Discard:
    """A text stream that drops what is written to it."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_SILENCE_LOCK = threading.Lock()


@contextlib.contextmanager
def osqp_output_silenced():
    """Inside the block, what OSQP prints is dropped.

    OSQP's Python extension prints through ``PySys_WriteStdout``, that is to whatever
    ``sys.stdout`` is, and version 1.1 does so ("Polishing not needed") whatever its
    ``verbose`` setting; so ``sys.stdout`` is a discarding stream for the length of a solve
    (a solve takes microseconds; other threads' prints meanwhile are lost with it).
    """
    with _SILENCE_LOCK:
        saved = sys.stdout
        sys.stdout = _Discard()
        try:
            yield
        finally:
            sys.stdout = saved


def solve_qr(stacked: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """QR of the augmented least-squares matrix [S | b] (m, n + 1), Fortran order, overwritten.

    Returns:
        u (n,): the least-squares solution; the factorised array (its upper triangle holds
        R and c = (Q^T b)[:n], see ``triangular_factor``); the LAPACK info (0 = success,
        > 0: R has a zero on its diagonal).
    """
    qr, _tau, _work, info = lapack.dgeqrf(stacked, overwrite_a=1)
    if info != 0:
        return np.full(n, np.nan), qr, int(info)
    u, info = lapack.dtrtrs(qr[:n, :n], qr[:n, n], lower=0)   # reads the upper triangle only
    return u, qr, int(info)


def triangular_factor(qr: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """R (n, n) and c (n,) from ``solve_qr``'s factorised array (below the diagonal dgeqrf
    leaves its Householder vectors, so R is cut out with triu)."""
    return np.triu(qr[:n, :n]), qr[:n, n].copy()


def solve_min_norm(matrix: np.ndarray, rhs: np.ndarray, rank_tolerance: float) -> tuple[np.ndarray, int]:
    """Minimum-norm least-squares solution by complete orthogonal decomposition (gelsy).

    Args:
        matrix: (m, n), copied. rhs: (m,).
        rank_tolerance: singular-value cut-off relative to the largest (LAPACK rcond).

    Returns:
        u (n,) and the numerical rank found.
    """
    m, n = matrix.shape
    a = np.array(matrix, order="F", copy=True)
    b = np.zeros(max(m, n))
    b[:m] = rhs
    jpvt = np.zeros(n, dtype=np.int32)
    lwork = max(3 * n + 1, 2 * min(m, n) + max(m, n)) * 4
    _v, x, _j, rank, info = lapack.dgelsy(a, b, jpvt, rank_tolerance, lwork=lwork)
    if info != 0:
        return np.full(n, np.nan), 0
    return x[:n].copy(), int(rank)


def increment_pattern(n: int, block: int = 4) -> np.ndarray:
    """Structural pattern (n, n) bool of D R^-1 for upper triangular R and ``block`` drives per
    step (rows i cover cols >= i - block)."""
    i, j = np.indices((n, n))
    return j >= i - block


@dataclass
class QPResult:
    """Outcome of one constrained solve.

    Attributes:
        u: torques (n,) (NaN-free only when ``ok``).
        ok: OSQP reported ``solved``.
        status: OSQP status text.
        iterations: ADMM iterations.
        primal_residual, dual_residual: OSQP's final residuals (scaled back).
    """

    u: np.ndarray
    ok: bool
    status: str
    iterations: int
    primal_residual: float
    dual_residual: float


class TriangularQP:
    """min |z - c|^2 s.t. lo <= R^-1 z <= hi (and dlo <= D R^-1 z <= dhi), OSQP set up once.

    Args:
        n: number of efforts (block * N).
        increments: include the increment rows.
        block: drives per prediction step (4 on the Crosshead).
        eps_abs, eps_rel: OSQP tolerances (see docs/gpc.md for the values and why).
        max_iter: OSQP iteration cap; hitting it counts as a failure.
        polish: OSQP solution polishing (an active-set refinement; makes the answer exact to
            rounding when the active set is found).
        verbose: let OSQP print (its banner, iterations and polishing notes); off by default,
            and then nothing it prints reaches stdout (``osqp_output_silenced``).
    """

    def __init__(self, n: int, *, increments: bool, eps_abs: float, eps_rel: float,
                 max_iter: int, polish: bool = True, verbose: bool = False, block: int = 4):
        self.n = n
        self.block = int(block)
        self.increments = increments
        self.verbose = bool(verbose)
        # scaling = 0: z is already normalised (see ``solve``) and the Hessian is the identity;
        # OSQP's Ruiz equilibration then only spoils the conditioning (measured: 5-20x more
        # iterations and failures with it). A fixed adaptive-rho interval keeps the iterates,
        # and so the closed loop, independent of machine speed (OSQP's default times itself).
        self.settings = dict(eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter, polishing=polish,
                             verbose=self.verbose, warm_starting=True, check_termination=5,
                             polish_refine_iter=3, scaling=0, adaptive_rho_interval=25)
        rows = 2 * n if increments else n
        pattern = np.zeros((rows, n), dtype=bool)
        pattern[:n] = np.triu(np.ones((n, n), dtype=bool))
        if increments:
            pattern[n:] = increment_pattern(n, self.block)
        # CSC order: column by column, rows ascending within a column
        cols, rws = np.nonzero(pattern.T)
        self._rows = rws
        self._cols = cols
        self._indptr = np.concatenate([[0], np.cumsum(pattern.sum(axis=0))]).astype(np.int64)
        # flat index into the C-ordered transpose (n, rows) of the dense constraint matrix
        self._take = (cols * rows + rws).astype(np.intp)
        self._dense_t = np.zeros((n, rows))
        self._solver: osqp.OSQP | None = None
        self._rows_total = rows
        self._y = np.zeros(rows)
        self.setups = 0

    def _constraint_values(self, r_inv: np.ndarray) -> np.ndarray:
        n, b = self.n, self.block
        dt = self._dense_t
        dt[:, :n] = r_inv.T
        if self.increments:
            dt[:, n:n + b] = r_inv[0:b].T
            dt[:, n + b:] = (r_inv[b:] - r_inv[:-b]).T
        return np.take(dt, self._take)

    def solve(self, r: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              u_guess: np.ndarray | None) -> QPResult:
        """One constrained solve.

        Args:
            r: R (n, n) upper triangular, nonsingular. c: (n,).
            lo, hi: bounds of the constraint rows (n or 2n,): torques, then increments.
            u_guess: warm start in torque space (n,) (e.g. the previous solution shifted),
                or None.
        """
        n = self.n
        # z = (R / s) u with s = max |R_ii|: the same minimiser, and z, the residuals and the
        # tolerances in torque-like units whatever the size of G (Ts, N, weights)
        scale = float(np.max(np.abs(np.diag(r))))
        if not np.isfinite(scale) or scale <= 0:
            return QPResult(np.full(n, np.nan), False, "singular R", 0, np.nan, np.nan)
        r = r / scale
        c = c / scale
        r_inv, info = lapack.dtrtri(r, lower=0)
        if info != 0 or not np.all(np.isfinite(r_inv)):
            return QPResult(np.full(n, np.nan), False, "singular R", 0, np.nan, np.nan)
        ax = self._constraint_values(r_inv)
        q = -c
        with contextlib.nullcontext() if self.verbose else osqp_output_silenced():
            if self._solver is None:
                a_mat = sp.csc_matrix((ax, self._rows, self._indptr), shape=(self._rows_total, n))
                p_mat = sp.identity(n, format="csc")
                self._solver = osqp.OSQP()
                self._solver.setup(p_mat, q, a_mat, lo, hi, **self.settings)
                self.setups += 1
            else:
                self._solver.update(q=q, l=lo, u=hi, Ax=ax)
            if u_guess is not None:
                self._solver.warm_start(x=r @ u_guess, y=self._y)
            res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        ok = res.info.status_val == 1   # OSQP_SOLVED
        if ok:
            self._y = np.array(res.y)
            u = r_inv @ np.asarray(res.x)
        else:
            self._y = np.zeros(self._rows_total)
            u = np.full(n, np.nan)
        return QPResult(u, ok, status, int(res.info.iter), float(res.info.prim_res), float(res.info.dual_res))

    def clear(self) -> None:
        """Forget the stored dual (the next warm start uses y = 0)."""
        self._y[:] = 0.0

    def shift(self) -> None:
        """Shift the stored dual by one step (``block`` entries per step), as the primal is shifted."""
        n, b = self.n, self.block
        y = self._y
        for start in range(0, self._rows_total, n):
            rows = y[start:start + n]
            rows[:-b] = rows[b:].copy()


@njit(cache=True)
def _free_least_squares(r, c, u, state, x, work, d):
    """Least squares in the free torques with the others fixed: fills x (n,) (free entries).

    R[:, free] is R with columns deleted, an upper staircase; Givens rotations of adjacent
    rows bring it back to triangular form (no fill outside the staircase), applied to the
    right-hand side as well, then back substitution. O(n^2 * fixed) instead of a full QR.
    Returns the number of free torques, or -1 if the triangular factor is singular.
    """
    n = r.shape[0]
    k = 0
    for j in range(n):
        if state[j] == 0:
            for i in range(n):
                work[i, k] = r[i, j]
            k += 1
    for i in range(n):
        acc = c[i]
        for j in range(n):
            if state[j] != 0:
                acc -= r[i, j] * u[j]
        d[i] = acc
    # column m of work has nonzeros in rows 0..last[m]; eliminate below the diagonal
    row_end = 0
    m = 0
    for j in range(n):
        if state[j] != 0:
            continue
        row_end = j           # R is upper triangular: column j has rows 0..j
        for i in range(row_end, m, -1):
            a_, b_ = work[i - 1, m], work[i, m]
            if b_ == 0.0:
                continue
            h = math.hypot(a_, b_)
            cs, sn = a_ / h, b_ / h
            for q in range(m, k):
                t1, t2 = work[i - 1, q], work[i, q]
                work[i - 1, q] = cs * t1 + sn * t2
                work[i, q] = -sn * t1 + cs * t2
            t1, t2 = d[i - 1], d[i]
            d[i - 1] = cs * t1 + sn * t2
            d[i] = -sn * t1 + cs * t2
        m += 1
    for i in range(k - 1, -1, -1):
        acc = d[i]
        for q in range(i + 1, k):
            acc -= work[i, q] * x[q]
        if work[i, i] == 0.0:
            return -1
        x[i] = acc / work[i, i]
    return k


@njit(cache=True)
def box_active_set(r, c, lo, hi, u, state, max_iter):
    """Primal active-set iterations for min |R u - c|^2, lo <= u <= hi (see ``BoxActiveSet``).

    u (feasible, consistent with state) and state are updated in place. Returns
    (iterations, status, dual_infeasibility): status 1 solved, -1 singular, -2 iteration cap.
    """
    n = r.shape[0]
    work = np.empty((n, n))
    d = np.empty(n)
    x = np.empty(n)
    p = np.empty(n)
    res = np.empty(n)
    g = np.empty(n)
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(hi[i]), abs(lo[i]))
    gscale = 0.0
    for j in range(n):
        acc = 0.0
        for i in range(j + 1):
            acc += r[i, j] * c[i]
        gscale = max(gscale, abs(acc))
    gscale = max(gscale, 1e-300)
    for it in range(1, max_iter + 1):
        k = _free_least_squares(r, c, u, state, x, work, d)
        if k < 0:
            return it, -1, 0.0
        m = 0
        pmax = 0.0
        for j in range(n):
            if state[j] == 0:
                p[j] = x[m] - u[j]
                m += 1
                pmax = max(pmax, abs(p[j]))
            else:
                p[j] = 0.0
        if pmax <= 1e-12 * scale:
            # subproblem optimum: multipliers from the gradient R^T (R u - c)
            for i in range(n):
                acc = -c[i]
                for j in range(i, n):
                    acc += r[i, j] * u[j]
                res[i] = acc
            worst, jw = 0.0, -1
            for j in range(n):
                acc = 0.0
                for i in range(j + 1):
                    acc += r[i, j] * res[i]
                g[j] = acc
                mult = acc if state[j] == -1 else (-acc if state[j] == 1 else 0.0)
                if mult < worst:
                    worst, jw = mult, j
            if jw < 0 or worst >= -1e-12 * gscale:
                return it, 1, max(0.0, -worst)
            state[jw] = 0
            continue
        alpha, jb, side = 1.0, -1, 0
        for j in range(n):
            if p[j] < 0.0:
                a = (lo[j] - u[j]) / p[j]
                if a < alpha:
                    alpha, jb, side = a, j, -1
            elif p[j] > 0.0:
                a = (hi[j] - u[j]) / p[j]
                if a < alpha:
                    alpha, jb, side = a, j, 1
        alpha = max(alpha, 0.0)
        for j in range(n):
            u[j] = min(hi[j], max(lo[j], u[j] + alpha * p[j]))
        if jb >= 0:
            state[jb] = side
            u[jb] = lo[jb] if side == -1 else hi[jb]
    return max_iter, -2, 0.0


class BoxActiveSet:
    """Exact primal active-set solve of min |R u - c|^2 s.t. lo <= u <= hi (box only).

    An alternative to OSQP for the torque box (anti-backlash signs are bounds too; increment
    limits are not, they need OSQP). From a feasible start (the warm start clipped into the
    box, with the previous step's active bounds shifted by one step) each iteration solves
    the least-squares problem in the free torques (Givens rotations restore the triangular
    factor with columns deleted: no new factorisation), steps to the first bound in the way
    or, at a subproblem optimum, frees the bound with the most negative multiplier
    g_i = (R^T (R u - c))_i (sign-corrected). Exact to rounding; a few iterations when warm.
    Compiled (numba), so an iteration costs microseconds.

    Args:
        n: number of efforts (block * N).
        max_iter: iteration cap (a failure beyond it).
        block: drives per prediction step (4 on the Crosshead).
    """

    def __init__(self, n: int, *, max_iter: int = 200, block: int = 4):
        self.n = n
        self.block = int(block)
        self.max_iter = max_iter
        self.state = np.zeros(n, dtype=np.int64)     # 0 free, -1 at lo, +1 at hi

    def clear(self) -> None:
        self.state[:] = 0

    def shift(self) -> None:
        """Shift the active bounds by one step (``block`` entries), as the warm start is shifted."""
        b = self.block
        self.state[:-b] = self.state[b:].copy()

    def solve(self, r: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              u_guess: np.ndarray | None) -> QPResult:
        n = self.n
        lo = np.ascontiguousarray(lo[:n], dtype=float)
        hi = np.ascontiguousarray(hi[:n], dtype=float)
        u = np.zeros(n) if u_guess is None else np.array(u_guess, dtype=float)
        np.clip(u, lo, hi, out=u)
        state = self.state
        state[(state == -1) & (u > lo)] = 0
        state[(state == 1) & (u < hi)] = 0
        u[state == -1] = lo[state == -1]
        u[state == 1] = hi[state == 1]
        it, status, dual = box_active_set(np.ascontiguousarray(r, dtype=float),
                                          np.ascontiguousarray(c, dtype=float), lo, hi, u, state,
                                          self.max_iter)
        if status != 1:
            self.state[:] = 0
            why = "singular subproblem" if status == -1 else "maximum iterations reached"
            return QPResult(np.full(n, np.nan), False, f"active set: {why}", int(it), np.nan, np.nan)
        return QPResult(u, True, "solved", int(it), 0.0, float(dual))
