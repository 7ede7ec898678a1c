"""Dynamics in independent coordinates q = (x, y, psi) (paper 001, eqs. 1-2).

    M(q) q_ddot + c(q, q_dot) = g(q) + J(q)^T (u - friction(phi_dot))

M = R^T Ms R, c = R^T Ms R_dot q_dot with the analytic R_dot q_dot of ``kernels.py``, g the
generalized gravity (and optional platform spring) force, J^T the input map. Friction per
drive is viscous plus Coulomb smoothed as c_C tanh(phi_dot / w); the width w
(``drives.coulomb_smoothing``, default 0.01 rad/s) trades the sharpness of stiction for the
stiffness of the equations: its slope c_C / w sets the fastest time constant
I_drive / (c_v + c_C / w), which the simulator's substep count respects (see
``stable_substeps``).
"""
from __future__ import annotations

import numpy as np

from . import kernels as k
from .errors import UnreachablePoseError
from .geometry import RobotModel
from .kinematics import inverse_kinematics
from .mechanism import DynamicsTerms


def _packed(model: RobotModel, packed: np.ndarray | None) -> np.ndarray:
    return model.packed if packed is None else packed


def _raise_unreachable(model: RobotModel, pose) -> None:
    """Raise UnreachablePoseError with IK's reason (the leg and why)."""
    inverse_kinematics(model.geometry, pose)
    raise UnreachablePoseError(f"pose {np.asarray(pose).tolist()} is unreachable")


def _state(pose, velocity) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(pose, dtype=float).reshape(3)
    qd = np.asarray(velocity, dtype=float).reshape(3)
    return q, qd


def dynamics_terms(model: RobotModel, pose, velocity, *, packed: np.ndarray | None = None) -> DynamicsTerms:
    """M, c, g, J at the state (pose, velocity).

    Raises:
        UnreachablePoseError: the pose is outside the workspace.
    """
    q, qd = _state(pose, velocity)
    table = np.empty((4, k.L_SIZE))
    jac = np.empty((4, 3))
    phid, jdqd = np.empty(4), np.empty(4)
    mass, bias, gen = np.empty((3, 3)), np.empty(3), np.empty(3)
    bad = k.dynamics_terms(_packed(model, packed), q, qd, table, jac, phid, jdqd, mass, bias, gen)
    if bad:
        _raise_unreachable(model, q)
    return DynamicsTerms(mass, bias, gen, jac, phid, jdqd)


def friction(model: RobotModel, drive_rates) -> np.ndarray:
    """Drive friction torques (4,) [N m] at arm rates (4,) [rad/s]."""
    d = model.drives
    w = np.asarray(drive_rates, dtype=float)
    return d.viscous * w + d.coulomb * np.tanh(w / d.coulomb_smoothing)


def forward_dynamics(model: RobotModel, pose, velocity, torques, *,
                     packed: np.ndarray | None = None) -> np.ndarray:
    """Platform acceleration q_ddot (3,) for applied drive torques (4,) [N m]."""
    q, qd = _state(pose, velocity)
    u = np.asarray(torques, dtype=float).reshape(4)
    qdd, rates = np.empty(3), np.empty(2)
    if k.forward_dynamics_into(_packed(model, packed), q, qd, u, qdd, rates):
        _raise_unreachable(model, q)
    return qdd


def inverse_dynamics(model: RobotModel, pose, velocity, acceleration, *,
                     with_friction: bool = True, packed: np.ndarray | None = None) -> np.ndarray:
    """Minimum-norm drive torques (4,) that produce the acceleration (3,).

    The platform force F = M q_ddot + c - g is distributed by u = J (J^T J)^-1 F, the
    smallest |u| with J^T u = F; ``with_friction`` adds the friction the drives must overcome.
    """
    u = inverse_dynamics_batch(model, np.reshape(pose, (1, 3)), np.reshape(velocity, (1, 3)),
                               np.reshape(acceleration, (1, 3)), with_friction=with_friction, packed=packed)
    if not np.all(np.isfinite(u)):
        _raise_unreachable(model, pose)
    return u[0]


def inverse_dynamics_batch(model: RobotModel, poses, velocities, accelerations, *,
                           with_friction: bool = True, packed: np.ndarray | None = None,
                           in_use=None) -> np.ndarray:
    """Minimum-norm torques for N samples (N, 3) each -> (N, 4); unreachable rows are NaN.

    ``in_use`` (4,) bool: the drives that carry the load (default all); the others are
    commanded zero and their friction is carried by the rest (with three, the one solution).
    """
    q = np.ascontiguousarray(poses, dtype=float)
    qd = np.ascontiguousarray(velocities, dtype=float)
    qdd = np.ascontiguousarray(accelerations, dtype=float)
    use = _ALL_DRIVES if in_use is None else _drive_mask(in_use)
    out = np.empty((q.shape[0], 4))
    k.inverse_dynamics_batch(_packed(model, packed), q, qd, qdd, with_friction, use, out)
    return out


_ALL_DRIVES = np.ones(4)


def _drive_mask(in_use) -> np.ndarray:
    use = np.asarray(in_use, dtype=bool).reshape(-1)
    if use.shape != (4,) or use.sum() < 3:
        raise ValueError(f"in_use must name the 4 drives with at least three in use, got {use.tolist()}")
    return use.astype(float)


def kinetic_energy(model: RobotModel, pose, velocity) -> float:
    """0.5 q_dot^T M q_dot [J]."""
    t = dynamics_terms(model, pose, velocity)
    qd = np.asarray(velocity, dtype=float)
    return float(0.5 * qd @ t.mass @ qd)


def gravity_potential(model: RobotModel, pose) -> float:
    """Potential energy of gravity, -g . sum(m r_com) [J] (zero on a horizontal table)."""
    ik = inverse_kinematics(model.geometry, pose)
    g = model.gravity
    base = model.geometry.base
    m_out, m_in = model.inertia.outer_arm_mass, model.inertia.inner_arm_mass
    com_out = 0.5 * (base + ik.elbows)
    com_in = 0.5 * (ik.elbows + ik.platform_points)
    total = (m_out[:, None] * com_out).sum(0) + (m_in[:, None] * com_in).sum(0) \
        + model.inertia.platform_mass * np.asarray(pose, dtype=float)[:2]
    return float(-g @ total)


def stable_substeps(model: RobotModel, period: float, *, safety: float = 0.5) -> int:
    """Smallest RK4 substep count that resolves the stiffest drive mode at this period.

    The smoothed Coulomb term has slope c_C / w at zero speed; with the drive-side inertia
    I this is a mode with rate lambda = (c_v + c_C / w) / I. RK4 is stable for h lambda < 2.78
    and accurate well below that; ``safety`` is the h lambda aimed at.
    """
    inert = model.inertia
    drive_inertia = inert.outer_arm_mass * model.geometry.outer_length ** 2 / 3 + inert.rotor_inertia
    rate = np.max((model.drives.viscous + model.drives.coulomb / model.drives.coulomb_smoothing) / drive_inertia)
    return max(1, int(np.ceil(period * rate / safety)))
