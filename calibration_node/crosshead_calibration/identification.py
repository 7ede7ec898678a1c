"""Identification model: predicted encoder readings and their derivatives, batched over samples.

The parameter vector ``p`` is the 28-vector of DESIGN §3 (``Geometry.to_vector`` order):
base_x, base_y, outer_length, inner_length, platform_x, platform_y, encoder_offset, each
(4,) in drive order. Leg i depends on seven of them only (its own column of each field), so
derivatives are kept compact as (N, 4, 7) with the column map ``LEG_COLUMNS`` (4, 7).

Model of leg i at pose q = (x, y, psi): platform point B_i = (x, y) + R(psi) b_i, elbow
C_i = A_i + a_i (cos theta_i, sin theta_i), closure |B_i - C_i| = l_i, encoder reading
phi_i = theta_i + o_i. The arm angle theta_i is the closed-form IK of the leg in its fixed
assembly mode; its derivatives come from the implicit function theorem on the closure
f = |B - C|^2 - l^2: d theta / dz = (df/dz) / (2 a w . u') with w = B - C and
u' = (-sin theta, cos theta). All of it is vectorised numpy over samples; nothing here
imports rclpy.

Optional encoder eccentricity terms: a reading error once per revolution of the arm,
e sin(theta + ph) = s sin(theta) + c cos(theta), linear in (s, c) = e (cos ph, sin ph). With
them the parameter vector is the 36-vector: the 28 above, then ``eccentricity_sin[1..4]``
and ``eccentricity_cos[1..4]`` [rad], and the reading is
phi_i = theta_i + o_i + s_i sin(theta_i) + c_i cos(theta_i). Every derivative through the
arm angle then carries d phi / d theta = 1 + s cos(theta) - c sin(theta); d phi / d s =
sin(theta), d phi / d c = cos(theta). Which model applies follows from the vector's length
(28 or 36); the 28-vector takes exactly the path it takes without the terms.

Residuals are in encoder space: r = wrap(phi_measured - phi_predicted) [rad], the space in
which the measurement noise (quantization) is independent and identical per drive.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crosshead_model.geometry import GEOMETRY_FIELDS, NUM_DRIVES, Geometry

NUM_PARAMETERS = len(GEOMETRY_FIELDS) * NUM_DRIVES   # 28
#: Column of the 28-vector for (leg, local parameter k), local order = GEOMETRY_FIELDS.
LEG_COLUMNS = np.array([[k * NUM_DRIVES + i for k in range(len(GEOMETRY_FIELDS))]
                        for i in range(NUM_DRIVES)])
_BX, _BY, _A, _L, _PX, _PY, _OFF = range(7)
#: Parameter indices that are encoder offsets [rad] (the others are lengths [m]).
OFFSET_INDICES = np.arange(24, 28)
#: The eccentricity terms: 8 entries after the 28, sine terms then cosine terms [rad].
NUM_ECCENTRICITY = 2 * NUM_DRIVES
NUM_PARAMETERS_ECCENTRIC = NUM_PARAMETERS + NUM_ECCENTRICITY   # 36
ECCENTRICITY_INDICES = np.arange(NUM_PARAMETERS, NUM_PARAMETERS_ECCENTRIC)
ECCENTRICITY_FIELDS = ("eccentricity_sin", "eccentricity_cos")
#: LEG_COLUMNS with each leg's two eccentricity terms appended, (4, 9): columns of the 36-vector.
LEG_COLUMNS_ECCENTRIC = np.array([[*LEG_COLUMNS[i], NUM_PARAMETERS + i, NUM_PARAMETERS + NUM_DRIVES + i]
                                  for i in range(NUM_DRIVES)])


def wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi] [rad]."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def parameter_scale(geometry: Geometry, *, eccentricity: bool = False) -> np.ndarray:
    """The length [m] one unit of each of the 28 parameters stands for: 1 for the lengths,
    the outer arm's length for an encoder offset (its arc at the arm tip); with
    ``eccentricity`` the 36, an eccentricity term scaled like its drive's offset."""
    scale = np.ones(NUM_PARAMETERS_ECCENTRIC if eccentricity else NUM_PARAMETERS)
    scale[OFFSET_INDICES] = geometry.outer_length
    if eccentricity:
        scale[ECCENTRICITY_INDICES] = np.tile(geometry.outer_length, 2)
    return scale


def parameter_names(*, eccentricity: bool = False) -> list[str]:
    """Names of the 28 parameters, e.g. ``base_x[1]`` (drive 1 is index 1, 1-based); with
    ``eccentricity`` the 36, ending ``eccentricity_sin[1..4]``, ``eccentricity_cos[1..4]``."""
    fields = GEOMETRY_FIELDS + (ECCENTRICITY_FIELDS if eccentricity else ())
    return [f"{f}[{i + 1}]" for f in fields for i in range(NUM_DRIVES)]


