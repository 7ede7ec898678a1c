"""Workspace analysis: conditioning, singularity margins, and maps over a grid.

Two kinds of singularity matter. A *leg* singularity: outer and inner arm aligned
(stretched or folded), the leg's row of J blows up. A *platform* singularity: the inner arms'
lines of action no longer span the platform's force space (rank of the 4x3 constraint matrix
with rows u_i^T P_i drops). The redundant leg keeps the robot clear of the latter wherever one
three-leg subset degenerates, which the per-subset figures show.

Conditioning uses psi made a length by the platform radius r (DESIGN §4):
J_s = J diag(1, 1, 1/r), inverse condition number sigma_min / sigma_max.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from . import kernels as k
from .geometry import Geometry
from .kinematics import SINGULAR_COS, packed_geometry

LEG_SUBSETS = tuple(combinations(range(4), 3))


def _inverse_condition(mat: np.ndarray) -> float:
    sv = np.linalg.svd(mat, compute_uv=False)
    return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0


@dataclass(frozen=True)
class PoseConditioning:
    """Singularity and conditioning figures at one pose.

    Attributes:
        reachable: every leg can be assembled.
        inverse_condition: of the scaled J (4x3), 0..1.
        subset_inverse_condition: of each 3-leg subset's scaled J (3x3), (4,), subsets in
            ``LEG_SUBSETS`` order (legs 123, 124, 134, 234).
        leg_margin: |sin| of the angle between outer and inner arm per leg, (4,).
        leg_distance: distance to stretched or folded per leg, (4,) [m]
            (min(a + b - |AB|, |AB| - |a - b|)).
        platform_margin: inverse condition of the scaled constraint matrix (rows u_i^T P_i).
    """

    reachable: bool
    inverse_condition: float
    subset_inverse_condition: np.ndarray
    leg_margin: np.ndarray
    leg_distance: np.ndarray
    platform_margin: float


def pose_conditioning(geometry: Geometry, pose, *, radius: float | None = None) -> PoseConditioning:
    """Conditioning figures at one pose (never raises for an unreachable pose)."""
    q = np.asarray(pose, dtype=float).reshape(3)
    r = geometry.platform_radius if radius is None else radius
    table = np.empty((4, k.L_SIZE))
    bad = k.leg_table(packed_geometry(geometry), q, table)
    dist = np.hypot(table[:, k.L_BX] - geometry.base_x, table[:, k.L_BY] - geometry.base_y)
    a, b = geometry.outer_length, geometry.inner_length
    leg_distance = np.minimum(a + b - dist, dist - np.abs(a - b))
    reachable = bad == 0 and bool(np.all(np.abs(table[:, k.L_COSG]) < SINGULAR_COS))
    if not reachable:
        return PoseConditioning(False, 0.0, np.zeros(4), np.zeros(4), leg_distance, 0.0)
    jac = np.empty((4, 3))
    k.jacobian_from_table(table, jac)
    scale = np.diag([1.0, 1.0, 1.0 / r])
    js = jac @ scale
    n = table[:, k.L_NX:k.L_NY + 1] / np.linalg.norm(table[:, k.L_NX:k.L_NY + 1], axis=1, keepdims=True)
    npsi = -n[:, 0] * table[:, k.L_RBY] + n[:, 1] * table[:, k.L_RBX]
    constraint = np.column_stack([n, npsi]) @ scale
    return PoseConditioning(
        reachable=True,
        inverse_condition=_inverse_condition(js),
        subset_inverse_condition=np.array([_inverse_condition(js[list(s)]) for s in LEG_SUBSETS]),
        leg_margin=np.abs(table[:, k.L_DEN]) / (a * b),
        leg_distance=leg_distance,
        platform_margin=_inverse_condition(constraint),
    )


@dataclass(frozen=True)
class WorkspaceMap:
    """Conditioning figures over an x-y grid at one psi; arrays are (len(y), len(x))."""

    x: np.ndarray
    y: np.ndarray
    psi: float
    reachable: np.ndarray
    inverse_condition: np.ndarray
    worst_subset_inverse_condition: np.ndarray
    min_leg_margin: np.ndarray
    platform_margin: np.ndarray


def workspace_map(geometry: Geometry, x, y, psi: float = 0.0) -> WorkspaceMap:
    """Map the conditioning over a grid of platform positions at orientation psi."""
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    shape = (ys.size, xs.size)
    reach = np.zeros(shape, dtype=bool)
    inv, worst, legm, plat = (np.zeros(shape) for _ in range(4))
    for iy, yv in enumerate(ys):
        for ix, xv in enumerate(xs):
            c = pose_conditioning(geometry, (xv, yv, psi))
            reach[iy, ix] = c.reachable
            inv[iy, ix] = c.inverse_condition
            worst[iy, ix] = c.subset_inverse_condition.min()
            legm[iy, ix] = c.leg_margin.min()
            plat[iy, ix] = c.platform_margin
    return WorkspaceMap(xs, ys, float(psi), reach, inv, worst, legm, plat)
