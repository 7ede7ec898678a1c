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


def wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi] [rad]."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def parameter_scale(geometry: Geometry) -> np.ndarray:
    """The length [m] one unit of each of the 28 parameters stands for: 1 for the lengths,
    the outer arm's length for an encoder offset (its arc at the arm tip)."""
    scale = np.ones(NUM_PARAMETERS)
    scale[OFFSET_INDICES] = geometry.outer_length
    return scale


def parameter_names() -> list[str]:
    """Names of the 28 parameters, e.g. ``base_x[1]`` (drive 1 is index 1, 1-based)."""
    return [f"{f}[{i + 1}]" for f in GEOMETRY_FIELDS for i in range(NUM_DRIVES)]


@dataclass(frozen=True)
class LegEvaluation:
    """Model of every leg at every sample.

    Attributes:
        drive_angles: predicted encoder readings, (N, 4) [rad].
        pose_jacobian: d phi / d q, (N, 4, 3) (the kinematic Jacobian J per sample).
        parameter_jacobian: d phi / d p for each leg's own seven parameters, (N, 4, 7),
            local order ``GEOMETRY_FIELDS``; columns in the 28-vector: ``LEG_COLUMNS``.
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
        parameters: the 28-vector (28,).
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
    return LegEvaluation(theta + off, jac, dp, reachable)


def scatter_rows(compact: np.ndarray) -> np.ndarray:
    """Expand per-leg compact rows (..., 4, 7) into full rows (..., 4, 28)."""
    full = np.zeros(compact.shape[:-1] + (NUM_PARAMETERS,))
    for i in range(NUM_DRIVES):
        full[..., i, LEG_COLUMNS[i]] = compact[..., i, :]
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
        jacobian: (N, m, 28) d residual / d p [1 / parameter unit].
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
        g_p = np.concatenate([g_p, np.zeros((n, 3, NUM_PARAMETERS))], axis=1)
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
    """The Geometry of a 28-vector."""
    return Geometry.from_vector(parameters, elbow=elbow)