def eccentricity_terms(amplitude: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """The 8 terms (s[1..4], c[1..4]) of errors amplitude x sin(theta + phase), each (4,)
    [rad]: s = amplitude cos(phase), c = amplitude sin(phase)."""
    e, ph = np.asarray(amplitude, dtype=float), np.asarray(phase, dtype=float)
    return np.concatenate([e * np.cos(ph), e * np.sin(ph)])


@dataclass(frozen=True)
class LegEvaluation:
    """Model of every leg at every sample.

    Attributes:
        drive_angles: predicted encoder readings, (N, 4) [rad].
        pose_jacobian: d phi / d q, (N, 4, 3) (the kinematic Jacobian J per sample).
        parameter_jacobian: d phi / d p for each leg's own seven parameters, (N, 4, 7),
            local order ``GEOMETRY_FIELDS``; columns in the 28-vector: ``LEG_COLUMNS``.
            With the eccentricity terms (a 36-vector) (N, 4, 9), the leg's sine and cosine
            terms last; columns: ``LEG_COLUMNS_ECCENTRIC``.
        reachable: the leg closes and is away from stretched/folded, (N, 4) bool.
    """

    drive_angles: np.ndarray
    pose_jacobian: np.ndarray
    parameter_jacobian: np.ndarray
    reachable: np.ndarray


def evaluate_legs(parameters: np.ndarray, elbow: np.ndarray, poses: np.ndarray, *,
                  want_parameter_jacobian: bool = True) -> LegEvaluation:
    """Predicted encoder readings and their derivatives for poses (N, 3).

    Args:
        parameters: the 28-vector (28,), or the 36-vector with the eccentricity terms.
        elbow: assembly mode per leg (4,), +1 or -1 (``Geometry.elbow``).
        poses: platform poses (N, 3) [m, m, rad].
        want_parameter_jacobian: skip d phi / d p when only FK is needed.

    Returns:
        LegEvaluation; rows of unreachable legs hold the clamped solution (flagged).
    """
    p = np.asarray(parameters, dtype=float)
    q = np.atleast_2d(np.asarray(poses, dtype=float))
    bx, by, a, length = p[0:4], p[4:8], p[8:12], p[12:16]
    px, py, off = p[16:20], p[20:24], p[24:28]
    c, s = np.cos(q[:, 2:3]), np.sin(q[:, 2:3])                   # (N, 1)
    rbx, rby = c * px - s * py, s * px + c * py                    # R(psi) b, (N, 4)
    dx, dy = q[:, 0:1] + rbx - bx, q[:, 1:2] + rby - by            # B - A
    dist = np.hypot(dx, dy)
    cosg = (a * a + dist * dist - length * length) / (2.0 * a * np.maximum(dist, 1e-12))
    reachable = np.abs(cosg) < 1.0 - 1e-9
    theta = np.arctan2(dy, dx) + elbow * np.arccos(np.clip(cosg, -1.0, 1.0))
    ct, st = np.cos(theta), np.sin(theta)
    wx, wy = dx - a * ct, dy - a * st                              # w = B - C
    den = a * (-wx * st + wy * ct)                                 # a w . u'
    den = np.where(np.abs(den) < 1e-15, 1e-15, den)
    jac = np.empty(q.shape[:1] + (NUM_DRIVES, 3))
    jac[..., 0] = wx / den
    jac[..., 1] = wy / den
    jac[..., 2] = (-wx * rby + wy * rbx) / den
    dp = np.empty(0)
    if want_parameter_jacobian:
        dp = np.empty(q.shape[:1] + (NUM_DRIVES, 7))
        dp[..., _BX] = -wx / den
        dp[..., _BY] = -wy / den
        dp[..., _A] = -(wx * ct + wy * st) / den
        dp[..., _L] = -length / den
        # d B / d b = R(psi): row w^T R
        dp[..., _PX] = (wx * c + wy * s) / den
        dp[..., _PY] = (-wx * s + wy * c) / den
        dp[..., _OFF] = 1.0
    if p.shape[0] == NUM_PARAMETERS:
        return LegEvaluation(theta + off, jac, dp, reachable)
    return _with_eccentricity(p, theta + off, theta, jac, dp, reachable)


def _with_eccentricity(p: np.ndarray, angles: np.ndarray, theta: np.ndarray, jac: np.ndarray,
                       dp: np.ndarray, reachable: np.ndarray) -> LegEvaluation:
    """The evaluation of the 28 with the eccentricity terms p[28:36] added (module docstring)."""
    if p.shape[0] != NUM_PARAMETERS_ECCENTRIC:
        raise ValueError(f"parameter vector must have {NUM_PARAMETERS} or {NUM_PARAMETERS_ECCENTRIC} entries, "
                         f"got {p.shape[0]}")
    s, c = p[NUM_PARAMETERS:NUM_PARAMETERS + NUM_DRIVES], p[NUM_PARAMETERS + NUM_DRIVES:]
    st, ct = np.sin(theta), np.cos(theta)
    gain = 1.0 + s * ct - c * st                                   # d phi / d theta, (N, 4)
    jac = jac * gain[..., None]
    if dp.size:
        full = np.empty(dp.shape[:-1] + (9,))
        full[..., :_OFF] = dp[..., :_OFF] * gain[..., None]
        full[..., _OFF] = 1.0
        full[..., 7] = st
        full[..., 8] = ct
        dp = full
    return LegEvaluation(angles + s * st + c * ct, jac, dp, reachable)


def scatter_rows(compact: np.ndarray) -> np.ndarray:
    """Expand per-leg compact rows (..., 4, 7) into full rows (..., 4, 28); with the
    eccentricity terms (..., 4, 9) into (..., 4, 36)."""
    eccentric = compact.shape[-1] == 9
    columns = LEG_COLUMNS_ECCENTRIC if eccentric else LEG_COLUMNS
    full = np.zeros(compact.shape[:-1] + (NUM_PARAMETERS_ECCENTRIC if eccentric else NUM_PARAMETERS,))
    for i in range(NUM_DRIVES):
        full[..., i, columns[i]] = compact[..., i, :]
    return full


@dataclass(frozen=True)
class PoseSolution:
    """Batched forward kinematics under a parameter vector.

    Attributes:
        poses: (N, 3) [m, m, rad].
        converged: (N,) bool: the Gauss-Newton step fell below tolerance with all legs
            reachable.
        residual: encoder-space residual at the solution, (N, 4) [rad].
    """

    poses: np.ndarray
    converged: np.ndarray
    residual: np.ndarray


def solve_poses(parameters: np.ndarray, elbow: np.ndarray, encoder_angles: np.ndarray,
                guess: np.ndarray, *, measured_poses: np.ndarray | None = None,
                pose_weight: np.ndarray | None = None, encoder_sigma: float = 1.0,
                max_iterations: int = 20, tolerance: float = 1e-13) -> PoseSolution:
    """Least-squares poses for many samples at once (warm-started Gauss-Newton).

    Minimises |wrap(phi_k - phi(q_k))|^2 / sigma^2 (+ |W (q_meas_k - q_k)|^2 with external
    pose measurements) per sample k.

    Args:
        encoder_angles: measured readings (N, 4) [rad].
        guess: starting poses (N, 3), e.g. the previous solution.
        measured_poses: external pose measurements (N, 3) or None.
        pose_weight: 1 / std of the pose measurement (3,) [1/m, 1/m, 1/rad].
        encoder_sigma: std of an encoder reading [rad] (weights the encoder rows).
        tolerance: step size at which a sample is converged [m] (psi counted x 0.1 m).
    """
    q = np.array(guess, dtype=float, copy=True)
    phi = np.asarray(encoder_angles, dtype=float)
    done = np.zeros(len(q), dtype=bool)
    active = np.arange(len(q))
    scale = np.array([1.0, 1.0, 0.1])
    for _ in range(max_iterations):
        if active.size == 0:
            break
        ev = evaluate_legs(parameters, elbow, q[active], want_parameter_jacobian=False)
        r = wrap(phi[active] - ev.drive_angles) / encoder_sigma
        jac = ev.pose_jacobian / encoder_sigma
        normal = np.einsum("nia,nib->nab", jac, jac)
        rhs = np.einsum("nia,ni->na", jac, r)
        if measured_poses is not None:
            w2 = np.asarray(pose_weight, dtype=float) ** 2
            normal = normal + np.einsum("a,ab->ab", w2, np.eye(3))[None]
            rhs = rhs + w2 * (measured_poses[active] - q[active])
        try:
            step = np.linalg.solve(normal, rhs[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = np.stack([np.linalg.lstsq(m, v, rcond=None)[0] for m, v in zip(normal, rhs)])
        step = np.where(np.isfinite(step), step, 0.0)
        # Limit a step to 1 cm / 0.1 rad so a bad guess cannot fling a sample away.
        big = np.max(np.abs(step) / np.array([0.01, 0.01, 0.1]), axis=1, keepdims=True)
        step = step / np.maximum(big, 1.0)
        q[active] += step
        small = np.max(np.abs(step) * scale, axis=1) < tolerance
        done[active[small]] = True
        active = active[~small]
    ev = evaluate_legs(parameters, elbow, q, want_parameter_jacobian=False)
    ok = done & np.all(ev.reachable, axis=1) & np.all(np.isfinite(q), axis=1)
    return PoseSolution(q, ok, wrap(phi - ev.drive_angles))


@dataclass(frozen=True)
class ReducedSystem:
    """Per-sample equations about the geometry after the poses have been eliminated.

    Each sample k contributes m_k = (rows - 3) equations e_k = U_k^T rho_k with Jacobian
    U_k^T G_p, where rho_k is the weighted residual (4 encoder rows, plus 3 pose rows in
    external mode), G_q, G_p its derivatives by pose and parameters, and U_k an orthonormal
    basis of the left null space of G_q (variable projection, Kaufman's approximation).

    Attributes:
        residual: (N, m) reduced residuals in units of encoder_sigma (dimensionless).
        jacobian: (N, m, P) d residual / d p [1 / parameter unit] (P = 28, or 36 with the
            eccentricity terms).
        valid: (N,) bool: FK converged and every leg reachable.
        poses: (N, 3) the eliminated poses.
    """

    residual: np.ndarray
    jacobian: np.ndarray
    valid: np.ndarray
    poses: np.ndarray


def reduced_system(parameters: np.ndarray, elbow: np.ndarray, encoder_angles: np.ndarray,
                   guess: np.ndarray, *, encoder_sigma: float,
                   measured_poses: np.ndarray | None = None,
                   pose_weight: np.ndarray | None = None) -> ReducedSystem:
    """Solve the poses, then build the reduced residuals and Jacobians (see ReducedSystem)."""
    sol = solve_poses(parameters, elbow, encoder_angles, guess, measured_poses=measured_poses,
                      pose_weight=pose_weight, encoder_sigma=encoder_sigma)
    ev = evaluate_legs(parameters, elbow, sol.poses)
    rho = sol.residual / encoder_sigma                               # (N, 4)
    g_q = -ev.pose_jacobian / encoder_sigma                          # (N, 4, 3)
    g_p = -scatter_rows(ev.parameter_jacobian) / encoder_sigma       # (N, 4, 28)
    n = len(rho)
    if measured_poses is not None:
        w = np.asarray(pose_weight, dtype=float)
        rho = np.concatenate([rho, w * (measured_poses - sol.poses)], axis=1)
        g_q = np.concatenate([g_q, np.broadcast_to(-np.diag(w), (n, 3, 3))], axis=1)
        g_p = np.concatenate([g_p, np.zeros((n, 3, g_p.shape[-1]))], axis=1)
    finite = np.all(np.isfinite(g_q), axis=(1, 2))
    g_q = np.where(finite[:, None, None], g_q, 0.0)
    if g_q.shape[1] == NUM_DRIVES:
        basis = left_null_vector(g_q)[..., None]                      # (N, 4, 1)
    else:
        u_full, _, _ = np.linalg.svd(g_q, full_matrices=True)
        basis = u_full[:, :, 3:]                                      # (N, rows, rows - 3)
    residual = np.einsum("nrm,nr->nm", basis, rho)
    jacobian = np.einsum("nrm,nrp->nmp", basis, g_p)
    # Sign of the null vector is arbitrary; fix it so residual signs are comparable.
    sign = np.where(basis[:, 0:1, :] < 0.0, -1.0, 1.0)[:, 0, :]
    residual *= sign
    jacobian *= sign[..., None]
    valid = sol.converged & finite & np.all(np.isfinite(residual), axis=1)
    return ReducedSystem(residual, jacobian, valid, sol.poses)


def left_null_vector(jac: np.ndarray) -> np.ndarray:
    """Unit vectors n with n^T J = 0 for a stack of 4x3 matrices (N, 4, 3) -> (N, 4).

    The generalised cross product: n_i = (-1)^i det(J without row i). Closed form, so it
    costs a few flops per sample instead of a batched SVD.
    """
    rows = [np.delete(jac, i, axis=1) for i in range(4)]
    n = np.stack([(-1.0) ** i * np.linalg.det(r) for i, r in enumerate(rows)], axis=1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0.0, norm, 1.0)


def geometry_from_parameters(parameters: np.ndarray, elbow: np.ndarray) -> Geometry:
    """The Geometry of a 28-vector (of a 36-vector: its first 28, the terms left out)."""
    return Geometry.from_vector(np.asarray(parameters, dtype=float)[:NUM_PARAMETERS], elbow=elbow)
