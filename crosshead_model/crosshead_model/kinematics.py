"""Kinematics of the Crosshead: inverse per leg, forward from four redundant drives, J, J_dot.

Conventions (DESIGN §3, §8): a pose is (x, y, psi) [m, m, rad]; a *drive angle* is what the
drive's encoder reads, the outer arm's angle in the frame plus the encoder offset of the
geometry, continuous (never wrapped): each leg stays on the branch through its home-pose
angle in (-pi, pi]. The *arm angle* is the physical angle (drive angle minus offset).

Leg i: drive pivot A_i, elbow C_i = A_i + a_i (cos arm_i, sin arm_i), platform point
B_i = p + R(psi) b_i, with |B_i - C_i| = inner_length_i. The assembly mode (``elbow``) fixes
on which side of A_i B_i the elbow lies.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels as k
from .errors import ForwardKinematicsError, UnreachablePoseError
from .geometry import Geometry
from .mechanism import FKResult

#: A leg closer than this to stretched/folded (|cos| of the triangle angle) is unreachable:
#: the Jacobian row blows up there, so the pose is refused rather than solved.
SINGULAR_COS = 1.0 - 1e-9


def packed_geometry(geometry: Geometry) -> np.ndarray:
    """The kernels' flat array for a geometry (cached per geometry object)."""
    cached = geometry.__dict__.get("_packed")
    if cached is None:
        cached = np.zeros(k.P_SIZE)
        k.pack_geometry_into(cached, geometry)
        cached.setflags(write=False)
        geometry.__dict__["_packed"] = cached   # frozen dataclass: cache beside the fields
    return cached


def _pose(pose) -> np.ndarray:
    q = np.asarray(pose, dtype=float)
    if q.shape != (3,):
        raise ValueError(f"pose must have 3 entries (x, y, psi), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"pose must be finite, got {q.tolist()}")
    return q


@dataclass(frozen=True)
class IKResult:
    """Inverse kinematics of all four legs at one pose.

    Attributes:
        drive_angles: encoder readings, (4,) [rad].
        arm_angles: physical outer-arm angles, (4,) [rad].
        passive_angles: inner-arm angles in the frame, (4,) [rad].
        elbows: elbow points C_i, (4, 2) [m].
        platform_points: B_i in the frame, (4, 2) [m].
        leg_margin: sine of the angle between outer and inner arm per leg, (4,); 0 means
            stretched or folded (leg singularity).
    """

    drive_angles: np.ndarray
    arm_angles: np.ndarray
    passive_angles: np.ndarray
    elbows: np.ndarray
    platform_points: np.ndarray
    leg_margin: np.ndarray


def _table(geometry: Geometry, q: np.ndarray) -> tuple[np.ndarray, int]:
    table = np.empty((4, k.L_SIZE))
    bad = k.leg_table(packed_geometry(geometry), q, table)
    return table, bad


def _reachability_reason(geometry: Geometry, q: np.ndarray, table: np.ndarray) -> tuple[str, int] | None:
    for i in range(4):
        cosg = table[i, k.L_COSG]
        if table[i, k.L_OK] == 0.0 or abs(cosg) >= SINGULAR_COS:
            dist = float(np.hypot(table[i, k.L_BX] - geometry.base_x[i], table[i, k.L_BY] - geometry.base_y[i]))
            a, b = geometry.outer_length[i], geometry.inner_length[i]
            if dist >= a + b - 1e-12:
                why = f"stretched: |A{i + 1}B{i + 1}| = {dist:.4f} m >= outer + inner = {a + b:.4f} m"
            else:
                why = f"folded: |A{i + 1}B{i + 1}| = {dist:.4f} m <= |outer - inner| = {abs(a - b):.4f} m"
            return (f"pose ({q[0]:.4f} m, {q[1]:.4f} m, {q[2]:.4f} rad) is unreachable: "
                    f"leg {i + 1} would be {why}"), i
    return None


def _reachable_table(geometry: Geometry, pose) -> tuple[np.ndarray, np.ndarray]:
    """The checked pose and its leg table; UnreachablePoseError naming the leg otherwise."""
    q = _pose(pose)
    table, _ = _table(geometry, q)
    problem = _reachability_reason(geometry, q, table)
    if problem is not None:
        raise UnreachablePoseError(problem[0], leg=problem[1])
    return q, table


def inverse_kinematics(geometry: Geometry, pose) -> IKResult:
    """Closed-form inverse kinematics of every leg in the fixed assembly mode.

    Raises:
        UnreachablePoseError: a leg cannot reach (its ``reason`` names the leg and why).
    """
    _, table = _reachable_table(geometry, pose)
    margin = table[:, k.L_DEN] / (geometry.outer_length * geometry.inner_length)
    return IKResult(
        drive_angles=table[:, k.L_DRIVE].copy(),
        arm_angles=table[:, k.L_ARM].copy(),
        passive_angles=table[:, k.L_PASSIVE].copy(),
        elbows=table[:, k.L_CX:k.L_CY + 1].copy(),
        platform_points=table[:, k.L_BX:k.L_BY + 1].copy(),
        leg_margin=np.abs(margin),
    )


def drive_angles(geometry: Geometry, pose) -> np.ndarray:
    """Encoder readings at a pose, (4,) [rad]; raises UnreachablePoseError like IK."""
    return inverse_kinematics(geometry, pose).drive_angles


def drive_angles_batch(geometry: Geometry, poses) -> tuple[np.ndarray, np.ndarray]:
    """IK for many poses (N, 3): drive angles (N, 4) and a reachable mask (N,).

    Unreachable rows hold NaN. No exception: the caller decides (the planner names the
    first bad sample).
    """
    qs = np.asarray(poses, dtype=float)
    out = np.full((qs.shape[0], 4), np.nan)
    ok = np.zeros(qs.shape[0], dtype=bool)
    p = packed_geometry(geometry)
    table = np.empty((4, k.L_SIZE))
    for n, q in enumerate(qs):
        bad = k.leg_table(p, q, table)
        if bad == 0 and np.all(np.abs(table[:, k.L_COSG]) < SINGULAR_COS):
            out[n] = table[:, k.L_DRIVE]
            ok[n] = True
    return out, ok


def jacobian(geometry: Geometry, pose) -> np.ndarray:
    """J (4, 3) with drive rates phi_dot = J q_dot [rad/s per (m/s, m/s, rad/s)]."""
    _, table = _reachable_table(geometry, pose)
    jac = np.empty((4, 3))
    k.jacobian_from_table(table, jac)
    return jac


def jacobian_dot(geometry: Geometry, pose, velocity) -> np.ndarray:
    """dJ/dt (4, 3) at a pose moving with platform velocity (3,)."""
    _, table = _reachable_table(geometry, pose)
    qd = np.asarray(velocity, dtype=float).reshape(3)
    jac = np.empty((4, 3))
    k.jacobian_from_table(table, jac)
    jdot = np.empty((4, 3))
    k.jacobian_dot_from_table(packed_geometry(geometry), table, jac, qd, jdot)
    return jdot


def velocity_from_drive_rates(jac: np.ndarray, drive_rates) -> np.ndarray:
    """Platform velocity (3,) from the 4 drive rates by least squares on phi_dot = J q_dot."""
    sol, *_ = np.linalg.lstsq(jac, np.asarray(drive_rates, dtype=float), rcond=None)
    return sol


def _assembly_mode_matches(geometry: Geometry, encoder_angles: np.ndarray, pose: np.ndarray) -> bool:
    arm = encoder_angles - geometry.encoder_offset
    e = np.column_stack([np.cos(arm), np.sin(arm)])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    b = pose[:2] + np.column_stack([c * geometry.platform_x - s * geometry.platform_y,
                                    s * geometry.platform_x + c * geometry.platform_y])
    d = b - geometry.base
    side = np.sign(d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0])
    return bool(np.all(side == geometry.elbow))


