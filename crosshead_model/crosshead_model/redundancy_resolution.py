"""Redundancy resolution: which of the torques that make a platform force to apply.

Four drives act on three DOF, so J^T u = F (paper 001 eq. 5) leaves u free along the null
space of J^T. With the Crosshead's single redundant drive every solution is

    u = u_base + t n,   u_base = offset + J (J^T J)^-1 F,   J^T n = 0, |n| = 1,

with ``offset`` a torque the drives add on their own account (friction compensation: the
constraints below apply to the total). The criteria are then one-dimensional problems in the
null-space coordinate t, solved exactly and cheaply for the control loop:

- ``min_norm``: t = 0 (u_base is the smallest solution when offset = 0).
- ``antibacklash``: every torque keeps a sign, S_i u_i >= m (paper 001 eqs. 8-10), as close
  to min_norm as allowed; infeasible when the admissible interval of t is empty.
- ``min_peak``: minimise max |u_i|.
- ``preload``: n . u = preload, n oriented by a sign pattern (a constant antagonistic torque).

Each resolution can also keep |u_i| <= limit when the null space allows it. The general LP
formulations (any number of drives, for region maps and other geometries) are kept beside
the 1-D solvers and tests check that both agree.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from . import kernels
from .kernels import solve3_spd

#: Route the 4x3 case through the compiled kernel (tests switch it off to check both paths).
_compiled = True

#: Names accepted for the ``redundancy`` setting.
RESOLUTION_METHODS = ("min_norm", "antibacklash", "min_peak", "preload")


@dataclass(frozen=True)
class Resolution:
    """Torques chosen for one platform force.

    Attributes:
        torques: (4,) [N m], J^T (torques - offset) = F up to round-off.
        feasible: the criterion's constraints hold (antibacklash sign and magnitude, and the
            torque limit when one was given). When False the torques are the best effort:
            for antibacklash the t that maximises the worst constraint margin (sign margins
            and, when limited, the distance to the limit); otherwise the criterion's t.
        null_coordinate: t, the amount along ``direction`` [N m].
        direction: the unit null-space vector n (4,) used.
        margin: for antibacklash min_i (S_i u_i) - m [N m] (>= 0 when feasible); for the
            torque limit min_i (limit_i - |u_i|); NaN when neither applies.
        message: why the result is infeasible, empty otherwise.
    """

    torques: np.ndarray
    feasible: bool
    null_coordinate: float
    direction: np.ndarray
    margin: float
    message: str = ""


def _check_jacobian(jac) -> np.ndarray:
    j = np.asarray(jac, dtype=float)
    if j.ndim != 2 or j.shape[0] <= j.shape[1]:
        raise ValueError(f"jacobian must be (drives, dof) with more drives than DOF, got shape {j.shape}")
    return j


def check_sign_pattern(sign, drives: int = 4) -> np.ndarray:
    """A sign pattern (drives,) of +1/-1 entries, validated.

    Raises:
        ValueError: wrong length or an entry other than +1/-1.
    """
    s = np.asarray(sign, dtype=float).reshape(-1)
    if s.shape != (drives,):
        raise ValueError(f"sign pattern must have {drives} entries, got {s.size}")
    if not (np.abs(s) == 1.0).all():
        raise ValueError(f"sign pattern entries must be +1 or -1, got {s.tolist()}")
    return s


def oriented_null_direction(jac, sign=None) -> np.ndarray:
    """Unit n (drives,) with J^T n = 0 (exactly one redundant drive).

    Orientation: n . sign > 0 when a pattern is given (so a positive preload pushes the
    torques toward that pattern and the choice cannot flip between steps), otherwise the
    largest entry is positive.
    """
    j = _check_jacobian(jac)
    if j.shape[0] != j.shape[1] + 1:
        raise ValueError(f"the 1-D null-space solvers need exactly one redundant drive, got J of shape {j.shape}")
    # n is the vector of signed 3x3 minors of J (cofactors): exact, smooth in the pose and,
    # for the 4x3 case, far cheaper than an SVD in the control loop.
    if j.shape == (4, 3):
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2), (d0, d1, d2) = j.tolist()
        n = np.array([
            b0 * (c1 * d2 - c2 * d1) - b1 * (c0 * d2 - c2 * d0) + b2 * (c0 * d1 - c1 * d0),
            -(a0 * (c1 * d2 - c2 * d1) - a1 * (c0 * d2 - c2 * d0) + a2 * (c0 * d1 - c1 * d0)),
            a0 * (b1 * d2 - b2 * d1) - a1 * (b0 * d2 - b2 * d0) + a2 * (b0 * d1 - b1 * d0),
            -(a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)),
        ])
    else:
        m = j.shape[0]
        n = np.array([(-1.0) ** i * np.linalg.det(np.delete(j, i, axis=0)) for i in range(m)])
    norm = float(np.sqrt(n @ n))
    if norm == 0.0:
        raise ValueError("J has rank below its column count: no unique null direction")
    n /= norm
    if sign is not None:
        if n @ np.asarray(sign, dtype=float) < 0.0:
            n = -n
    elif n[np.argmax(np.abs(n))] < 0.0:
        n = -n
    return n


def min_norm_base(jac, force, offset=None) -> np.ndarray:
    """u_base = offset + J (J^T J)^-1 F, (drives,) [N m]."""
    j = _check_jacobian(jac)
    f = np.asarray(force, dtype=float)
    if j.shape == (4, 3):
        # compiled 3x3 Cholesky: J^T J is SPD wherever J has full rank
        w = np.empty(3)
        kernels.solve3_spd(j.T @ j, f, w)
    else:
        w = np.linalg.solve(j.T @ j, f)
    u = j @ w
    return u if offset is None else u + np.asarray(offset, dtype=float)


def _interval(base: np.ndarray, n: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[float, float]:
    """The t interval with lower <= base + t n <= upper (entries may be +-inf)."""
    lo, hi = -np.inf, np.inf
    # plain floats: four scalar constraints, where numpy's per-element overhead would dominate
    for b, d, lw, up in zip(base.tolist(), n.tolist(), np.asarray(lower, dtype=float).tolist(),
                            np.asarray(upper, dtype=float).tolist()):
        if abs(d) < 1e-15:
            if b < lw - 1e-12 or b > up + 1e-12:
                return np.inf, -np.inf
            continue
        t1, t2 = (lw - b) / d, (up - b) / d
        if t1 > t2:
            t1, t2 = t2, t1
        lo, hi = max(lo, t1), min(hi, t2)
    return lo, hi


def min_peak_coordinate(base, n) -> float:
    """t minimising max_i |base_i + t n_i| (exact: the optimum lies at a crossing of two lines)."""
    a, b = np.asarray(base, dtype=float), np.asarray(n, dtype=float)
    cands = [0.0]
    m = a.size
    for i in range(m):
        if abs(b[i]) > 1e-15:
            cands.append(-a[i] / b[i])
        for k in range(i + 1, m):
            if abs(b[i] - b[k]) > 1e-15:
                cands.append((a[k] - a[i]) / (b[i] - b[k]))
            if abs(b[i] + b[k]) > 1e-15:
                cands.append(-(a[i] + a[k]) / (b[i] + b[k]))
    t = np.asarray(cands)
    peaks = np.max(np.abs(a[None, :] + t[:, None] * b[None, :]), axis=1)
    return float(t[np.argmin(peaks)])


def _best_effort(base: np.ndarray, n: np.ndarray, sign: np.ndarray, min_magnitude: float,
                 limit: np.ndarray | None) -> float:
    """t maximising the worst constraint margin: min over S_i u_i - m and, with a limit,
    lim_i - |u_i| (concave piecewise linear in t; the optimum is at a crossing of two lines)."""
    offsets = [sign * base - min_magnitude]
    slopes = [sign * n]
    if limit is not None:
        offsets += [limit - base, limit + base]
        slopes += [-n, n]
    c, d = np.concatenate(offsets), np.concatenate(slopes)
    cands = [0.0]
    for i in range(c.size):
        for k in range(i + 1, c.size):
            if abs(d[i] - d[k]) > 1e-15:
                cands.append((c[k] - c[i]) / (d[i] - d[k]))
    t = np.asarray(cands)
    worst = np.min(c[None, :] + t[:, None] * d[None, :], axis=1)
    return float(t[np.argmax(worst)])


def resolve(jac, force, *, method: str = "min_norm", offset=None, limit=None, sign=None,
            min_magnitude: float = 0.0, preload: float = 0.0) -> Resolution:
    """Choose torques (4,) for a platform force F (3,) by one of ``RESOLUTION_METHODS``.

    Args:
        jac: J (4, 3) at the current pose.
        force: platform force F = J^T (u - offset), (3,) [N, N, N m].
        method: the criterion.
        offset: torque added on the drives' own account (4,), e.g. friction compensation.
        limit: drive torque limit (4,) or scalar [N m]; when given and the null space can
            keep every |u_i| below it, the nearest such t to the criterion's choice is used.
        sign: sign pattern (4,) for antibacklash (required) and the orientation of preload.
        min_magnitude: m >= 0 for antibacklash [N m].
        preload: null-space content n . u of the result for ``preload`` [N m].

    Returns:
        A :class:`Resolution`.

    Raises:
        ValueError: unknown method, or antibacklash without a sign pattern.
    """
    if method not in RESOLUTION_METHODS:
        raise ValueError(f"unknown redundancy method {method!r}; valid: {', '.join(RESOLUTION_METHODS)}")
    s = None if sign is None else check_sign_pattern(sign, np.shape(jac)[0])
    if method == "antibacklash" and s is None:
        raise ValueError("antibacklash needs a sign pattern (4 entries of +1/-1)")
    if np.shape(jac) == (4, 3) and _compiled:
        return _resolve_compiled(jac, force, method, offset, limit, s, min_magnitude, preload)
    n = oriented_null_direction(jac, s)
    offset = None if offset is None else np.asarray(offset, dtype=float)
    u0 = min_norm_base(jac, force)
    base = u0 if offset is None else u0 + offset
    drives = base.size
    if limit is None:
        lim = None
    else:
        lim = np.asarray(limit, dtype=float)
        if lim.shape != (drives,):
            lim = np.full(drives, float(lim))
    message = ""
    feasible = True
    margin = np.nan

    if method == "min_norm":
        # minimum |u| overall (offset included): u0 is orthogonal to n, so removing the
        # offset's null part leaves the smallest total
        t = 0.0 if offset is None else -float(n @ offset)
    elif method == "preload":
        # the total's null-space content is the preload (the offset's own part removed)
        t = float(preload) - (0.0 if offset is None else float(n @ offset))
    elif method == "min_peak":
        t = min_peak_coordinate(base, n)
    else:
        if s is None:
            raise ValueError("antibacklash needs a sign pattern (4 entries of +1/-1)")
        lower = np.where(s > 0, min_magnitude, -np.inf)
        upper = np.where(s > 0, np.inf, -min_magnitude)
        if lim is not None:
            lower, upper = np.maximum(lower, -lim), np.minimum(upper, lim)
        lo, hi = _interval(base, n, lower, upper)
        if lo <= hi:
            t = min(max(0.0, lo), hi)
        else:
            feasible = False
            t = _best_effort(base, n, s, min_magnitude, lim)
            message = (f"no torques with sign pattern {s.astype(int).tolist()} and |u_i| >= {min_magnitude:g} N m"
                       + (" within the drive limit" if lim is not None else "") + " make this platform force")
        u = base + t * n
        margin = float(np.min(s * u) - min_magnitude)
        return Resolution(u, feasible, t, n, margin, message)

    if lim is not None:
        lo, hi = _interval(base, n, -lim, lim)
        if lo <= hi:
            t = min(max(t, lo), hi)
        else:
            feasible = False
            message = "the platform force needs more than the drive limit on some drive"
        u = base + t * n
        margin = float(np.min(lim - np.abs(u)))
    else:
        u = base + t * n
    return Resolution(u, feasible, t, n, margin, message)


# -- compiled fast path for the Crosshead's 4x3 case ---------------------------------------------
_METHOD_CODES = {name: k for k, name in enumerate(RESOLUTION_METHODS)}


@njit(cache=True, error_model="numpy")
def _resolve_4x3(jac, force, offset, limit, sign, method, orient_by_sign, min_mag, preload, use_limit,
                 u_out, n_out):  # pragma: no cover - compiled
    """The 1-D resolution of ``resolve`` for J (4, 3) in one compiled call.

    Writes the torques to u_out and the oriented null direction to n_out; returns
    (t, feasible, margin, status) with status 0 ok, 1 J rank deficient.
    """
    a = jac
    m12 = a[1, 0] * (a[2, 1] * a[3, 2] - a[2, 2] * a[3, 1]) - a[1, 1] * (a[2, 0] * a[3, 2] - a[2, 2] * a[3, 0]) \
        + a[1, 2] * (a[2, 0] * a[3, 1] - a[2, 1] * a[3, 0])
    m02 = a[0, 0] * (a[2, 1] * a[3, 2] - a[2, 2] * a[3, 1]) - a[0, 1] * (a[2, 0] * a[3, 2] - a[2, 2] * a[3, 0]) \
        + a[0, 2] * (a[2, 0] * a[3, 1] - a[2, 1] * a[3, 0])
    m01 = a[0, 0] * (a[1, 1] * a[3, 2] - a[1, 2] * a[3, 1]) - a[0, 1] * (a[1, 0] * a[3, 2] - a[1, 2] * a[3, 0]) \
        + a[0, 2] * (a[1, 0] * a[3, 1] - a[1, 1] * a[3, 0])
    m00 = a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0]) \
        + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
    n_out[0], n_out[1], n_out[2], n_out[3] = m12, -m02, m01, -m00
    norm = math.sqrt(m12 * m12 + m02 * m02 + m01 * m01 + m00 * m00)
    if norm == 0.0:
        return 0.0, False, math.nan, 1
    flip = False
    if orient_by_sign:
        flip = (n_out[0] * sign[0] + n_out[1] * sign[1] + n_out[2] * sign[2] + n_out[3] * sign[3]) < 0.0
    else:
        big = 0
        for i in range(1, 4):
            if abs(n_out[i]) > abs(n_out[big]):
                big = i
        flip = n_out[big] < 0.0
    scale = -1.0 / norm if flip else 1.0 / norm
    for i in range(4):
        n_out[i] *= scale
    # u0 = J (J^T J)^-1 F by Cholesky of the 3x3 normal matrix
    g = np.empty((3, 3))
    for r in range(3):
        for col in range(3):
            acc = 0.0
            for i in range(4):
                acc += a[i, r] * a[i, col]
            g[r, col] = acc
    w = np.empty(3)
    solve3_spd(g, force, w)
    base = np.empty(4)
    noff = 0.0
    for i in range(4):
        base[i] = a[i, 0] * w[0] + a[i, 1] * w[1] + a[i, 2] * w[2] + offset[i]
        noff += n_out[i] * offset[i]
    inf = math.inf
    feasible = True
    lower = np.empty(4)
    upper = np.empty(4)
    if method == 1:   # antibacklash
        for i in range(4):
            if sign[i] > 0:
                lower[i], upper[i] = min_mag, inf
            else:
                lower[i], upper[i] = -inf, -min_mag
    else:
        for i in range(4):
            lower[i], upper[i] = -inf, inf
    if use_limit:
        for i in range(4):
            lower[i] = max(lower[i], -limit[i])
            upper[i] = min(upper[i], limit[i])
    lo, hi = -inf, inf
    for i in range(4):
        d = n_out[i]
        if abs(d) < 1e-15:
            if base[i] < lower[i] - 1e-12 or base[i] > upper[i] + 1e-12:
                lo, hi = inf, -inf
            continue
        t1, t2 = (lower[i] - base[i]) / d, (upper[i] - base[i]) / d
        if t1 > t2:
            t1, t2 = t2, t1
        lo, hi = max(lo, t1), min(hi, t2)
    if method == 0:
        t = -noff
    elif method == 3:
        t = preload - noff
    elif method == 2:
        t = 0.0
        best = inf
        for k in range(-1, 4):
            for j in range(k + 1, 4):
                for sgn in (-1.0, 1.0):
                    if k < 0:
                        den = n_out[j]
                        cand = -base[j] / den if abs(den) > 1e-15 else 0.0
                    else:
                        den = n_out[k] - sgn * n_out[j]
                        if abs(den) <= 1e-15:
                            continue
                        cand = (sgn * base[j] - base[k]) / den
                    peak = 0.0
                    for i in range(4):
                        peak = max(peak, abs(base[i] + cand * n_out[i]))
                    if peak < best:
                        best, t = peak, cand
    else:
        t = 0.0
    if lo <= hi:
        t = min(max(t, lo), hi)
    elif method == 1 or use_limit:
        feasible = False
        if method == 1:
            # best effort: the t maximising the worst constraint margin (sign margins
            # S_i u_i - m, and lim_i -+ u_i when limited); concave piecewise linear in t
            nl = 12 if use_limit else 4
            c = np.empty(12)
            dd = np.empty(12)
            for i in range(4):
                c[i], dd[i] = sign[i] * base[i] - min_mag, sign[i] * n_out[i]
                c[4 + i], dd[4 + i] = limit[i] - base[i], -n_out[i]
                c[8 + i], dd[8 + i] = limit[i] + base[i], n_out[i]
            best = -inf
            t = 0.0
            for k in range(nl):
                for j in range(k, nl):
                    if j == k:
                        cand = 0.0
                    else:
                        den = dd[k] - dd[j]
                        if abs(den) <= 1e-15:
                            continue
                        cand = (c[j] - c[k]) / den
                    worst = inf
                    for i in range(nl):
                        worst = min(worst, c[i] + cand * dd[i])
                    if worst > best:
                        best, t = worst, cand
    margin = math.nan
    for i in range(4):
        u_out[i] = base[i] + t * n_out[i]
    if method == 1:
        margin = inf
        for i in range(4):
            margin = min(margin, sign[i] * u_out[i] - min_mag)
    elif use_limit:
        margin = inf
        for i in range(4):
            margin = min(margin, limit[i] - abs(u_out[i]))
    return t, feasible, margin, 0


_ZEROS4 = np.zeros(4)
_ONES4 = np.ones(4)


def _resolve_compiled(jac, force, method, offset, limit, sign, min_magnitude, preload) -> Resolution:
    j = np.ascontiguousarray(jac, dtype=float)
    f = np.ascontiguousarray(force, dtype=float).reshape(3)
    off = _ZEROS4 if offset is None else np.ascontiguousarray(offset, dtype=float).reshape(4)
    lim = _ONES4 if limit is None else np.ascontiguousarray(np.broadcast_to(np.asarray(limit, dtype=float), (4,)))
    sg = _ONES4 if sign is None else sign
    u, n = np.empty(4), np.empty(4)
    t, feasible, margin, status = _resolve_4x3(j, f, off, lim, sg, _METHOD_CODES[method], sign is not None,
                                               float(min_magnitude), float(preload), limit is not None, u, n)
    if status:
        raise ValueError("J has rank below its column count: no unique null direction")
    message = "" if feasible else _infeasible_message(method, sign, min_magnitude, limit is not None)
    return Resolution(u, bool(feasible), float(t), n, float(margin), message)



class Resolver:
    """A redundancy resolution with its settings checked once, for the control loop.

    ``Resolver(method, limit=..., sign=..., min_magnitude=..., preload=...)(jac, force,
    offset)`` equals ``resolve(jac, force, method=..., offset=offset, ...)`` for the 4x3 case
    (any other shape goes through ``resolve``), without re-validating per call.

    Raises:
        ValueError: unknown method, bad sign pattern or limit, antibacklash without a pattern.
    """

    def __init__(self, method: str = "min_norm", *, limit=None, sign=None, min_magnitude: float = 0.0,
                 preload: float = 0.0):
        if method not in RESOLUTION_METHODS:
            raise ValueError(f"unknown redundancy method {method!r}; valid: {', '.join(RESOLUTION_METHODS)}")
        self.method = method
        self.sign = None if sign is None else check_sign_pattern(sign)
        if method == "antibacklash" and self.sign is None:
            raise ValueError("antibacklash needs a sign pattern (4 entries of +1/-1)")
        if limit is None:
            self.limit = None
        else:
            lim = np.ascontiguousarray(np.broadcast_to(np.asarray(limit, dtype=float), (4,)))
            if not (np.isfinite(lim).all() and (lim > 0).all()):
                raise ValueError(f"limit must be positive, got {lim.tolist()}")
            self.limit = lim
        if not (np.isfinite(min_magnitude) and min_magnitude >= 0):
            raise ValueError(f"min_magnitude must be >= 0, got {min_magnitude}")
        self.min_magnitude = float(min_magnitude)
        self.preload = float(preload)
        self._code = _METHOD_CODES[method]
        self._sign = _ONES4 if self.sign is None else self.sign
        self._limit = _ONES4 if self.limit is None else self.limit

    def __call__(self, jac: np.ndarray, force: np.ndarray, offset: np.ndarray | None = None) -> Resolution:
        if jac.shape != (4, 3) or not _compiled:
            return resolve(jac, force, method=self.method, offset=offset, limit=self.limit, sign=self.sign,
                           min_magnitude=self.min_magnitude, preload=self.preload)
        u, n = np.empty(4), np.empty(4)
        t, feasible, margin, status = _resolve_4x3(
            jac, force, _ZEROS4 if offset is None else offset, self._limit, self._sign, self._code,
            self.sign is not None, self.min_magnitude, self.preload, self.limit is not None, u, n)
        if status:
            raise ValueError("J has rank below its column count: no unique null direction")
        message = ""
        if not feasible:
            message = _infeasible_message(self.method, self.sign, self.min_magnitude, self.limit is not None)
        return Resolution(u, bool(feasible), float(t), n, float(margin), message)


def _infeasible_message(method: str, sign, min_magnitude: float, limited: bool) -> str:
    if method == "antibacklash":
        return (f"no torques with sign pattern {np.asarray(sign).astype(int).tolist()} and |u_i| >= "
                f"{min_magnitude:g} N m" + (" within the drive limit" if limited else "")
                + " make this platform force")
    return "the platform force needs more than the drive limit on some drive"

# -- general LP formulations -----------------------------------------------------------------
@dataclass(frozen=True)
class LPResult:
    """Result of an LP formulation.

    Attributes:
        solution: the optimal vector (NaN-filled when not solved).
        feasible: the LP has a solution.
        value: the optimal objective value (NaN when infeasible).
        status: the solver's status code; message: its text.
    """

    solution: np.ndarray
    feasible: bool
    value: float
    status: int
    message: str


def _linprog(c, a_ub, b_ub, a_eq, b_eq, bounds, size) -> LPResult:
    from scipy.optimize import linprog  # imported here: only the maps and tests need it
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs")
    if res.status == 0:
        return LPResult(np.asarray(res.x), True, float(res.fun), 0, str(res.message))
    return LPResult(np.full(size, np.nan), False, np.nan, int(res.status), str(res.message))


def antibacklash_for_all_forces_lp(jac, sign) -> LPResult:
    """Paper 001 eq. 10: does some xi >= 1 with J_S^T xi = 0 exist, J_S = diag(S) J?

    Then every platform force is a nonnegative combination of the columns of J_S^T, i.e. the
    sign pattern admits torques for every force (given enough magnitude). ``value`` is the
    smallest sum of xi (any scale works; xi >= 1 normalises it). Works for any number of
    redundant drives.
    """
    j = _check_jacobian(jac)
    s = check_sign_pattern(sign, j.shape[0])
    js = s[:, None] * j
    m = j.shape[0]
    return _linprog(np.ones(m), None, None, js.T, np.zeros(j.shape[1]), [(1.0, None)] * m, m)


def antibacklash_lp(jac, force, sign, *, min_magnitude: float = 0.0, limit=None, offset=None) -> LPResult:
    """Torques u with J^T (u - offset) = F, S_i u_i >= m, |u_i| <= limit, minimising |u|_1.

    The general form of the ``antibacklash`` criterion (any number of drives).
    """
    j = _check_jacobian(jac)
    m = j.shape[0]
    s = check_sign_pattern(sign, m)
    off = np.zeros(m) if offset is None else np.asarray(offset, dtype=float)
    lim = np.full(m, np.inf) if limit is None else np.broadcast_to(np.asarray(limit, dtype=float), (m,))
    bounds = []
    for si, li in zip(s, lim):
        lo, hi = (min_magnitude, li) if si > 0 else (-li, -min_magnitude)
        bounds.append((lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None))
    # with fixed signs |u|_1 = S . u
    return _linprog(s, None, None, j.T, np.asarray(force, dtype=float) + j.T @ off, bounds, m)


def min_peak_lp(jac, force, *, offset=None) -> LPResult:
    """Minimise max |u_i| subject to J^T (u - offset) = F: variables (u, p), objective p."""
    j = _check_jacobian(jac)
    m, d = j.shape
    off = np.zeros(m) if offset is None else np.asarray(offset, dtype=float)
    c = np.zeros(m + 1)
    c[-1] = 1.0
    eye = np.eye(m)
    a_ub = np.block([[eye, -np.ones((m, 1))], [-eye, -np.ones((m, 1))]])
    a_eq = np.hstack([j.T, np.zeros((d, 1))])
    res = _linprog(c, a_ub, np.zeros(2 * m), a_eq, np.asarray(force, dtype=float) + j.T @ off,
                   [(None, None)] * m + [(0.0, None)], m + 1)
    if res.feasible:
        return LPResult(res.solution[:m], True, res.value, res.status, res.message)
    return LPResult(np.full(m, np.nan), False, np.nan, res.status, res.message)


def antibacklash_margin(jac, sign) -> float:
    """How strongly a pose admits the sign pattern for every force: min_i S_i n_i.

    n is the unit null direction oriented toward S. Positive: the pattern holds for every
    force with enough preload (the region of paper 001 Fig. 4); negative: outside.
    """
    s = check_sign_pattern(sign, np.shape(jac)[0])
    n = oriented_null_direction(jac, s)
    return float(np.min(s * n))


def antibacklash_interval(jac, force, sign, *, min_magnitude: float = 0.0, limit=None,
                          offset=None) -> tuple[float, float]:
    """The admissible t interval [lo, hi] of the antibacklash constraints (lo > hi: none)."""
    s = check_sign_pattern(sign, np.shape(jac)[0])
    n = oriented_null_direction(jac, s)
    base = min_norm_base(jac, force, offset)
    lower = np.where(s > 0, min_magnitude, -np.inf)
    upper = np.where(s > 0, np.inf, -min_magnitude)
    if limit is not None:
        lim = np.broadcast_to(np.asarray(limit, dtype=float), base.shape)
        lower, upper = np.maximum(lower, -lim), np.minimum(upper, lim)
    return _interval(base, n, lower, upper)
