"""Compiled kernels: leg kinematics, dynamics terms, forward kinematics and the integrator.

These are the hot paths of the simulator (tens of thousands of forward-dynamics calls per
simulated second) and of every controller step, so they are scalar loops compiled with
numba instead of numpy expressions: a numpy version spends ~50 us per evaluation in call
overhead on 3x3 and 4x3 arrays, the compiled one about 1 us. The public, checked API is in
``kinematics.py`` and ``dynamics.py``; nothing here validates its input.

Model data travels as one flat float64 array (``pack_model``), laid out by the ``P_*``
offsets below.

Mechanics (independent coordinates q = (x, y, psi), paper 001 eq. 2): the physical
coordinates are the drive arm angles, the elbows C_i, the platform points B_i and the
platform pose. In them the kinetic energy has a constant mass matrix (the outer arm is a
rod rotating about A_i plus the reflected rotor inertia; the inner arm a uniform rod whose
energy is m/6 (|vC|^2 + vC.vB + |vB|^2); the platform a rigid body), so with s_dot = R q_dot
the equations of motion are R^T Ms R q_ddot + R^T Ms R_dot q_dot = R^T Q. Each leg adds its
rows of R (drive row = row of J, elbow rows = t J, platform-point rows = P) and of R_dot q_dot
(J_dot q_dot and the centripetal terms), computed analytically below.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# error_model="numpy": a division by zero gives inf/NaN (caught by the callers' checks) instead
# of raising from inside compiled code, and the hot loops carry no zero checks.

# -- layout of the packed model array -----------------------------------------------------
P_BX, P_BY, P_A, P_B, P_PX, P_PY, P_OFF = 0, 4, 8, 12, 16, 20, 24   # the 28-vector
P_ELBOW = 28          # assembly mode signs
P_REF = 32            # arm angles at the home pose, the branch that keeps angles continuous
P_IOUT = 36           # outer arm inertia about the pivot plus rotor [kg m^2]
P_MIN = 40            # inner arm mass
P_MOUT = 44           # outer arm mass
P_MP, P_IP = 48, 49   # platform mass, inertia
P_VISC, P_COUL, P_WIDTH = 50, 54, 58
P_GRAV = 59           # gravity (2)
P_SPRING_K, P_SPRING_Q0 = 61, 64   # optional platform spring (diagonal stiffness, rest pose)
P_ULIM = 67
P_SIZE = 71

# -- columns of the per-leg table computed by leg_table -----------------------------------
L_ARM, L_DRIVE, L_BX, L_BY, L_CX, L_CY, L_NX, L_NY = 0, 1, 2, 3, 4, 5, 6, 7
L_TX, L_TY, L_RBX, L_RBY, L_DEN, L_COSG, L_PASSIVE, L_OK = 8, 9, 10, 11, 12, 13, 14, 15
L_SIZE = 16

TWO_PI = 2.0 * math.pi


def pack_geometry_into(out: np.ndarray, geometry) -> None:
    """Fill the kinematic part (28-vector, elbow, home branch) of a packed array."""
    out[0:28] = geometry.to_vector()
    out[P_ELBOW:P_ELBOW + 4] = geometry.elbow
    # Home-pose arm angles in (-pi, pi]; angles stay on the branch continuous from there.
    for i in range(4):
        dx = geometry.platform_x[i] - geometry.base_x[i]
        dy = geometry.platform_y[i] - geometry.base_y[i]
        a, b = geometry.outer_length[i], geometry.inner_length[i]
        dist = math.hypot(dx, dy)
        cosg = min(1.0, max(-1.0, (a * a + dist * dist - b * b) / (2.0 * a * dist)))
        raw = math.atan2(dy, dx) + geometry.elbow[i] * math.acos(cosg)
        out[P_REF + i] = math.atan2(math.sin(raw), math.cos(raw))


def pack_model(model, *, spring_stiffness=None, spring_rest=None) -> np.ndarray:
    """Flat float64 array of everything the kernels read, shape (P_SIZE,)."""
    p = np.zeros(P_SIZE)
    pack_geometry_into(p, model.geometry)
    g, inert, drv = model.geometry, model.inertia, model.drives
    p[P_IOUT:P_IOUT + 4] = inert.outer_arm_mass * g.outer_length ** 2 / 3.0 + inert.rotor_inertia
    p[P_MIN:P_MIN + 4] = inert.inner_arm_mass
    p[P_MOUT:P_MOUT + 4] = inert.outer_arm_mass
    p[P_MP], p[P_IP] = inert.platform_mass, inert.platform_inertia
    p[P_VISC:P_VISC + 4] = drv.viscous
    p[P_COUL:P_COUL + 4] = drv.coulomb
    p[P_WIDTH] = drv.coulomb_smoothing
    p[P_GRAV:P_GRAV + 2] = model.gravity
    if spring_stiffness is not None:
        p[P_SPRING_K:P_SPRING_K + 3] = spring_stiffness
    if spring_rest is not None:
        p[P_SPRING_Q0:P_SPRING_Q0 + 3] = spring_rest
    p[P_ULIM:P_ULIM + 4] = drv.torque_limit
    return p


@njit(cache=True, error_model="numpy")
def wrap_angle(a):
    """Wrap to [-pi, pi)."""
    return a - TWO_PI * math.floor((a + math.pi) / TWO_PI)


@njit(cache=True, error_model="numpy")
def leg_table(p, q, table):
    """Closed-form inverse kinematics of every leg at pose q (3,); fills table (4, L_SIZE).

    Returns the number of unreachable legs (their rows hold the nearest, clamped solution).
    """
    c, s = math.cos(q[2]), math.sin(q[2])
    bad = 0
    for i in range(4):
        px, py = p[P_PX + i], p[P_PY + i]
        rbx, rby = c * px - s * py, s * px + c * py
        bx, by = q[0] + rbx, q[1] + rby
        dx, dy = bx - p[P_BX + i], by - p[P_BY + i]
        a, b = p[P_A + i], p[P_B + i]
        d2 = dx * dx + dy * dy
        dist = math.sqrt(d2)
        ok = 1.0
        if dist < 1e-12:
            cosg = 1.0
            ok = 0.0
        else:
            cosg = (a * a + d2 - b * b) / (2.0 * a * dist)
        if not (-1.0 <= cosg <= 1.0):   # also catches NaN
            ok = 0.0
            cosg = min(1.0, max(-1.0, cosg)) if cosg == cosg else 1.0
        raw = math.atan2(dy, dx) + p[P_ELBOW + i] * math.acos(cosg)
        ref = p[P_REF + i]
        arm = ref + wrap_angle(raw - ref)
        ca, sa = math.cos(arm), math.sin(arm)
        cx, cy = p[P_BX + i] + a * ca, p[P_BY + i] + a * sa
        nx, ny = bx - cx, by - cy
        tx, ty = -a * sa, a * ca
        table[i, L_ARM] = arm
        table[i, L_DRIVE] = arm + p[P_OFF + i]
        table[i, L_BX], table[i, L_BY] = bx, by
        table[i, L_CX], table[i, L_CY] = cx, cy
        table[i, L_NX], table[i, L_NY] = nx, ny
        table[i, L_TX], table[i, L_TY] = tx, ty
        table[i, L_RBX], table[i, L_RBY] = rbx, rby
        table[i, L_DEN] = nx * tx + ny * ty
        table[i, L_COSG] = cosg
        table[i, L_PASSIVE] = arm + wrap_angle(math.atan2(ny, nx) - arm)
        table[i, L_OK] = ok
        if ok == 0.0:
            bad += 1
    return bad


@njit(cache=True, error_model="numpy")
def singular_or_drives(table, limit, drives):
    """Whether a leg of the table is at a singularity (|cos gamma| >= limit); if not, its
    drive angles into ``drives``."""
    for i in range(table.shape[0]):
        if abs(table[i, L_COSG]) >= limit:
            return True
    for i in range(table.shape[0]):
        drives[i] = table[i, L_DRIVE]
    return False


@njit(cache=True, error_model="numpy")
def jacobian_from_table(table, jac):
    """J (4, 3) with phi_dot = J q_dot, from a leg table."""
    for i in range(4):
        den = table[i, L_DEN]
        nx, ny = table[i, L_NX], table[i, L_NY]
        # n . dB/dpsi with dB/dpsi = (-Rb_y, Rb_x)
        npsi = -nx * table[i, L_RBY] + ny * table[i, L_RBX]
        jac[i, 0] = nx / den
        jac[i, 1] = ny / den
        jac[i, 2] = npsi / den


@njit(cache=True, error_model="numpy")
def jdot_qdot_from_table(p, table, jac, qd, phid, jdqd):
    """Drive rates phid = J qd and the velocity-product term jdqd = J_dot qd, both (4,)."""
    for i in range(4):
        ph = jac[i, 0] * qd[0] + jac[i, 1] * qd[1] + jac[i, 2] * qd[2]
        phid[i] = ph
        a = p[P_A + i]
        arm = table[i, L_ARM]
        ex, ey = math.cos(arm), math.sin(arm)
        rbx, rby = table[i, L_RBX], table[i, L_RBY]
        nx, ny = table[i, L_NX], table[i, L_NY]
        # relative velocity of the inner arm's ends: B_dot - C_dot
        rvx = qd[0] - rby * qd[2] - table[i, L_TX] * ph
        rvy = qd[1] + rbx * qd[2] - table[i, L_TY] * ph
        w2 = qd[2] * qd[2]
        num = nx * (a * ex * ph * ph - rbx * w2) + ny * (a * ey * ph * ph - rby * w2) + rvx * rvx + rvy * rvy
        jdqd[i] = num / table[i, L_DEN]


@njit(cache=True, error_model="numpy")
def jacobian_dot_from_table(p, table, jac, qd, jdot):
    """J_dot (4, 3), the time derivative of J along the velocity qd."""
    for i in range(4):
        ph = jac[i, 0] * qd[0] + jac[i, 1] * qd[1] + jac[i, 2] * qd[2]
        a = p[P_A + i]
        arm = table[i, L_ARM]
        ex, ey = math.cos(arm), math.sin(arm)
        nx, ny = table[i, L_NX], table[i, L_NY]
        tx, ty = table[i, L_TX], table[i, L_TY]
        rbx, rby = table[i, L_RBX], table[i, L_RBY]
        den = table[i, L_DEN]
        ndx = qd[0] - rby * qd[2] - tx * ph          # n_dot = B_dot - C_dot
        ndy = qd[1] + rbx * qd[2] - ty * ph
        tdx, tdy = -a * ex * ph, -a * ey * ph        # t_dot
        den_dot = ndx * tx + ndy * ty + nx * tdx + ny * tdy
        # row of J times den is (n_x, n_y, n . dB/dpsi); d/dt of dB/dpsi is -Rb psi_dot
        npsi_dot = -ndx * rby + ndy * rbx + (-nx * rbx - ny * rby) * qd[2]
        jdot[i, 0] = (ndx - jac[i, 0] * den_dot) / den
        jdot[i, 1] = (ndy - jac[i, 1] * den_dot) / den
        jdot[i, 2] = (npsi_dot - jac[i, 2] * den_dot) / den


@njit(cache=True, error_model="numpy")
def dynamics_terms(p, q, qd, table, jac, phid, jdqd, mass, bias, gen_force):
    """Mass matrix M (3,3), velocity term c (3,) and gravity-plus-spring force g (3,).

    M q_ddot + c = g + J^T (u - friction). Fills table, jac, phid and jdqd on the way.
    Returns the number of unreachable legs at q.
    """
    bad = leg_table(p, q, table)
    jacobian_from_table(table, jac)
    jdot_qdot_from_table(p, table, jac, qd, phid, jdqd)
    for r in range(3):
        bias[r] = 0.0
        gen_force[r] = 0.0
        for k in range(3):
            mass[r, k] = 0.0
    gx, gy = p[P_GRAV], p[P_GRAV + 1]
    w2 = qd[2] * qd[2]
    for i in range(4):
        a = p[P_A + i]
        iout = p[P_IOUT + i]
        mi6 = p[P_MIN + i] / 6.0
        arm = table[i, L_ARM]
        ex, ey = math.cos(arm), math.sin(arm)
        tx, ty = table[i, L_TX], table[i, L_TY]
        rbx, rby = table[i, L_RBX], table[i, L_RBY]
        ph = phid[i]
        # elbow and platform-point accelerations with q_ddot = 0 (rows of R_dot q_dot)
        acx = tx * jdqd[i] - a * ex * ph * ph
        acy = ty * jdqd[i] - a * ey * ph * ph
        abx, aby = -rbx * w2, -rby * w2
        # drive arm about its pivot, gravity at its midpoint
        q_arm = p[P_MOUT + i] * 0.5 * (-a * ey * gx + a * ex * gy)
        for r in range(3):
            jr = jac[i, r]
            bias[r] += iout * jr * jdqd[i]
            gen_force[r] += jr * q_arm
            for k in range(3):
                mass[r, k] += iout * jr * jac[i, k]
        # inner arm: Jc = t J (2x3), Jb = P = [[1, 0, -rby], [0, 1, rbx]]
        for r in range(3):
            jcx_r, jcy_r = tx * jac[i, r], ty * jac[i, r]
            if r == 0:
                jbx_r, jby_r = 1.0, 0.0
            elif r == 1:
                jbx_r, jby_r = 0.0, 1.0
            else:
                jbx_r, jby_r = -rby, rbx
            bias[r] += mi6 * (jcx_r * (2.0 * acx + abx) + jcy_r * (2.0 * acy + aby)
                              + jbx_r * (acx + 2.0 * abx) + jby_r * (acy + 2.0 * aby))
            gen_force[r] += 3.0 * mi6 * (jcx_r * gx + jcy_r * gy + jbx_r * gx + jby_r * gy)
            for k in range(3):
                jcx_k, jcy_k = tx * jac[i, k], ty * jac[i, k]
                if k == 0:
                    jbx_k, jby_k = 1.0, 0.0
                elif k == 1:
                    jbx_k, jby_k = 0.0, 1.0
                else:
                    jbx_k, jby_k = -rby, rbx
                mass[r, k] += mi6 * (2.0 * (jcx_r * jcx_k + jcy_r * jcy_k)
                                     + jcx_r * jbx_k + jcy_r * jby_k
                                     + jbx_r * jcx_k + jby_r * jcy_k
                                     + 2.0 * (jbx_r * jbx_k + jby_r * jby_k))
    mass[0, 0] += p[P_MP]
    mass[1, 1] += p[P_MP]
    mass[2, 2] += p[P_IP]
    gen_force[0] += p[P_MP] * gx
    gen_force[1] += p[P_MP] * gy
    for r in range(3):
        gen_force[r] -= p[P_SPRING_K + r] * (q[r] - p[P_SPRING_Q0 + r])
    return bad


@njit(cache=True, error_model="numpy")
def friction_torque(p, i, rate):
    """Viscous plus tanh-smoothed Coulomb friction of drive i at arm rate [N m]."""
    return p[P_VISC + i] * rate + p[P_COUL + i] * math.tanh(rate / p[P_WIDTH])


@njit(cache=True, error_model="numpy")
def solve3_spd(m, rhs, out):
    """Solve the symmetric positive definite 3x3 system m out = rhs by Cholesky."""
    l00 = math.sqrt(m[0, 0])
    l10 = m[1, 0] / l00
    l20 = m[2, 0] / l00
    l11 = math.sqrt(m[1, 1] - l10 * l10)
    l21 = (m[2, 1] - l20 * l10) / l11
    l22 = math.sqrt(m[2, 2] - l20 * l20 - l21 * l21)
    y0 = rhs[0] / l00
    y1 = (rhs[1] - l10 * y0) / l11
    y2 = (rhs[2] - l20 * y0 - l21 * y1) / l22
    out[2] = y2 / l22
    out[1] = (y1 - l21 * out[2]) / l11
    out[0] = (y0 - l10 * out[1] - l20 * out[2]) / l00


@njit(cache=True, error_model="numpy")
def forward_dynamics_into(p, q, qd, u, qdd, work_rates):
    """q_ddot (3,) for applied drive torques u (4,); work_rates = (u.phid, friction.phid).

    Returns the number of unreachable legs (non-zero means the result is meaningless).
    """
    table = np.empty((4, L_SIZE))
    jac = np.empty((4, 3))
    phid = np.empty(4)
    jdqd = np.empty(4)
    mass = np.empty((3, 3))
    bias = np.empty(3)
    gen = np.empty(3)
    bad = dynamics_terms(p, q, qd, table, jac, phid, jdqd, mass, bias, gen)
    power_u = 0.0
    power_f = 0.0
    rhs = np.empty(3)
    for r in range(3):
        rhs[r] = gen[r] - bias[r]
    for i in range(4):
        f = friction_torque(p, i, phid[i])
        power_u += u[i] * phid[i]
        power_f += f * phid[i]
        for r in range(3):
            rhs[r] += jac[i, r] * (u[i] - f)
    solve3_spd(mass, rhs, qdd)
    work_rates[0] = power_u
    work_rates[1] = power_f
    return bad


@njit(cache=True, error_model="numpy")
def _derivative(p, y, u, dy):
    qdd = np.empty(3)
    wr = np.empty(2)
    bad = forward_dynamics_into(p, y[0:3], y[3:6], u, qdd, wr)
    for r in range(3):
        dy[r] = y[3 + r]
        dy[3 + r] = qdd[r]
    dy[6] = wr[0]
    dy[7] = wr[1]
    return bad


@njit(cache=True, error_model="numpy")
def integrate_rk4(p, y, u, dt, substeps):
    """Advance y = (q, q_dot, work of u, friction loss), shape (8,), by dt with RK4 substeps.

    u (4,) is held constant over dt (zero-order hold, as a drive applies a command).
    Returns the number of unreachable-leg evaluations met (0 in a healthy run).
    """
    h = dt / substeps
    k1 = np.empty(8)
    k2 = np.empty(8)
    k3 = np.empty(8)
    k4 = np.empty(8)
    tmp = np.empty(8)
    bad = 0
    for _ in range(substeps):
        bad += _derivative(p, y, u, k1)
        for j in range(8):
            tmp[j] = y[j] + 0.5 * h * k1[j]
        bad += _derivative(p, tmp, u, k2)
        for j in range(8):
            tmp[j] = y[j] + 0.5 * h * k2[j]
        bad += _derivative(p, tmp, u, k3)
        for j in range(8):
            tmp[j] = y[j] + h * k3[j]
        bad += _derivative(p, tmp, u, k4)
        for j in range(8):
            y[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return bad


@njit(cache=True, error_model="numpy")
def inverse_dynamics_batch(p, q, qd, qdd, with_friction, in_use, out_u):
    """Minimum-norm drive torques for N samples: q, qd, qdd (N, 3) -> out_u (N, 4).

    u = J (J^T J)^-1 (M q_ddot + c - g) [+ friction(phid)] over the drives in use (``in_use``
    (4,): 1.0 or 0.0). A drive out of use is commanded zero: the others carry the force and
    its friction, J_r^T (u_r - f_r) = F + J_i f_i (with three drives the one solution).
    Returns the count of samples with an unreachable leg (their torques are NaN).
    """
    n = q.shape[0]
    table = np.empty((4, L_SIZE))
    jac = np.empty((4, 3))
    phid = np.empty(4)
    jdqd = np.empty(4)
    mass = np.empty((3, 3))
    bias = np.empty(3)
    gen = np.empty(3)
    force = np.empty(3)
    jtj = np.empty((3, 3))
    sol = np.empty(3)
    bad_count = 0
    for k in range(n):
        bad = dynamics_terms(p, q[k], qd[k], table, jac, phid, jdqd, mass, bias, gen)
        if bad > 0:
            bad_count += 1
            for i in range(4):
                out_u[k, i] = np.nan
            continue
        for r in range(3):
            acc = bias[r] - gen[r]
            for c in range(3):
                acc += mass[r, c] * qdd[k, c]
            if with_friction:
                for i in range(4):
                    if in_use[i] == 0.0:
                        acc += jac[i, r] * friction_torque(p, i, phid[i])
            force[r] = acc
            for c in range(3):
                s = 0.0
                for i in range(4):
                    s += in_use[i] * jac[i, r] * jac[i, c]
                jtj[r, c] = s
        solve3_spd(jtj, force, sol)
        for i in range(4):
            if in_use[i] == 0.0:
                out_u[k, i] = 0.0
                continue
            ui = jac[i, 0] * sol[0] + jac[i, 1] * sol[1] + jac[i, 2] * sol[2]
            if with_friction:
                ui += friction_torque(p, i, phid[i])
            out_u[k, i] = ui
    return bad_count


@njit(cache=True, error_model="numpy")
def forward_kinematics_lm(p, drive, guess, max_iter, tol, pose, resid):
    """Pose from the 4 drive (encoder) angles by Levenberg-Marquardt on all 4 leg equations.

    Residual of leg i: |B_i(q) - C_i(phi_i)| - b_i [m], the inner arm's length error; with
    consistent readings all four vanish, otherwise their norm measures the inconsistency.
    Returns the number of iterations used, negative if not converged.
    """
    cx = np.empty(4)
    cy = np.empty(4)
    for i in range(4):
        arm = drive[i] - p[P_OFF + i]
        cx[i] = p[P_BX + i] + p[P_A + i] * math.cos(arm)
        cy[i] = p[P_BY + i] + p[P_A + i] * math.sin(arm)
    q = np.empty(3)
    for r in range(3):
        q[r] = guess[r]
    jr = np.empty((4, 3))
    r_new = np.empty(4)
    mu = 1e-6
    cost = _fk_residual(p, q, cx, cy, resid, jr)
    for it in range(max_iter):
        # normal equations of the 4x3 problem: tiny and well scaled, solved in closed form
        a = np.empty((3, 3))
        g = np.empty(3)
        for r in range(3):
            s = 0.0
            for i in range(4):
                s += jr[i, r] * resid[i]
            g[r] = -s
            for c in range(3):
                s = 0.0
                for i in range(4):
                    s += jr[i, r] * jr[i, c]
                a[r, c] = s
        dq = np.empty(3)
        for _ in range(30):
            am = a.copy()
            for r in range(3):
                am[r, r] += mu * (a[r, r] + 1e-12)
            solve3_spd(am, g, dq)
            trial = np.empty(3)
            for r in range(3):
                trial[r] = q[r] + dq[r]
            jtmp = np.empty((4, 3))
            cost_new = _fk_residual(p, trial, cx, cy, r_new, jtmp)
            if cost_new <= cost:
                for r in range(3):
                    q[r] = trial[r]
                for i in range(4):
                    resid[i] = r_new[i]
                    for c in range(3):
                        jr[i, c] = jtmp[i, c]
                cost = cost_new
                mu = max(mu * 0.1, 1e-12)
                break
            mu *= 10.0
        step = math.sqrt(dq[0] * dq[0] + dq[1] * dq[1] + (0.1 * dq[2]) ** 2)
        if step < tol:
            for r in range(3):
                pose[r] = q[r]
            return it + 1
    for r in range(3):
        pose[r] = q[r]
    return -max_iter


@njit(cache=True, error_model="numpy")
def _fk_residual(p, q, cx, cy, resid, jr):
    c, s = math.cos(q[2]), math.sin(q[2])
    cost = 0.0
    for i in range(4):
        px, py = p[P_PX + i], p[P_PY + i]
        rbx, rby = c * px - s * py, s * px + c * py
        dx = q[0] + rbx - cx[i]
        dy = q[1] + rby - cy[i]
        dist = math.sqrt(dx * dx + dy * dy)
        resid[i] = dist - p[P_B + i]
        ux, uy = dx / dist, dy / dist
        jr[i, 0] = ux
        jr[i, 1] = uy
        jr[i, 2] = -ux * rby + uy * rbx
        cost += resid[i] * resid[i]
    return cost