# Starting poses for a cold start: home first, then a coarse grid over the workspace.
COLD_STARTS = [np.zeros(3)] + [np.array([x, y, r]) for r in (0.0, -0.4, 0.4)
                                for x in (-0.1, 0.0, 0.1) for y in (-0.1, 0.0, 0.1)]


def forward_kinematics(geometry: Geometry, encoder_angles, guess=None, *,
                       max_iterations: int = 30, tolerance: float = 1e-12) -> FKResult:
    """Platform pose from the four drive (encoder) angles.

    Args:
        encoder_angles: (4,) [rad], as the drives report them.
        guess: warm start (3,), typically the previous pose; ``None`` does a cold start that
            searches from home and a grid of poses for the solution in the robot's assembly
            mode.
        tolerance: stop when the step is below this [m] (psi counted times 0.1 m).

    Raises:
        ForwardKinematicsError: a cold start found no solution in the assembly mode.
    """
    phi = np.asarray(encoder_angles, dtype=float)
    if phi.shape != (4,) or not np.all(np.isfinite(phi)):
        raise ValueError(f"encoder_angles must be 4 finite numbers, got {encoder_angles!r}")
    p = packed_geometry(geometry)
    pose = np.empty(3)
    resid = np.empty(4)
    if guess is not None:
        it = k.forward_kinematics_lm(p, phi, np.asarray(guess, dtype=float), max_iterations, tolerance, pose, resid)
        ok = it > 0 and _assembly_mode_matches(geometry, phi, pose)
        if ok:
            return FKResult(pose.copy(), resid.copy(), it, True)
    best: FKResult | None = None
    for start in COLD_STARTS:
        it = k.forward_kinematics_lm(p, phi, start, max_iterations, tolerance, pose, resid)
        if it > 0 and _assembly_mode_matches(geometry, phi, pose):
            cand = FKResult(pose.copy(), resid.copy(), it, True)
            if best is None or cand.residual_norm < best.residual_norm - 1e-12:
                best = cand
            if cand.residual_norm < 1e-6:   # consistent readings: this is the solution
                return cand
    if best is None:
        raise ForwardKinematicsError(
            f"no pose in the robot's assembly mode matches drive angles {np.round(phi, 6).tolist()}")
    return best

