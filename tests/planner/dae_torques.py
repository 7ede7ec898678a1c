"""Drive torques of planned knots from the body-coordinate DAE, for checking the planner.

The planner's torque figure comes from the compiled independent-coordinate model
(``inverse_dynamics_batch``: F = M(q) q_ddot + c - g, distributed as u = J (J^T J)^-1 F,
friction added). This helper reaches the torques by another road, the DAE of
``crosshead_model.dae`` (nine bodies, 27 absolute coordinates, 24 joint constraints, a
constant diagonal mass matrix), which shares nothing with that model but the closed-form IK
that places the bodies:

    Ms s_ddot + Phi_s^T lambda = Q_gravity + B (u - friction),    Phi_s s_ddot = gamma

1. Body positions and velocities of the platform state (``dae.body_state``); the joint
   residual Phi(s) is returned, so a wrong IK would show as bodies that do not fit together.
2. With Phi_s = [D | P] split into the 24 dependent body coordinates and the platform's
   three, R = [-D^-1 P; I] (27, 3) maps platform velocities to body velocities, s_dot =
   R q_dot (its columns span the null space of Phi_s), and the dependent body accelerations
   follow from the acceleration constraint, D s_ddot_dep = gamma - P q_ddot (gamma is the
   DAE's own ``dae._gamma``, the one its forward dynamics uses).
3. Virtual work along R removes the multipliers (Phi_s R = 0):
   R^T B (u - friction) = R^T (Ms s_ddot - Q_gravity) = F. B (27, 4) puts drive i's torque
   on the angle of drive arm i, so R^T B is the transposed drive Jacobian J^T of the
   constraints, built here without ``crosshead_model.kinematics.jacobian``.
4. Four drives, three equations: ``feasibility.torque_check`` reports the torques of
   ``inverse_dynamics_batch``, the minimum-norm friction-free torque plus friction. The same
   resolution here is ``pinv(J^T) F`` (numpy's SVD-based pseudo-inverse, not the planner's
   normal equations), plus the drives' friction (viscous plus c_C tanh(rate / w), as in
   ``crosshead_model.dynamics`` and ``dae.forward_dynamics_dae``) at the drive arm rates of
   step 1.
"""
from __future__ import annotations

import numpy as np

from crosshead_model import dae
from crosshead_model.geometry import RobotModel

_N_DEPENDENT = 24                         # body coordinates other than the platform's (x, y, psi)
_DRIVE_ARM_ANGLES = 3 * np.arange(4) + 2  # bodies 0..3 are the drive arms, each (x_G, y_G, theta)


def dae_torques(model: RobotModel, poses, velocities, accelerations) -> tuple[np.ndarray, float]:
    """Minimum-norm drive torques that produce planned platform motions, by the DAE.

    Args:
        model: the robot (geometry, masses, drives, gravity).
        poses, velocities, accelerations: (N, 3) each [m, m, rad and their rates].

    Returns:
        The torques (N, 4) [N m] and the largest joint residual |Phi(s)| met [m].
    """
    q = np.asarray(poses, dtype=float)
    qd = np.asarray(velocities, dtype=float)
    qdd = np.asarray(accelerations, dtype=float)
    masses = dae.mass_diagonal(model)
    gravity = np.zeros(27)
    gravity[0::3] = masses[0::3] * model.gravity[0]
    gravity[1::3] = masses[1::3] * model.gravity[1]
    b = np.zeros((27, 4))
    b[_DRIVE_ARM_ANGLES, np.arange(4)] = 1.0
    d = model.drives
    out = np.empty((q.shape[0], 4))
    residual = 0.0
    for n in range(q.shape[0]):
        s, sd = dae.body_state(model, q[n], qd[n])
        residual = max(residual, float(np.abs(dae.constraint_residual(model, s)).max()))
        phi_s = dae.constraint_jacobian(model, s)
        dep, ind = phi_s[:, :_N_DEPENDENT], phi_s[:, _N_DEPENDENT:]
        # one solve gives both the dependent accelerations and the velocity map R
        rhs = np.column_stack([dae._gamma(model, s, sd) - ind @ qdd[n], -ind])
        sol = np.linalg.solve(dep, rhs)
        sdd = np.concatenate([sol[:, 0], qdd[n]])
        r = np.vstack([sol[:, 1:], np.eye(3)])                      # (27, 3)
        force = r.T @ (masses * sdd - gravity)
        rates = sd[_DRIVE_ARM_ANGLES]
        friction = d.viscous * rates + d.coulomb * np.tanh(rates / d.coulomb_smoothing)
        out[n] = np.linalg.pinv(r.T @ b) @ force + friction
    return out, residual
