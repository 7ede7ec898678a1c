"""Redundancy helpers: four drives for three DOF.

Platform force F = J^T u (paper 001 eq. 5). J^T is 3x4, so u is unique only up to the
one-dimensional null space of J^T: torques along it push the drives against each other and
make no platform force (internal torque, "fighting").
"""
from __future__ import annotations

import numpy as np


def min_norm_torques(jac: np.ndarray, force) -> np.ndarray:
    """Smallest |u| (4,) with J^T u = F (3,): u = J (J^T J)^-1 F (paper 001, centralized eq. 7)."""
    jac = np.asarray(jac, dtype=float)
    return jac @ np.linalg.solve(jac.T @ jac, np.asarray(force, dtype=float))


def null_space_direction(jac: np.ndarray) -> np.ndarray:
    """Unit vector n (4,) with J^T n = 0, its sign fixed so that its largest entry is positive."""
    _, _, vt = np.linalg.svd(np.asarray(jac, dtype=float).T)
    n = vt[-1]
    return n if n[np.argmax(np.abs(n))] > 0 else -n


def projector(jac: np.ndarray) -> np.ndarray:
    """P = J (J^T J)^-1 J^T (4, 4): keeps the part of a torque vector that makes platform force."""
    jac = np.asarray(jac, dtype=float)
    return jac @ np.linalg.solve(jac.T @ jac, jac.T)


def internal_torque(jac: np.ndarray, torques) -> float:
    """|(I - J J^+) u| [N m]: the part of u that makes no platform force (DESIGN §7)."""
    u = np.asarray(torques, dtype=float)
    return float(np.linalg.norm(u - projector(jac) @ u))
