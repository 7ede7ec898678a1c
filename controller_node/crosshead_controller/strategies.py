"""The classical and model-based control strategies (paper 001 §3, paper 002).

Every strategy follows the same step (``StrategyBase.step``):

1. ``_command``: the law's desired efforts u_des (n,) from the state and the reference;
   centralized laws compute a platform force F and distribute it with the redundancy
   resolution of ``crosshead_model.redundancy_resolution`` (setting ``redundancy``); on a
   robot with as many drives as degrees of freedom (the Delta 3-PRS) the resolution is the
   identity, u = J^-T F, and the setting has no effect.
2. The bumpless-transfer offset is added (see below) and the command is saturated at the
   drive limit: decentralized laws clip per drive; the projected PID scales the whole vector
   (clipping would put torque into the null space, i.e. make the drives fight); centralized
   laws first use the null space to bring every drive within the limit and only then scale.
3. ``_update``: error states advance, with back-calculation anti-windup (the integrators are
   pulled toward the applied command with time constant ``tt``), so no hidden windup
   survives a saturation.
4. The ``StrategyResult``: the torques, the saturated drives, the redundancy resolution that
   chose them, and the law's own counts and figures (``_diagnostics``).

Bumpless switching: ``reset(inp, last_command)`` initialises the integrators so that the
next command equals ``last_command`` as far as an integrator can hold it; the rest becomes an
offset that decays with time constant ``bumpless_time``. The same reset re-initialises the
error states after a geometry swap.

A failed drive (``set_failed_drives``, from the controller's fault monitor) is commanded zero
and the platform force is distributed over the others: with one drive left beyond the
degrees of freedom there is no null space any more, so the Crosshead's three remaining
drives have the one solution of J_r^T u_r = F + J^T f (the failed drive's friction still
acts); with more the minimum-norm one. The configured resolution (antibacklash, preload,
min_peak) has nothing left to choose and is dropped, and saturation scales the command.

Sign convention: errors are measured minus reference, e = x - x_ref.
"""
from __future__ import annotations

import numpy as np

from crosshead_model.mechanism import DynamicsTerms, mechanism_of
from crosshead_model.redundancy import projector
from crosshead_model.redundancy_resolution import Resolution, Resolver, min_peak_coordinate, oriented_null_direction

from .strategy import ControlInput, GainSpec, StrategyResult, StrategySettings

#: What the saturation step did: nothing, moved the torques along the null space (the same
#: platform force, every drive within the limit), scaled the whole vector, clipped per drive.
NONE, SHIFTED, SCALED, CLIPPED = "", "shifted", "scaled", "clipped"


