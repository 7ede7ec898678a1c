"""An independent formulation for checking: the DAE in absolute body coordinates.

Nine rigid bodies (four drive arms, four passive arms, the platform), each with its centre of
mass and angle (x_G, y_G, theta): 27 coordinates, tied by 24 joint constraints
(pivot at A_i, elbow joint, platform joint). As in paper 002 the equations are

    Ms s_ddot + Phi_s^T lambda = Q,     Phi_s s_ddot = gamma

with a constant diagonal mass matrix and Lagrange multipliers, solved here as one KKT system.
Nothing of ``kernels.py`` is used except closed-form IK for the initial body positions, so
agreement with ``dynamics.forward_dynamics`` checks the mass matrix, the velocity terms, the
input map and the friction of the independent-coordinate model.
"""
from __future__ import annotations

import numpy as np

from .geometry import RobotModel
from .kinematics import inverse_kinematics

_N_BODIES = 9
_PLATFORM = 8


def _e(theta: float) -> np.ndarray:
    return np.array([np.cos(theta), np.sin(theta)])


def _e_prime(theta: float) -> np.ndarray:
    return np.array([-np.sin(theta), np.cos(theta)])


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _joints(model: RobotModel):
    """Joint constraints as lists of (sign, body, local point); body -1 is the fixed frame."""
    g = model.geometry
    joints = []
    for i in range(4):
        a, b = g.outer_length[i], g.inner_length[i]
        outer, inner = i, 4 + i
        # drive pivot: point (-a/2, 0) of the drive arm at A_i
        joints.append(([(1.0, outer, np.array([-a / 2, 0.0]))], g.base[i]))
        # elbow: end (a/2, 0) of the drive arm = start (-b/2, 0) of the passive arm
        joints.append(([(1.0, outer, np.array([a / 2, 0.0])), (-1.0, inner, np.array([-b / 2, 0.0]))], None))
        # platform joint: end (b/2, 0) of the passive arm = B_i on the platform
        joints.append(([(1.0, inner, np.array([b / 2, 0.0])),
                        (-1.0, _PLATFORM, g.platform_points[i])], None))
    return joints


def body_state(model: RobotModel, pose, velocity) -> tuple[np.ndarray, np.ndarray]:
    """Body coordinates s (27,) from IK, and their velocities from the velocity constraints."""
    ik = inverse_kinematics(model.geometry, pose)
    g = model.geometry
    s = np.zeros(3 * _N_BODIES)
    for i in range(4):
        a, b = g.outer_length[i], g.inner_length[i]
        th_o = ik.arm_angles[i]
        th_i = ik.passive_angles[i]
        s[3 * i:3 * i + 3] = [*(g.base[i] + a / 2 * _e(th_o)), th_o]
        s[3 * (4 + i):3 * (4 + i) + 3] = [*(ik.elbows[i] + b / 2 * _e(th_i)), th_i]
    s[3 * _PLATFORM:] = np.asarray(pose, dtype=float)
    phi_s = constraint_jacobian(model, s)
    # velocities: platform part given, the rest from Phi_s s_dot = 0
    dep, ind = phi_s[:, :24], phi_s[:, 24:]
    sd = np.zeros(27)
    sd[24:] = np.asarray(velocity, dtype=float)
    sd[:24] = np.linalg.solve(dep, -ind @ sd[24:])
    return s, sd


def constraint_residual(model: RobotModel, s: np.ndarray) -> np.ndarray:
    """Phi(s) (24,): zero when the bodies are assembled."""
    out = []
    for terms, fixed in _joints(model):
        r = np.zeros(2) if fixed is None else -np.asarray(fixed, dtype=float)
        for sign, body, local in terms:
            x, y, th = s[3 * body:3 * body + 3]
            r = r + sign * (np.array([x, y]) + _rot(th) @ local)
        out.append(r)
    return np.concatenate(out)


def constraint_jacobian(model: RobotModel, s: np.ndarray) -> np.ndarray:
    """Phi_s (24, 27)."""
    joints = _joints(model)
    phi_s = np.zeros((2 * len(joints), 3 * _N_BODIES))
    for row, (terms, _) in enumerate(joints):
        for sign, body, local in terms:
            th = s[3 * body + 2]
            phi_s[2 * row:2 * row + 2, 3 * body:3 * body + 2] += sign * np.eye(2)
            phi_s[2 * row:2 * row + 2, 3 * body + 2] += sign * (_rot(th + np.pi / 2) @ local)
    return phi_s


def _gamma(model: RobotModel, s: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """Right side of Phi_s s_ddot = gamma: the centripetal terms of each joint point."""
    out = []
    for terms, _ in _joints(model):
        r = np.zeros(2)
        for sign, body, local in terms:
            th, w = s[3 * body + 2], sd[3 * body + 2]
            r = r + sign * (_rot(th) @ local) * w * w
        out.append(r)
    return np.concatenate(out)


def mass_diagonal(model: RobotModel) -> np.ndarray:
    """Diagonal of Ms (27,): masses and centroidal inertias (drive arm plus rotor)."""
    g, inert = model.geometry, model.inertia
    diag = np.zeros(3 * _N_BODIES)
    for i in range(4):
        mo, mi = inert.outer_arm_mass[i], inert.inner_arm_mass[i]
        diag[3 * i:3 * i + 3] = [mo, mo, mo * g.outer_length[i] ** 2 / 12 + inert.rotor_inertia[i]]
        diag[3 * (4 + i):3 * (4 + i) + 3] = [mi, mi, mi * g.inner_length[i] ** 2 / 12]
    diag[24:] = [inert.platform_mass, inert.platform_mass, inert.platform_inertia]
    return diag


def forward_dynamics_dae(model: RobotModel, pose, velocity, torques) -> np.ndarray:
    """Platform acceleration (3,) from the KKT system of the body-coordinate DAE."""
    s, sd = body_state(model, pose, velocity)
    phi_s = constraint_jacobian(model, s)
    ms = np.diag(mass_diagonal(model))
    q = np.zeros(27)
    d = model.drives
    u = np.asarray(torques, dtype=float)
    for body in range(_N_BODIES):
        mass = ms[3 * body, 3 * body]
        q[3 * body:3 * body + 2] += mass * model.gravity
    for i in range(4):
        rate = sd[3 * i + 2]
        q[3 * i + 2] += u[i] - (d.viscous[i] * rate + d.coulomb[i] * np.tanh(rate / d.coulomb_smoothing))
    n = phi_s.shape[0]
    kkt = np.block([[ms, phi_s.T], [phi_s, np.zeros((n, n))]])
    rhs = np.concatenate([q, _gamma(model, s, sd)])
    sol = np.linalg.solve(kkt, rhs)
    return sol[24:27]
