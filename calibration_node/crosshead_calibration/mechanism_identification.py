"""Identification from measured poses for any mechanism, through the ``Mechanism`` interface.

With an external measurement y_k of the pose of sample k (a tracker; in simulation
``ground_truth/pose``), every leg's loop closure is one equation about the geometry vector
p, whatever the mechanism:

    r_k(p) = leg_residuals(model(p), phi_k, y_k)   (n,) [m],

zero for the true geometry with exact readings and pose. The readings and the pose are
measured with noise (sigma_e per drive, sigma_q per task coordinate), which reaches the
residual through A_k = d r / d phi and B_k = d r / d q; its covariance is

    C_k = sigma_e^2 A_k A_k^T + B_k diag(sigma_q^2) B_k^T    (n, n).

Whitening with W_k (W_k^T W_k = C_k^-1) gives n equations per sample of unit variance,
e_k = W_k r_k, with Jacobian W_k d r_k / d p: the form of the Crosshead's reduced system,
so ``estimator.MechanismEstimator`` solves them with the same Gauss-Newton, truncation,
robust loss and held-out check. To first order this is the errors-in-variables model that
eliminating a pose fitted jointly to the readings and the measurement gives; no forward
kinematics is needed, so it also holds for a mechanism without redundancy.

Derivatives are forward differences of ``leg_residuals``. The geometry vector is per drive
(field-major), and for the suite's mechanisms leg i depends only on drive i's column of
each field and on reading i; perturbing one field on every drive at once then gives every
leg's derivative in one evaluation (1 + F + 1 + m evaluations per sample instead of
1 + P + n + m, F fields, P = F n parameters). That structure is checked once on the
nominal model; a mechanism whose legs share a parameter or reading gets the full
differences.

Identifiability (what the estimator must hold fixed): the tracker fixes the frame, so the
gauge of self-calibration (frame placement, scale) is gone; what remains is the
mechanism's own. For the Delta 3-PRS, whose platform only translates, a column and its
platform joint enter only as column - platform in x and in y: one of each pair is
unobservable, and its datum (every column position) fixes exactly those; bar lengths,
encoder offsets and the six differences (12 parameters) are identified.
:func:`gauge_directions` finds such directions numerically for any mechanism.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import Mechanism

#: Forward-difference step of parameters, readings and pose [m or rad]: truncation (step x
#: curvature, ~1/bar length) and rounding (1e-16 x 0.3 m / step) are both near 1e-7 of
#: derivatives of order one.
STEP = 1e-7
#: Cross-leg derivatives below this fraction of the largest count as structural zeros.
_SEPARATE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Linearisation:
    """Whitening and whitened Jacobian of the leg residuals of N samples at one geometry.

    Attributes:
        weight: W_k (N, n, n) with W_k^T W_k = C_k^-1 [1/m].
        jacobian: W_k d r_k / d p (N, n, P) [1 / parameter unit].
        ok: (N,) the residuals and derivatives could be evaluated (zeros where not).
    """

    weight: np.ndarray
    jacobian: np.ndarray
    ok: np.ndarray


class LegIdentification:
    """Leg residuals, their derivatives and noise weights of one mechanism's robot (see the
    module docstring).

    Args:
        mechanism: the robot's mechanism.
        nominal: the robot model whose geometry vector is varied (everything else is kept).
        encoder_sigma: std of a drive reading [rad or m].
        pose_sigma: std of the measured pose, (m,) in the task units.
        step: forward-difference step [parameter, reading and pose units].

    Attributes:
        separate_legs: leg i depends on drive i's parameters and reading only.
    """

    def __init__(self, mechanism: Mechanism, nominal: Any, *, encoder_sigma: float, pose_sigma,
                 step: float = STEP) -> None:
        self.mechanism = mechanism
        self.nominal = nominal
        self.num_drives = mechanism.num_drives
        self.num_task = mechanism.num_task
        self.num_parameters = mechanism.num_parameters
        self.encoder_sigma = float(encoder_sigma)
        self.pose_sigma = np.asarray(pose_sigma, dtype=float)
        if self.pose_sigma.shape != (self.num_task,):
            raise ValueError(f"pose_sigma must have {self.num_task} entries, got {self.pose_sigma.shape}")
        self.step = float(step)
        self.separate_legs = self._legs_are_separate()
        n, fields = self.num_drives, len(mechanism.geometry_fields)
        # parameters perturbed together: one field on every drive, or one parameter at a time
        self._groups = ([np.arange(n) + k * n for k in range(fields)] if self.separate_legs
                        else [np.array([j]) for j in range(self.num_parameters)])

    # -- residuals -------------------------------------------------------------------------
    def model(self, parameters) -> Any:
        """The robot with geometry vector ``parameters`` (GeometryError for an invalid one)."""
        return self.mechanism.with_geometry_vector(self.nominal, np.asarray(parameters, dtype=float))

    def residuals(self, parameters, readings, poses) -> tuple[np.ndarray, np.ndarray]:
        """Leg residuals (N, n) [m] of readings (N, n) at poses (N, m), and which samples
        could be evaluated (N,) (their residuals are 0 where not)."""
        try:
            model = self.model(parameters)
        except (CrossheadError, ValueError):
            return np.zeros((len(readings), self.num_drives)), np.zeros(len(readings), dtype=bool)
        return self._evaluate(model, readings, poses)

    def _evaluate(self, model: Any, readings, poses) -> tuple[np.ndarray, np.ndarray]:
        phi = np.asarray(readings, dtype=float)
        q = np.asarray(poses, dtype=float)
        r = np.zeros((len(phi), self.num_drives))
        ok = np.ones(len(phi), dtype=bool)
        leg_residuals = self.mechanism.leg_residuals
        for k in range(len(phi)):
            try:
                r[k] = leg_residuals(model, phi[k], q[k])
            except (CrossheadError, ValueError, ArithmeticError):
                ok[k] = False       # e.g. a measured pose the model cannot assemble
        ok &= np.all(np.isfinite(r), axis=1)
        r[~ok] = 0.0
        return r, ok

    # -- derivatives ---------------------------------------------------------------------------
    def derivatives(self, parameters, readings, poses, *, central: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """d r / d p (N, n, P), d r / d phi (N, n, n), d r / d q (N, n, m) and ok (N,), by
        forward differences at ``parameters`` (``central``: central differences, twice the
        evaluations, exact for quadratic residuals: what :func:`gauge_directions` uses, so
        that a column and its platform joint cancel to rounding)."""
        p = np.asarray(parameters, dtype=float)
        phi = np.asarray(readings, dtype=float)
        q = np.asarray(poses, dtype=float)
        count, n, m, h = len(phi), self.num_drives, self.num_task, self.step
        d_p = np.zeros((count, n, self.num_parameters))
        d_phi = np.zeros((count, n, n))
        d_q = np.zeros((count, n, m))
        try:
            base = self.model(p)
        except (CrossheadError, ValueError):
            return d_p, d_phi, d_q, np.zeros(count, dtype=bool)
        r0, ok = self._evaluate(base, phi, q)
        legs = np.arange(n)

        def difference(model, readings_, poses_, back=None) -> np.ndarray:
            r, good = self._evaluate(model, readings_, poses_)
            ok[:] &= good
            if back is None:
                return (r - r0) / h
            r_back, good = self._evaluate(*back)
            ok[:] &= good
            return (r - r_back) / (2.0 * h)

        def shifted(dphi, dq):
            return (phi + dphi, q + dq, (base, phi - dphi, q - dq) if central else None)

        for group in self._groups:
            dp = np.zeros(self.num_parameters)
            dp[group] = h
            try:
                moved = self.model(p + dp)
                back = (self.model(p - dp), phi, q) if central else None
            except (CrossheadError, ValueError):
                return d_p, d_phi, d_q, np.zeros(count, dtype=bool)
            d = difference(moved, phi, q, back)
            if self.separate_legs:
                d_p[:, legs, group] = d          # leg i's derivative by its own drive's entry
            else:
                d_p[:, :, group[0]] = d
        if self.separate_legs:
            d_phi[:, legs, legs] = difference(base, *shifted(np.full(n, h), 0.0))
        else:
            for j in range(n):
                d_phi[:, :, j] = difference(base, *shifted(h * np.eye(n)[j], 0.0))
        for j in range(m):
            d_q[:, :, j] = difference(base, *shifted(0.0, h * np.eye(m)[j]))
        return d_p, d_phi, d_q, ok

    def linearise(self, parameters, readings, poses) -> Linearisation:
        """Whitening and whitened Jacobian at ``parameters`` (see the module docstring)."""
        d_p, d_phi, d_q, ok = self.derivatives(parameters, readings, poses)
        cov = (self.encoder_sigma ** 2 * np.einsum("kij,klj->kil", d_phi, d_phi)
               + np.einsum("kij,j,klj->kil", d_q, self.pose_sigma ** 2, d_q))
        cov = np.where(np.all(np.isfinite(cov), axis=(1, 2))[:, None, None], cov, 0.0)
        lam, vec = np.linalg.eigh(cov)
        # a residual its noise cannot move is no equation about the geometry (it would get
        # an infinite weight): such samples are left out
        good = ok & (lam[:, 0] > 1e-12 * np.maximum(lam[:, -1], 1e-300))
        lam = np.where(good[:, None], lam, 1.0)
        weight = np.transpose(vec, (0, 2, 1)) / np.sqrt(lam)[:, :, None]     # diag(lam^-1/2) V^T
        weight[~good] = 0.0
        jacobian = np.einsum("kij,kjp->kip", weight, d_p)
        return Linearisation(weight, jacobian, good)

    def _legs_are_separate(self) -> bool:
        """Whether leg i depends only on drive i's geometry entries and reading (differences
        on the nominal model at its home pose)."""
        mech, model = self.mechanism, self.nominal
        n, h = self.num_drives, self.step
        pose = mech.home_pose(model)
        phi = mech.inverse_kinematics(model, pose)
        p = mech.geometry_vector(model)
        r0 = mech.leg_residuals(model, phi, pose)
        by_parameter = np.empty((n, self.num_parameters))
        for j in range(self.num_parameters):
            dp = np.zeros(self.num_parameters)
            dp[j] = h
            by_parameter[:, j] = (mech.leg_residuals(self.model(p + dp), phi, pose) - r0) / h
        by_reading = np.empty((n, n))
        for j in range(n):
            by_reading[:, j] = (mech.leg_residuals(model, phi + h * np.eye(n)[j], pose) - r0) / h
        own_parameter = np.zeros_like(by_parameter, dtype=bool)
        for k in range(len(mech.geometry_fields)):
            own_parameter[np.arange(n), k * n + np.arange(n)] = True
        own_reading = np.eye(n, dtype=bool)
        largest = max(float(np.max(np.abs(by_parameter))), float(np.max(np.abs(by_reading))), 1e-300)
        cross = max(float(np.max(np.abs(by_parameter[~own_parameter]), initial=0.0)),
                    float(np.max(np.abs(by_reading[~own_reading]), initial=0.0)))
        return cross <= _SEPARATE_TOLERANCE * largest


def parameter_names(mechanism: Mechanism) -> list[str]:
    """Names of the geometry vector's entries, e.g. ``bar_length[2]`` (drives counted from 1)."""
    return [f"{f}[{i + 1}]" for f in mechanism.geometry_fields for i in range(mechanism.num_drives)]


def gauge_directions(identification: LegIdentification, parameters, readings, poses, *,
                     tolerance: float = 1e-8) -> np.ndarray:
    """Unit directions of the geometry vector that no leg residual at these poses sees,
    (P, g): the unidentifiable combinations with the pose measured (the Delta's column and
    platform joint moved together, 6 of them).

    Args:
        tolerance: a singular value of the stacked d r / d p below this fraction of the
            largest counts as zero.
    """
    d_p, _, _, ok = identification.derivatives(parameters, readings, poses, central=True)
    stacked = d_p[ok].reshape(-1, identification.num_parameters)
    _, sv, vt = np.linalg.svd(stacked, full_matrices=True)
    sv = np.concatenate([sv, np.zeros(identification.num_parameters - len(sv))])
    return vt[sv <= tolerance * sv[0]].T


__all__ = ["STEP", "LegIdentification", "Linearisation", "gauge_directions", "parameter_names"]