class StrategyBase:
    """Shared settings, saturation, anti-windup plumbing, bumpless transfer and the result.

    Args:
        model: the controller's robot model.
        settings: validated settings (``crosshead_controller.settings``): trusted as they are.

    Every result carries the figure ``internal_torque_Nm``: n . u, the torques' content along
    the null space of J^T (n oriented toward ``antibacklash_sign``), the torque the drives
    spend against each other; and counts of what the saturation step did
    (``shifted_steps``, ``scaled_steps`` or ``clipped_steps``, as the law saturates).
    """

    name = ""
    GAINS: dict[str, GainSpec] = {}
    #: centralized laws distribute a platform force; decentralized ones work per drive.
    centralized = True
    #: what the saturation step of this law can do (the counts it reports)
    SATURATION = (SHIFTED, SCALED)

    def __init__(self, model, settings: StrategySettings):
        self.model = model
        self.mechanism = mech = mechanism_of(model)
        #: drives beyond the task's degrees of freedom: 0 makes the resolution the identity
        self.redundant = mech.redundancy > 0
        self._data = mech.create_data(model)
        self.period = settings.period
        self.limit = np.array(settings.torque_limit, dtype=float)
        self.redundancy = settings.redundancy
        self.sign = np.array(settings.antibacklash_sign, dtype=float)
        self.min_magnitude = settings.antibacklash_min
        self.preload = settings.preload
        self.bumpless_time = settings.bumpless_time
        self.gains = dict(settings.gains)
        self._resolver = (Resolver(self.redundancy, limit=self.limit, sign=self.sign,
                                   min_magnitude=self.min_magnitude, preload=self.preload)
                          if self.redundant else None)
        self._decay = float(np.exp(-self.period / self.bumpless_time)) if self.bumpless_time > 0 else 0.0
        self._n = mech.num_drives
        self._offset = np.zeros(self._n)
        self._resolution: Resolution | None = None
        #: (n,) bool of drives commanded zero, None while every drive works
        self.failed_drives: np.ndarray | None = None
        self._init_states()

    # -- hooks for subclasses -------------------------------------------------------------------
    def _init_states(self) -> None:
        """Zero the error states."""

    def _command(self, inp: ControlInput) -> np.ndarray:
        """Desired efforts (n,) before saturation; must not change the error states."""
        raise NotImplementedError

    def _update(self, inp: ControlInput, desired: np.ndarray, applied: np.ndarray) -> None:
        """Advance the error states, with anti-windup from desired - applied."""

    def _absorb(self, inp: ControlInput, last_command: np.ndarray) -> None:
        """Set the integrators so that ``_command`` comes as close to last_command as it can."""

    def _diagnostics(self, desired: np.ndarray, applied: np.ndarray) -> tuple[dict[str, int], dict[str, float]]:
        """The law's own counts and figures of this step (after ``_update``)."""
        return {}, {}

    # -- protocol -------------------------------------------------------------------------------
    def reset(self, inp: ControlInput, last_command: np.ndarray) -> None:
        """Re-initialise the error states so that the next command continues from last_command."""
        last = np.asarray(last_command, dtype=float).reshape(self._n)
        self._init_states()
        self._absorb(inp, last)
        self._offset = np.zeros(self._n)
        self._offset = last - self._command(inp)

    def set_failed_drives(self, failed: np.ndarray | None) -> None:
        """Command the drives of ``failed`` (n,) bool zero from the next step on and
        distribute the platform force over the others (None or none set: all work again)."""
        mask = None if failed is None else np.asarray(failed, dtype=bool).reshape(self._n)
        self.failed_drives = mask if mask is not None and mask.any() else None
        if self.failed_drives is not None:
            self._offset[self.failed_drives] = 0.0

    def step(self, inp: ControlInput) -> StrategyResult:
        """Efforts (n,) for this step, within the drive limits, and what came with them."""
        desired = self._command(inp) + self._offset
        if self.failed_drives is not None:
            # decentralized laws set every drive on its own: the failed one gets nothing
            desired = np.where(self.failed_drives, 0.0, desired)
        applied, saturated, how = self._saturate(inp, desired)
        self._update(inp, desired, applied)
        self._offset *= self._decay
        return self._result(inp, desired, applied, saturated, how)

    # -- shared pieces --------------------------------------------------------------------------
    def _saturate(self, inp: ControlInput, desired: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """(applied torques, saturated drives, what was done: one of NONE, SHIFTED, SCALED, CLIPPED)."""
        over = np.abs(desired) > self.limit
        if not over.any():
            return desired, over, NONE
        # only on saturation: the rest of this method may allocate
        if self.centralized and self.redundant and self.failed_drives is None:
            # first use the redundancy: the same platform force with a smaller peak
            n = oriented_null_direction(inp.jacobian, self.sign)
            t = min_peak_coordinate(desired / self.limit, n / self.limit)
            shifted = desired + t * n
            if (np.abs(shifted) <= self.limit).all():
                return shifted, np.zeros(self._n, dtype=bool), SHIFTED
            desired = shifted
        scale = float(np.min(self.limit / np.maximum(np.abs(desired), 1e-300)))
        if self.centralized or getattr(self, "scale_on_saturation", False):
            return desired * min(scale, 1.0), over, SCALED
        return np.clip(desired, -self.limit, self.limit), over, CLIPPED

    def _resolution_used(self, how: str) -> tuple[str, bool, str]:
        """(resolution name, fell back, message) of this step (centralized laws)."""
        if not self.redundant:
            return "identity", False, ""
        if self.failed_drives is not None:
            # the remaining drives' one solution: the configured criterion had no say
            return "identity", self.redundancy != "min_norm", ""
        res = self._resolution
        infeasible = res is not None and not res.feasible
        message = res.message if infeasible else ""
        if how in (SHIFTED, SCALED):
            return "min_peak", self.redundancy != "min_peak" or infeasible, message
        return self.redundancy, infeasible, message

    def _result(self, inp: ControlInput, desired: np.ndarray, applied: np.ndarray, saturated: np.ndarray,
                how: str) -> StrategyResult:
        if self.centralized:
            resolution, fell_back, message = self._resolution_used(how)
        else:
            resolution, fell_back, message = ("min_norm" if getattr(self, "scale_on_saturation", False)
                                              else "none"), False, ""
        counts, figures = self._diagnostics(desired, applied)
        for kind in self.SATURATION:
            counts[f"{kind}_steps"] = int(how == kind)
        if self.redundant and self.failed_drives is not None:
            figures["internal_torque_Nm"] = 0.0     # the null space went with the failed drive
        elif self.redundant:
            res = self._resolution
            n = res.direction if (self.centralized and res is not None) else oriented_null_direction(
                inp.jacobian, self.sign)
            figures["internal_torque_Nm"] = float(n @ applied)
        else:
            figures["internal_torque_Nm"] = 0.0     # no null space: the drives cannot fight
        return StrategyResult(applied, saturated, resolution, fell_back, message, counts, figures)

    def _distribute(self, inp: ControlInput, force: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
        if self.failed_drives is not None:
            return remaining_drives_torques(inp.jacobian, force, offset, self.failed_drives)
        if self._resolver is None:
            # as many drives as degrees of freedom: J^T u = F has the one solution
            u = np.linalg.solve(inp.jacobian.T, force)
            return u if offset is None else u + offset
        res = self._resolver(inp.jacobian, force, offset)
        self._resolution = res
        return res.torques

    def _terms(self, inp: ControlInput) -> DynamicsTerms:
        """M, c, g, J at the estimated state, in this strategy's buffers (valid until the next call)."""
        d = self._data
        if not self.mechanism.dynamics_into(self.model, d, inp.pose, inp.velocity):
            self.mechanism.raise_unreachable(self.model, inp.pose)
        return DynamicsTerms(d.mass, d.bias, d.gravity, d.jacobian, d.drive_rates, d.jdot_qdot)

    def _friction(self, inp: ControlInput) -> np.ndarray:
        return self.mechanism.friction(self.model, inp.drive_rates)


def remaining_drives_torques(jac: np.ndarray, force: np.ndarray, offset: np.ndarray | None,
                             failed: np.ndarray) -> np.ndarray:
    """Torques (n,) [N m] that make the platform force F (m,) with the ``failed`` drives at zero.

    The failed drives deliver nothing, their friction still acts: the others solve
    J_r^T u_r = F + J^T offset (offset: each drive's own torque, e.g. friction, or None);
    exactly when m drives remain, by minimum norm when more do.

    Raises:
        numpy.linalg.LinAlgError: fewer than m drives remain, or their J_r is singular.
    """
    u = np.zeros(jac.shape[0])
    good = ~failed
    rows = jac[good]
    rhs = force if offset is None else force + jac.T @ offset
    if rows.shape[0] == rows.shape[1]:
        u[good] = np.linalg.solve(rows.T, rhs)
    else:
        u[good] = rows @ np.linalg.solve(rows.T @ rows, rhs)
    return u


# -- decentralized ---------------------------------------------------------------------------------
_PID_JOINT_GAINS = {
    "kp": GainSpec(400.0, "drive position gain [N m/rad]", 0.0, 1e6),
    "ki": GainSpec(4000.0, "drive integral gain [N m/(rad s)]", 0.0, 1e8),
    "kd": GainSpec(10.0, "drive rate gain [N m s/rad]", 0.0, 1e4),
    "tt": GainSpec(0.02, "anti-windup tracking time constant [s]", 1e-4, 10.0),
}


class PidJointStrategy(StrategyBase):
    """Four independent drive PIDs on IK set-points (the naive decentralized scheme).

    u = -(kp e + kd e_dot) - z, z_dot = ki e - (u_applied - u)/tt, e = phi - phi_ref.

    Kept to show the fighting of paper 001 §3.1: with a model whose geometry differs from the
    robot's, the four set-points are inconsistent, the unreachable part of e never vanishes
    and the integrators wind the internal torque up until the drives saturate.
    """

    name = "pid_joint"
    GAINS = _PID_JOINT_GAINS
    centralized = False
    SATURATION = (CLIPPED,)

    def _init_states(self) -> None:
        self._z = np.zeros(self._n)

    def _errors(self, inp: ControlInput) -> tuple[np.ndarray, np.ndarray]:
        return inp.drive_angles - inp.ref_drive_angles, inp.drive_rates - inp.ref_drive_rates

    def _pd(self, inp: ControlInput) -> np.ndarray:
        e, ed = self._errors(inp)
        return -(self.gains["kp"] * e + self.gains["kd"] * ed)

    def _command(self, inp: ControlInput) -> np.ndarray:
        return self._pd(inp) - self._z

    def _update(self, inp, desired, applied) -> None:
        e, _ = self._errors(inp)
        self._z += self.period * (self.gains["ki"] * e - (applied - desired) / self.gains["tt"])

    def _absorb(self, inp, last_command) -> None:
        if self.gains["ki"] > 0:
            self._z = self._pd(inp) - last_command

    def _diagnostics(self, desired, applied):
        """``antiwindup_steps``: back-calculation acted (applied != desired);
        ``integrator_peak_Nm``: max_i |z_i|."""
        return ({"antiwindup_steps": int(not np.array_equal(applied, desired))},
                {"integrator_peak_Nm": float(np.max(np.abs(self._z)))})


class PidJointProjectedStrategy(PidJointStrategy):
    """The drive PIDs with the null-space transformation of paper 001 §3.2.

    n = J (J^T J)^-1 J^T n_d (eq. 6) keeps only the part of the PIDs' torques that makes a
    platform force. The same projection is applied to the integrator state every step, so
    the unreachable part of the drive errors is never integrated (no hidden windup; the
    laboratory version of Fig. 7 projected the integral part only). On saturation the whole
    vector is scaled, which keeps it free of internal torque.
    """

    name = "pid_joint_projected"
    scale_on_saturation = True
    SATURATION = (SCALED,)

    def _projector(self, inp: ControlInput) -> np.ndarray:
        return projector(inp.jacobian)

    def _command(self, inp: ControlInput) -> np.ndarray:
        u = self._projector(inp) @ (self._pd(inp) - self._z)
        if self.failed_drives is not None:
            # the platform force of the projected torques, from the drives that still work
            u = remaining_drives_torques(inp.jacobian, inp.jacobian.T @ u, None, self.failed_drives)
        return u

    def _update(self, inp, desired, applied) -> None:
        super()._update(inp, desired, applied)
        self._z = self._projector(inp) @ self._z

    def _absorb(self, inp, last_command) -> None:
        if self.gains["ki"] > 0:
            self._z = self._projector(inp) @ (self._pd(inp) - last_command)


# -- centralized -----------------------------------------------------------------------------------
class PidCartesianStrategy(StrategyBase):
    """PID in platform space giving a force F, distributed to the drives (paper 001 Fig. 9).

    F = -(kp e + kd e_dot) - z, z_dot = ki e - J^T (u_applied - u)/tt, e = x - x_ref; then
    u from the redundancy resolution (min_norm: u = J (J^T J)^-1 F, eq. 7). Model-free.
    """

    name = "pid_cartesian"
    GAINS = {
        "kp": GainSpec((1.2e4, 1.2e4, 100.0), "platform position gain (3,) [N/m, N/m, N m/rad]", 0.0, 1e8),
        "ki": GainSpec((1.0e5, 1.0e5, 800.0), "platform integral gain (3,) [N/(m s), N/(m s), N m/(rad s)]",
                       0.0, 1e10),
        "kd": GainSpec((300.0, 300.0, 2.5), "platform rate gain (3,) [N s/m, N s/m, N m s/rad]", 0.0, 1e6),
        "tt": GainSpec(0.02, "anti-windup tracking time constant [s]", 1e-4, 10.0),
    }

    def _init_states(self) -> None:
        self._z = np.zeros(3)

    def _pd(self, inp: ControlInput) -> np.ndarray:
        e, ed = inp.pose - inp.ref_pose, inp.velocity - inp.ref_velocity
        return -(self.gains["kp"] * e + self.gains["kd"] * ed)

    def _command(self, inp: ControlInput) -> np.ndarray:
        return self._distribute(inp, self._pd(inp) - self._z, None)

    def _update(self, inp, desired, applied) -> None:
        e = inp.pose - inp.ref_pose
        self._z += self.period * (self.gains["ki"] * e - inp.jacobian.T @ (applied - desired) / self.gains["tt"])

    def _absorb(self, inp, last_command) -> None:
        if np.any(self.gains["ki"] > 0):
            self._z = self._pd(inp) - inp.jacobian.T @ last_command

    def _diagnostics(self, desired, applied):
        """``antiwindup_steps``: back-calculation acted; the integrator's force
        ``integrator_force_N`` (|z_x, z_y|) and moment ``integrator_moment_Nm`` (|z_psi|)."""
        z = self._z
        return ({"antiwindup_steps": int(not np.array_equal(applied, desired))},
                {"integrator_force_N": float(np.hypot(z[0], z[1])), "integrator_moment_Nm": float(abs(z[2]))})


class _AccelerationLaw(StrategyBase):
    """Base of the laws that command a platform acceleration q and invert the model:
    F = M q + c - g (minimum-norm inverse dynamics, paper 001 eqs. 8-9), u from the
    redundancy resolution with the model's friction added on each drive."""

    def _acceleration(self, inp: ControlInput, terms) -> np.ndarray:
        raise NotImplementedError

    def _command(self, inp: ControlInput) -> np.ndarray:
        terms = self._terms(inp)
        self._last_terms = terms
        q = self._acceleration(inp, terms)
        force = terms.mass @ q + terms.bias - terms.gravity
        return self._distribute(inp, force, self._friction(inp))


class PdComputedTorqueStrategy(_AccelerationLaw):
    """Paper 002's PD with model compensation (eqs. 8-14), and its redundant form.

    Paper 002 controls a non-redundant Delta 3-PRS: three drives, three DOF, so its
    drive-space law v = phi_ddot_ref - K_D e_dot - K_P e goes straight through the
    inverse dynamics: q = J^-1 (v - J_dot q_dot), and with an exact model every drive error
    obeys e'' + k_D e' + k_P e = 0. On the Crosshead four drives move three DOF, so the
    drive-space command v (4,) is mapped to a platform acceleration by least squares,
    q = J^+ (v - J_dot q_dot) (this also drops the unreachable, inconsistent part of the drive
    errors that would otherwise make the drives fight), and the torques come from the
    minimum-norm inverse dynamics and the redundancy resolution. e = phi - phi_ref.
    """

    name = "pd_computed_torque"
    GAINS = {
        "kp": GainSpec(3600.0, "drive-space position gain (omega^2) [1/s^2]", 0.0, 1e7),
        "kd": GainSpec(120.0, "drive-space rate gain (2 zeta omega) [1/s]", 0.0, 1e4),
    }

    def _acceleration(self, inp, terms) -> np.ndarray:
        e = inp.drive_angles - inp.ref_drive_angles
        ed = inp.drive_rates - inp.ref_drive_rates
        ref_acc = inp.ref_drive_accelerations
        if ref_acc is None:
            ref_acc = inp.jacobian @ inp.ref_acceleration
        v = ref_acc - self.gains["kd"] * ed - self.gains["kp"] * e
        j = inp.jacobian
        wanted = v - terms.jdot_qdot
        q = np.linalg.solve(j.T @ j, j.T @ wanted)
        self._inconsistency = float(np.linalg.norm(wanted - j @ q))
        return q

    def _diagnostics(self, desired, applied):
        """``inconsistency_rad_s2``: the part of the drive-space command v no platform
        acceleration makes, |v - J_dot q_dot - J q| (the least-squares residual, dropped)."""
        return {}, {"inconsistency_rad_s2": self._inconsistency}


class IdcStrategy(_AccelerationLaw):
    """Centralized inverse dynamics control (paper 001 eqs. 8-10).

    q = x_ddot_ref - kp e - kd e_dot - z, e = x - x_ref (the closed loop is e_ddot + kd e_dot
    + kp e = 0 for an exact model), optional integral z_dot = ki e with back-calculation.
    """

    name = "idc"
    GAINS = {
        "kp": GainSpec((3600.0, 3600.0, 3600.0), "position gain (omega^2) per axis (3,) [1/s^2]", 0.0, 1e7),
        "kd": GainSpec((120.0, 120.0, 120.0), "rate gain (2 zeta omega) per axis (3,) [1/s]", 0.0, 1e4),
        "ki": GainSpec((0.0, 0.0, 0.0), "integral gain per axis (3,) [1/s^3] (0: none, as in the paper)",
                       0.0, 1e9),
        "tt": GainSpec(0.02, "anti-windup tracking time constant [s]", 1e-4, 10.0),
    }

    def _init_states(self) -> None:
        self._z = np.zeros(3)
        self._integrating = bool((self.gains["ki"] > 0).any())

    def _acceleration(self, inp, terms) -> np.ndarray:
        e, ed = inp.pose - inp.ref_pose, inp.velocity - inp.ref_velocity
        return inp.ref_acceleration - self.gains["kp"] * e - self.gains["kd"] * ed - self._z

    def _update(self, inp, desired, applied) -> None:
        ki = self.gains["ki"]
        if not self._integrating:
            return
        dq = np.linalg.solve(self._last_terms.mass, inp.jacobian.T @ (applied - desired))
        e = inp.pose - inp.ref_pose
        self._z += self.period * (ki * e - np.where(ki > 0, dq, 0.0) / self.gains["tt"])

    def _diagnostics(self, desired, applied):
        """With an integral gain: ``antiwindup_steps`` (back-calculation acted) and the
        integrator ``integrator_xy_m_s2`` (|z_x, z_y|), ``integrator_psi_rad_s2`` (|z_psi|)."""
        if not self._integrating:
            return {}, {}
        z = self._z
        return ({"antiwindup_steps": int(not np.array_equal(applied, desired))},
                {"integrator_xy_m_s2": float(np.hypot(z[0], z[1])), "integrator_psi_rad_s2": float(abs(z[2]))})


class SmcStrategy(_AccelerationLaw):
    """Sliding mode control with a boundary layer, in platform space.

    s = e_dot + lambda e; q = x_ddot_ref - lambda e_dot - eta sat(s / phi), e = x - x_ref;
    then the model inversion. Inside the layer |s| < phi the switching term is the linear
    feedback (eta / phi) s, so the law is smooth there (no chattering); outside it pushes back
    with the full reaching acceleration eta.
    """

    name = "smc"
    GAINS = {
        "lambda": GainSpec((40.0, 40.0, 40.0), "sliding surface slope (3,) [1/s]", 0.0, 1e4),
        "eta": GainSpec((2.0, 2.0, 20.0), "reaching acceleration (3,) [m/s^2, m/s^2, rad/s^2]", 0.0, 1e6),
        "boundary": GainSpec((0.022, 0.022, 0.22), "boundary layer width (3,) [m/s, m/s, rad/s]", 1e-9, 1e3),
    }

    def _acceleration(self, inp, terms) -> np.ndarray:
        e, ed = inp.pose - inp.ref_pose, inp.velocity - inp.ref_velocity
        lam = self.gains["lambda"]
        s = ed + lam * e
        self._sliding = s / self.gains["boundary"]
        return inp.ref_acceleration - lam * ed - self.gains["eta"] * np.clip(self._sliding, -1.0, 1.0)

    def _diagnostics(self, desired, applied):
        """``sliding_norm``: |s / boundary| (each entry below 1 inside the boundary layer);
        ``reaching_steps``: some axis outside the layer (the full reaching acceleration acts)."""
        return ({"reaching_steps": int(np.any(np.abs(self._sliding) > 1.0))},
                {"sliding_norm": float(np.linalg.norm(self._sliding))})
