"""Accumulating geometry estimator: pose elimination, truncated SVD, robust loss, convergence.

Choice of formulation (issue 7): the poses are *eliminated*, not estimated jointly.

Each sample k is four encoder readings phi_k; its pose q_k is unknown. For the current
parameters p the pose is the least-squares forward kinematics q_k(p) (a 3-unknown
Gauss-Newton, warm-started from the sample's previous pose, batched over samples). What is
left of the residual rho_k = (phi_k - phi(q_k, p)) / sigma after that is its component
e_k = n_k^T rho_k along the left null vector n_k of the kinematic Jacobian J_k (4x3): the
one redundant equation per sample. Its derivative by p is n_k^T d rho / d p (variable
projection in Kaufman's form; the neglected term is second order in the residual, which is
a few encoder counts). Gauss-Newton on the reduced problem needs only the 28x28 normal
equations sum_k w_k J_k^T J_k, built in one vectorised pass, so the cost per sample and
iteration is O(1) and no sparse 3N+28 system is ever formed. Joint estimation would reach
the same optimum, but would carry 3N pose unknowns through every iteration for nothing.
The raw readings (4 doubles per sample) are kept so every re-linearisation uses every
sample; beyond ``max_samples`` the oldest are folded into an accumulated linear
information term (H0, c0) linearised at the estimate of that moment, so memory stays
bounded and no sample's information is dropped.

External-measurement mode: a sample may also carry a measured pose (a laser tracker; in
simulation the ground truth plus noise). Its three rows (q_meas - q) / sigma_pose are
stacked under the encoder rows; the pose is eliminated the same way (projection onto the
4-dimensional left null space of the 7x3 pose Jacobian), giving four equations per sample.

Identifiability: drive angles cannot see 7 gauge freedoms (frame rigid motion, platform
frame, scale). They are fixed by the datum of DESIGN §4 (``geometry.DATUM``: the datum
quantities are held at nominal, as measured), which leaves 21 free parameters. In scaled
units (lengths in m, encoder offsets as arc lengths offset x outer arm length) the
eigen-decomposition of the normal matrix gives the singular values s_i of the
identification Jacobian (whitened by the noise); direction i has posterior std
sigma_hat / s_i. A direction is *identified* when that std is below
``truncation_ratio`` x ``prior_sigma`` (the data know it better than the manufacturing
tolerance does); the rest are held at nominal (truncated SVD) and keep the prior std in the
reported covariance, so weak excitation never becomes a confident estimate. Reported:
rank, condition number s_max / s_min of the free spectrum, the observability index
O1 = (s_1 ... s_m)^(1/m) / sqrt(n_equations) (Borm and Menq) and the minimum singular
value O3 = s_min.

Encoder eccentricity terms (``eccentricity_terms``): the 8 terms of
``identification`` (a once-per-revolution reading error per encoder, s sin(theta) +
c cos(theta)) are estimated with the 28, all of them free: no gauge freedom reaches them
(a frame rotation turns each pair by its angle, a second-order change the datum fixes
along with the rest). Their prior std is ``eccentricity_sigma`` [rad]; in the scaled units
a term counts as an arc at the arm tip like an offset, times prior_sigma /
eccentricity_sigma, so that its prior, like every other parameter's, is prior_sigma there
(the defaults make that factor 1: 1 mrad x 0.3 m = 3e-4 m = prior_sigma).
Truncation, covariance and std then cover the 36 (29 free).

Robust loss: Huber on each sample's reduced residual, scale from the median absolute
residual (re-estimated every iteration, so the large structured residuals of a wrong
starting model are not mistaken for outliers), and hard rejection beyond
``reject_threshold`` scales (a glitching encoder); rejected samples are counted.

Other mechanisms: :class:`MechanismEstimator` runs the same solver (truncated SVD, robust
loss, folding, held-out check) on the equations of ``mechanism_identification``: the
whitened leg residuals at the measured pose, from the ``Mechanism`` interface alone. It
needs the measured pose (external mode) and holds the mechanism's datum.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crosshead_model.errors import ForwardKinematicsError
from crosshead_model.geometry import NUM_DRIVES, Geometry, datum_indices
from crosshead_model.kinematics import forward_kinematics
from crosshead_model.mechanism import mechanism_of

from .identification import (
    ECCENTRICITY_INDICES,
    NUM_ECCENTRICITY,
    NUM_PARAMETERS,
    NUM_PARAMETERS_ECCENTRIC,
    ReducedSystem,
    parameter_scale,
    reduced_system,
)
from .mechanism_identification import LegIdentification, Linearisation

#: Move of the estimate [m, scaled units] beyond which MechanismEstimator recomputes the
#: derivatives and weights of its samples. They change with the geometry relative to the
#: robot's size (20 um on bars of 0.25 m: 1e-4 of themselves), which only slows the
#: Gauss-Newton steps by that factor: the residuals are evaluated afresh at every iteration,
#: so the optimum is unchanged. Successive solves move by a few um: no recomputation.
RELINEARISE = 2e-5


class CalibrationError(ValueError):
    """Invalid estimator settings or input (the message names the field)."""


@dataclass(frozen=True)
class EstimatorSettings:
    """Settings of the estimator.

    Attributes:
        encoder_sigma: std of one encoder reading [rad]; None: one count / sqrt(12), the
            quantization noise.
        prior_sigma: manufacturing tolerance of every parameter [m] (offsets as arc
            lengths); truncated directions keep this std.
        truncation_ratio: a direction is identified when its posterior std is below this
            times prior_sigma.
        huber_threshold: Huber corner in robust scales.
        reject_threshold: samples beyond this many robust scales get zero weight (outliers).
        max_iterations: Gauss-Newton iterations per solve.
        step_tolerance: stop when every identified direction moves less than this fraction
            of its std.
        holdout_every: every n-th sample goes to the held-out set (0: none).
        max_samples: raw samples kept for re-linearisation; older ones are folded into the
            accumulated information term.
        pose_sigma: std of external pose measurements, one per task coordinate (the
            Crosshead's x, y, psi [m, m, rad]; the Delta's x, y, z [m]).
        eccentricity_sigma: prior std of an encoder eccentricity term [rad] (used only with
            the terms).
    """

    encoder_sigma: float | None = None
    prior_sigma: float = 3e-4
    truncation_ratio: float = 1.0
    huber_threshold: float = 2.5
    reject_threshold: float = 8.0
    max_iterations: int = 10
    step_tolerance: float = 0.01
    holdout_every: int = 5
    max_samples: int = 20000
    pose_sigma: tuple[float, ...] = (1e-5, 1e-5, 1e-4)
    eccentricity_sigma: float = 1e-3

    def validate(self) -> None:
        """Raise CalibrationError naming the first bad field."""
        checks = [
            ("prior_sigma", self.prior_sigma, self.prior_sigma > 0),
            ("truncation_ratio", self.truncation_ratio, self.truncation_ratio > 0),
            ("huber_threshold", self.huber_threshold, self.huber_threshold > 0),
            ("reject_threshold", self.reject_threshold, self.reject_threshold > self.huber_threshold),
            ("max_iterations", self.max_iterations, self.max_iterations >= 1),
            ("step_tolerance", self.step_tolerance, self.step_tolerance > 0),
            ("holdout_every", self.holdout_every, self.holdout_every == 0 or self.holdout_every >= 2),
            ("max_samples", self.max_samples, self.max_samples >= 100),
            ("eccentricity_sigma", self.eccentricity_sigma, self.eccentricity_sigma > 0),
        ]
        if self.encoder_sigma is not None:
            checks.append(("encoder_sigma", self.encoder_sigma, self.encoder_sigma > 0))
        for name, value, ok in checks:
            if not (np.all(np.isfinite(value)) and ok):
                raise CalibrationError(f"estimator setting {name} is invalid: got {value!r}")
        ps = np.asarray(self.pose_sigma, dtype=float)
        if ps.ndim != 1 or ps.size == 0 or not np.all(np.isfinite(ps)) or np.any(ps <= 0):
            raise CalibrationError(f"estimator setting pose_sigma must be positive numbers, one per task "
                                   f"coordinate, got {self.pose_sigma!r}")


@dataclass(frozen=True)
class CalibrationResult:
    """One solve of the estimator.

    Sizes are the Crosshead's (28 parameters, 21 free; with the eccentricity terms 36 and
    29); another mechanism's are its own (the Delta 3-PRS: 18 and 12).

    Attributes:
        parameters: the estimate, (28,) in DESIGN §3 order [m, rad]; with the eccentricity
            terms (36,), ``eccentricity_sin[1..4]``, ``eccentricity_cos[1..4]`` [rad] last.
        std: standard deviations, one per parameter (datum entries 0: held exact).
        covariance: (P, P).
        rank: identified directions (of ``free_count``).
        free_count: parameters not fixed by the datum (21).
        singular_values: whitened identification Jacobian, free spectrum (free_count,)
            descending [1/m].
        condition_number: s_max / s_min of the free spectrum (inf when rank deficient).
        observability: Borm-Menq O1 [1/m].
        min_singular_value: O3 [1/m].
        residual_scale: a posteriori std of the reduced residuals in units of their noise
            (about 1 when only quantization, and in external mode the pose noise, remains).
        fit_samples, holdout_samples: counts used.
        outliers: fit samples rejected by the robust loss or whose pose did not solve.
        iterations: Gauss-Newton iterations run.
        sufficient_excitation: every free direction identified.
        message: readable status.
    """

    parameters: np.ndarray
    std: np.ndarray
    covariance: np.ndarray
    rank: int
    free_count: int
    singular_values: np.ndarray
    condition_number: float
    observability: float
    min_singular_value: float
    residual_scale: float
    fit_samples: int
    holdout_samples: int
    outliers: int
    iterations: int
    sufficient_excitation: bool
    message: str

    def geometry(self, elbow) -> Geometry:
        """The Crosshead geometry of the estimate (its first 28 parameters)."""
        return Geometry.from_vector(self.parameters[:NUM_PARAMETERS], elbow=elbow)

    @property
    def eccentricity(self) -> np.ndarray:
        """The estimated eccentricity terms (8,) [rad] (s[1..4], c[1..4]); empty without them."""
        return self.parameters[NUM_PARAMETERS:NUM_PARAMETERS_ECCENTRIC]


@dataclass
class _Buffer:
    """Growable sample store (encoder angles, measured poses, pose guesses)."""

    angles: np.ndarray = field(default_factory=lambda: np.empty((0, NUM_DRIVES)))
    measured: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    guess: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))

    @classmethod
    def empty(cls, num_drives: int, pose_size: int) -> _Buffer:
        return cls(np.empty((0, num_drives)), np.empty((0, pose_size)), np.empty((0, pose_size)))

    def __len__(self) -> int:
        return len(self.angles)

    def append(self, angles, measured, guess) -> None:
        self.angles = np.concatenate([self.angles, angles])
        self.measured = np.concatenate([self.measured, measured])
        self.guess = np.concatenate([self.guess, guess])

    def pop_front(self, n: int) -> _Buffer:
        head = _Buffer(self.angles[:n], self.measured[:n], self.guess[:n])
        self.angles, self.measured, self.guess = self.angles[n:], self.measured[n:], self.guess[n:]
        return head


@dataclass
class _LinearisedBuffer(_Buffer):
    """A sample store that also keeps the whitening and whitened Jacobian of its first
    ``linearised`` samples, all taken at the geometry ``at`` (MechanismEstimator)."""

    at: np.ndarray | None = None
    weight: np.ndarray | None = None
    jacobian: np.ndarray | None = None
    ok: np.ndarray | None = None

    @property
    def linearised(self) -> int:
        return 0 if self.weight is None else len(self.weight)

    def set_linearisation(self, at: np.ndarray, lin: Linearisation) -> None:
        self.at = np.array(at, dtype=float)
        self.weight, self.jacobian, self.ok = lin.weight, lin.jacobian, lin.ok

    def extend_linearisation(self, lin: Linearisation) -> None:
        assert self.weight is not None and self.jacobian is not None and self.ok is not None
        self.weight = np.concatenate([self.weight, lin.weight])
        self.jacobian = np.concatenate([self.jacobian, lin.jacobian])
        self.ok = np.concatenate([self.ok, lin.ok])

    def pop_front(self, n: int) -> _LinearisedBuffer:
        head = _LinearisedBuffer(self.angles[:n], self.measured[:n], self.guess[:n])
        self.angles, self.measured, self.guess = self.angles[n:], self.measured[n:], self.guess[n:]
        if self.weight is not None and self.jacobian is not None and self.ok is not None:
            k = min(n, self.linearised)
            head.at = self.at
            head.weight, head.jacobian, head.ok = self.weight[:k], self.jacobian[:k], self.ok[:k]
            self.weight, self.jacobian, self.ok = self.weight[k:], self.jacobian[k:], self.ok[k:]
        return head


class CalibrationEstimator:
    """Collects samples and estimates the 28 geometry parameters of the Crosshead (see
    module docstring).

    Args:
        nominal: the geometry the robot was built to (start point, datum values, prior mean).
        encoder_resolution: one encoder count [rad].
        settings: EstimatorSettings.
        external: samples carry a measured pose (external-measurement mode).
        eccentricity_terms: estimate the 8 encoder eccentricity terms too (36 parameters).

    Attributes:
        num_drives, pose_size, num_parameters: the sizes of a sample and of the estimate.
        nominal_vector: the start model's parameters (num_parameters,), the datum values.
        datum, free: indices of the held and of the estimated parameters.
        scale: the length [m] one unit of each parameter stands for (offsets as arc lengths).
    """

    def __init__(self, nominal: Geometry, *, encoder_resolution: float,
                 settings: EstimatorSettings | None = None, external: bool = False,
                 eccentricity_terms: bool = False) -> None:
        self.nominal = nominal
        self.elbow = nominal.elbow
        self.eccentricity_terms = bool(eccentricity_terms)
        # Scaled units: offsets become arc lengths (x nominal outer arm length).
        vector, scale = nominal.to_vector(), parameter_scale(nominal)
        if self.eccentricity_terms:
            vector = np.concatenate([vector, np.zeros(NUM_ECCENTRICITY)])
            scale = parameter_scale(nominal, eccentricity=True)
        self._setup(vector, datum_indices(), scale, num_drives=NUM_DRIVES, pose_size=3,
                    encoder_resolution=encoder_resolution, settings=settings, external=external)
        if self.eccentricity_terms:
            # a term's prior eccentricity_sigma [rad] becomes prior_sigma in the scaled units
            self.scale[ECCENTRICITY_INDICES] *= self.settings.prior_sigma / self.settings.eccentricity_sigma
        self._last_pose: np.ndarray | None = None

    def _setup(self, nominal_vector: np.ndarray, datum: np.ndarray, scale: np.ndarray, *, num_drives: int,
               pose_size: int, encoder_resolution: float, settings: EstimatorSettings | None, external: bool,
               unit: str = "rad") -> None:
        """What every estimator holds: settings, sizes, datum, scale, sample buffers and the
        accumulated information (``unit``: the drives' position unit, for messages)."""
        self.settings = settings or EstimatorSettings()
        self.settings.validate()
        if len(self.settings.pose_sigma) != pose_size:
            raise CalibrationError(f"estimator setting pose_sigma must have {pose_size} entries (one per task "
                                   f"coordinate), got {self.settings.pose_sigma!r}")
        if not (np.isfinite(encoder_resolution) and encoder_resolution > 0):
            raise CalibrationError(f"encoder_resolution must be > 0 [{unit}], got {encoder_resolution!r}")
        self.external = bool(external)
        self.num_drives, self.pose_size = int(num_drives), int(pose_size)
        self.nominal_vector = np.array(nominal_vector, dtype=float)
        self.num_parameters = len(self.nominal_vector)
        self.encoder_resolution = float(encoder_resolution)
        self.encoder_sigma = (self.settings.encoder_sigma if self.settings.encoder_sigma is not None
                              else self.encoder_resolution / np.sqrt(12.0))
        self.datum = np.asarray(datum, dtype=int)
        self.free = np.setdiff1d(np.arange(self.num_parameters), self.datum)
        self.scale = np.asarray(scale, dtype=float)
        self.estimate = self.nominal_vector.copy()
        self._fit = self._new_buffer()
        self._holdout = self._new_buffer()
        self._counter = 0
        self.rejected_input = 0
        self._info_h = np.zeros((self.num_parameters, self.num_parameters))
        self._info_c = np.zeros(self.num_parameters)
        self._info_equations = 0
        self._info_chi2 = 0.0
        self._folded_samples = 0

    def _new_buffer(self) -> _Buffer:
        return _Buffer.empty(self.num_drives, self.pose_size)

    # -- samples -------------------------------------------------------------------------
    @property
    def fit_count(self) -> int:
        return len(self._fit) + self._folded_samples

    @property
    def holdout_count(self) -> int:
        return len(self._holdout)

    def add_samples(self, encoder_angles, measured_poses=None) -> int:
        """Add samples (n, 4) [rad] (and measured poses (n, 3) in external mode); another
        mechanism's are (n, num_drives) and (n, pose_size) in its units.

        Samples whose pose cannot be found under the current estimate (readings from no
        pose of the assembly mode, e.g. a gross glitch) are refused and counted in
        ``rejected_input``. Returns the number accepted.
        """
        nd, m = self.num_drives, self.pose_size
        phi = np.atleast_2d(np.asarray(encoder_angles, dtype=float))
        if phi.ndim != 2 or phi.shape[1] != nd:
            raise CalibrationError(f"encoder_angles must have shape (n, {nd}), got {phi.shape}")
        if self.external:
            if measured_poses is None:
                raise CalibrationError(f"external mode: measured_poses (n, {m}) are required")
            meas = np.atleast_2d(np.asarray(measured_poses, dtype=float))
            if meas.shape != (len(phi), m):
                raise CalibrationError(f"measured_poses must have shape ({len(phi)}, {m}), got {meas.shape}")
        else:
            meas = np.zeros((len(phi), m))
        keep, guesses = self._admit(phi, meas)
        if not keep:
            return 0
        keep_arr = np.array(keep)
        guess_arr = np.array(guesses)
        index = self._counter + np.arange(len(keep_arr))
        self._counter += len(keep_arr)
        every = self.settings.holdout_every
        to_holdout = (index % every == every - 1) if every else np.zeros(len(keep_arr), dtype=bool)
        self._holdout.append(phi[keep_arr][to_holdout], meas[keep_arr][to_holdout], guess_arr[to_holdout])
        self._fit.append(phi[keep_arr][~to_holdout], meas[keep_arr][~to_holdout], guess_arr[~to_holdout])
        if len(self._fit) > self.settings.max_samples:
            self._fold(len(self._fit) - self.settings.max_samples)
        return len(keep_arr)

    def _admit(self, phi: np.ndarray, meas: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        """The rows to keep and their starting poses: those whose pose solves under the
        current estimate (the others are counted in ``rejected_input``)."""
        # the start pose only (the solves take the eccentricity terms into account)
        geometry = Geometry.from_vector(self.estimate[:NUM_PARAMETERS], elbow=self.elbow)
        keep, guesses = [], []
        previous = self._last_pose
        for k in range(len(phi)):
            if not (np.all(np.isfinite(phi[k])) and np.all(np.isfinite(meas[k]))):
                self.rejected_input += 1
                continue
            try:
                # Samples come along a motion: the previous pose is a good warm start;
                # forward_kinematics falls back to a cold start when it is not.
                guess = meas[k] if self.external else previous
                fk = forward_kinematics(geometry, phi[k], guess)
            except (ForwardKinematicsError, ValueError):
                self.rejected_input += 1
                continue
            keep.append(k)
            guesses.append(fk.pose)
            previous = fk.pose
        self._last_pose = previous
        return keep, guesses

    def _system(self, parameters, buf: _Buffer) -> ReducedSystem:
        return reduced_system(parameters, self.elbow, buf.angles, buf.guess, encoder_sigma=self.encoder_sigma,
                              measured_poses=buf.measured if self.external else None,
                              pose_weight=1.0 / np.asarray(self.settings.pose_sigma) if self.external else None)

    def _fold(self, n: int) -> None:
        """Fold the n oldest fit samples into the accumulated information term."""
        head = self._fit.pop_front(n)
        rs = self._system(self.estimate, head)
        e, jac = rs.residual[rs.valid], rs.jacobian[rs.valid]
        w = self._weights(e, self._robust_scale(e))[0]
        h = np.einsum("n,nmp,nmq->pq", w, jac, jac)
        g = np.einsum("n,nmp,nm->p", w, jac, e)
        # Quadratic model of their cost: gradient(p) = h (p - p_lin) + g = h p + c.
        self._info_h += h
        self._info_c += g - h @ self.estimate
        # and its value in deviations d = p - nominal (no cancellation of large terms):
        # chi2(p) = chi2_lin + 2 g.(d - d_lin) + (d - d_lin)' h (d - d_lin)
        #         = d' H d + 2 (H nominal + c).d + [sum of chi2_lin - 2 g.d_lin + d_lin' h d_lin]
        d_lin = self.estimate - self.nominal_vector
        self._info_chi2 += float(np.sum(w * np.sum(e * e, axis=1))) - 2.0 * g @ d_lin + d_lin @ h @ d_lin
        self._info_equations += int(np.count_nonzero(w)) * e.shape[1]
        self._folded_samples += n

    def _folded_chi2(self, p: np.ndarray) -> float:
        """The folded samples' weighted chi^2 at ``p`` from their quadratic model."""
        if not self._folded_samples:
            return 0.0
        d = p - self.nominal_vector
        linear = self._info_h @ self.nominal_vector + self._info_c
        return max(float(d @ self._info_h @ d + 2.0 * linear @ d + self._info_chi2), 0.0)

    # -- robust loss ------------------------------------------------------------------------
    @staticmethod
    def _robust_scale(e: np.ndarray) -> float:
        if e.size == 0:
            return 1.0
        return max(1.4826 * float(np.median(np.abs(e))), 0.25)

    def _weights(self, e: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
        stat = np.sqrt(np.mean(e * e, axis=1)) / scale
        w = np.minimum(1.0, self.settings.huber_threshold / np.maximum(stat, 1e-300))
        outlier = stat > self.settings.reject_threshold
        w[outlier] = 0.0
        return w, outlier

    # -- solve ----------------------------------------------------------------------------------
    def solve(self, initial=None) -> CalibrationResult:
        """Re-estimate from all samples, warm-started at ``initial`` (default: last estimate)."""
        s = self.settings
        p = np.array(self.estimate if initial is None else initial, dtype=float)
        p[self.datum] = self.nominal_vector[self.datum]
        nominal = self.nominal_vector.copy()
        free, scale = self.free, self.scale[self.free]
        iterations = 0
        outliers = 0
        spectrum = (np.zeros(len(free)), np.eye(len(free)))
        keep = np.zeros(len(free), dtype=bool)
        sigma_hat = 1.0
        # Noise level that decides truncation while iterating: the encoder noise first (the
        # misfit of a wrong starting model is no noise), then, once converged, the a
        # posteriori scale if that is larger (unmodelled errors), and iterate again.
        noise_level = 1.0
        n_eq = 0
        n_valid = 0
        for iterations in range(1, 2 * s.max_iterations + 1):
            rs = self._system(p, self._fit)
            self._fit.guess = np.where(rs.valid[:, None], rs.poses, self._fit.guess)
            e, jac = rs.residual[rs.valid], rs.jacobian[rs.valid]
            n_valid = len(e)
            robust = self._robust_scale(e)
            w, rejected = self._weights(e, robust)
            outliers = int(np.count_nonzero(rejected)) + int(np.count_nonzero(~rs.valid))
            h = np.einsum("n,nmp,nmq->pq", w, jac, jac) + self._info_h
            g = np.einsum("n,nmp,nm->p", w, jac, e) + self._info_h @ p + self._info_c
            n_eq = int(np.count_nonzero(w)) * (e.shape[1] if e.ndim == 2 else 1) + self._info_equations
            # A posteriori std of a residual (Huber-weighted chi^2 per degree of freedom).
            dof = max(n_eq - len(free), 1)
            # the folded samples count with their equations in n_eq, so with their chi^2 too
            chi2 = float(np.sum(w * np.sum(e * e, axis=1))) + self._folded_chi2(p)
            sigma_hat = max(np.sqrt(chi2 / dof), 1e-6) if n_eq > len(free) else 1.0
            # Scaled unknowns z = p x scale (offsets as arc lengths): d/dz = d/dp / scale.
            hs = h[np.ix_(free, free)] / np.outer(scale, scale)
            gs = g[free] / scale
            lam, vec = np.linalg.eigh(hs)
            lam, vec = lam[::-1], vec[:, ::-1]
            sv = np.sqrt(np.maximum(lam, 0.0))
            spectrum = (sv, vec)
            direction_std = noise_level / np.maximum(sv, 1e-300)
            keep = direction_std < s.truncation_ratio * s.prior_sigma
            coeff = np.zeros(len(free))
            coeff[keep] = -(vec[:, keep].T @ gs) / lam[keep]
            step = vec @ coeff
            dev = (p[free] - nominal[free]) * scale + step
            # Truncated directions stay at nominal instead of fitting noise.
            dev -= vec[:, ~keep] @ (vec[:, ~keep].T @ dev)
            p[free] = nominal[free] + dev / scale
            moved = np.abs(coeff[keep]) / np.maximum(direction_std[keep], 1e-300)
            settled = moved.size == 0 or float(np.max(moved)) < s.step_tolerance
            if settled or iterations == s.max_iterations:
                if sigma_hat > 1.1 * noise_level and noise_level == 1.0:
                    noise_level = sigma_hat
                    continue
                if settled or iterations >= s.max_iterations:
                    break
        sv, vec = spectrum
        noise_level = max(noise_level, sigma_hat)
        keep = noise_level / np.maximum(sv, 1e-300) < s.truncation_ratio * s.prior_sigma
        # A direction the final noise level no longer identifies goes back to nominal too,
        # so the estimate and its covariance agree on what was fitted.
        dev = (p[free] - nominal[free]) * scale
        dev -= vec[:, ~keep] @ (vec[:, ~keep].T @ dev)
        p[free] = nominal[free] + dev / scale
        rank = int(np.count_nonzero(keep))
        lam = sv ** 2
        cov_s = np.zeros((len(free), len(free)))
        if rank:
            vk = vec[:, keep]
            cov_s += (vk / lam[keep]) @ vk.T * noise_level ** 2
        if rank < len(free):
            vt = vec[:, ~keep]
            cov_s += vt @ vt.T * s.prior_sigma ** 2
        cov = np.zeros((self.num_parameters, self.num_parameters))
        cov[np.ix_(free, free)] = cov_s / np.outer(scale, scale)
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        observability = (float(np.exp(np.mean(np.log(sv)))) / np.sqrt(max(n_eq, 1))
                         if np.all(sv > 0) else 0.0)
        sufficient = rank == len(free)
        if n_valid + self._folded_samples == 0:
            message = "no samples"
        elif sufficient:
            message = f"identified all {len(free)} free parameters"
        else:
            message = (f"insufficient excitation: {rank} of {len(free)} parameter directions identifiable "
                       f"from {self.fit_count} samples; the rest held at nominal")
        self.estimate = p.copy()
        return CalibrationResult(
            parameters=p, std=std, covariance=cov, rank=rank, free_count=len(free), singular_values=sv,
            condition_number=cond, observability=observability,
            min_singular_value=float(sv[-1]) if sv.size else 0.0, residual_scale=float(sigma_hat),
            fit_samples=self.fit_count, holdout_samples=self.holdout_count, outliers=outliers,
            iterations=iterations, sufficient_excitation=sufficient, message=message)

    # -- held-out check ---------------------------------------------------------------------------
    def holdout_error(self, *parameter_sets) -> list[float]:
        """RMS reduced residual [rad; the drives' unit for another mechanism] on the held-out
        samples for each parameter vector.

        The samples compared are the same for every vector: those that solve under all of
        them and are not outliers (beyond ``reject_threshold`` robust scales) under the
        first. NaN when there are none.
        """
        if len(self._holdout) == 0:
            return [float("nan")] * len(parameter_sets)
        systems = self._holdout_systems(parameter_sets)
        valid = np.logical_and.reduce([rs.valid for rs in systems])
        if not np.any(valid):
            return [float("nan")] * len(parameter_sets)
        first = systems[0].residual[valid]
        _, outlier = self._weights(first, self._robust_scale(first))
        use = np.flatnonzero(valid)[~outlier]
        out = []
        for rs in systems:
            e = rs.residual[use]
            out.append(float(np.sqrt(np.mean(e * e))) * self.encoder_sigma if e.size else float("nan"))
        return out

    def _holdout_systems(self, parameter_sets) -> list[ReducedSystem]:
        return [self._system(np.asarray(ps, dtype=float), self._holdout) for ps in parameter_sets]


class MechanismEstimator(CalibrationEstimator):
    """External-mode estimator of any mechanism's geometry vector, from the ``Mechanism``
    interface alone (``mechanism_identification``).

    A sample is the n drive readings and the measured pose (m,); its n equations are the
    whitened leg residuals at the measured pose. Solving, truncation, robust loss, folding,
    held-out check and the result are those of :class:`CalibrationEstimator`; the datum is
    the mechanism's (``Mechanism.datum_indices``: the Delta's column positions, the one of
    each column / platform-joint pair that a measured pose cannot tell apart).

    Derivatives and weights are kept per sample and recomputed only when the estimate has
    moved more than ``relinearise`` since (they change at second order; the residuals are
    evaluated afresh at every iteration), so an iteration costs one ``leg_residuals`` call
    per sample, a new sample about 1 + F + 1 + m.

    Args:
        model: the robot the suite starts with (start point, datum values, prior mean).
        settings: EstimatorSettings; ``pose_sigma`` has one entry per task coordinate.
        scale: the length [m] one unit of each parameter stands for (prior_sigma and the
            truncation are in m); default 1 for every parameter, right when every parameter
            is a length (the Delta's, its encoder offsets included).
        relinearise: see above [m, scaled units].
    """

    def __init__(self, model: Any, *, settings: EstimatorSettings | None = None, scale=None,
                 relinearise: float = RELINEARISE) -> None:
        mech = mechanism_of(model)
        self.mechanism = mech
        self.model = model
        vector = mech.geometry_vector(model)
        self._setup(vector, mech.datum_indices(), np.ones(len(vector)) if scale is None else scale,
                    num_drives=mech.num_drives, pose_size=mech.num_task,
                    encoder_resolution=mech.encoder_resolution(model), settings=settings, external=True,
                    unit=mech.drive_units[0])
        if self.scale.shape != vector.shape or not np.all(np.isfinite(self.scale) & (self.scale > 0)):
            raise CalibrationError(f"scale must be {len(vector)} positive numbers, got {scale!r}")
        self.relinearise = float(relinearise)
        self.identification = LegIdentification(mech, model, encoder_sigma=self.encoder_sigma,
                                                pose_sigma=self.settings.pose_sigma)

    def _new_buffer(self) -> _LinearisedBuffer:
        m = self.pose_size
        return _LinearisedBuffer(np.empty((0, self.num_drives)), np.empty((0, m)), np.empty((0, m)))

    def _admit(self, phi: np.ndarray, meas: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        """Finite samples whose residuals evaluate under the current estimate; the measured
        pose is the sample's pose."""
        finite = np.flatnonzero(np.all(np.isfinite(phi), axis=1) & np.all(np.isfinite(meas), axis=1))
        _, ok = self.identification.residuals(self.estimate, phi[finite], meas[finite])
        keep = finite[ok]
        self.rejected_input += len(phi) - len(keep)
        return [int(k) for k in keep], [meas[k] for k in keep]

    def _linearised(self, parameters: np.ndarray, buf: _LinearisedBuffer, *, refresh: bool = True) -> None:
        """Bring ``buf``'s derivatives up to date: all of them again at ``parameters`` when
        the estimate moved too far (and ``refresh``), else the new samples' at ``buf.at``."""
        moved = (buf.at is None or (refresh and float(np.max(np.abs(parameters - buf.at) * self.scale))
                                    > self.relinearise))
        if moved:
            buf.set_linearisation(parameters, self.identification.linearise(parameters, buf.angles, buf.measured))
        elif buf.linearised < len(buf):
            k = buf.linearised
            buf.extend_linearisation(self.identification.linearise(buf.at, buf.angles[k:], buf.measured[k:]))

    def _system(self, parameters, buf: _Buffer, *, refresh: bool = True) -> ReducedSystem:
        assert isinstance(buf, _LinearisedBuffer)
        p = np.asarray(parameters, dtype=float)
        self._linearised(p, buf, refresh=refresh)
        assert buf.weight is not None and buf.jacobian is not None and buf.ok is not None
        r, ok = self.identification.residuals(p, buf.angles, buf.measured)
        valid = ok & buf.ok
        residual = np.einsum("kij,kj->ki", buf.weight, r)
        residual[~valid] = 0.0
        return ReducedSystem(residual, buf.jacobian, valid, buf.measured)

    def _holdout_systems(self, parameter_sets) -> list[ReducedSystem]:
        # every vector is compared with the weights of the first (the estimate), so that the
        # comparison is fair and the held-out samples are not re-linearised back and forth
        systems = []
        for k, ps in enumerate(parameter_sets):
            systems.append(self._system(np.asarray(ps, dtype=float), self._holdout, refresh=k == 0))
        return systems


@dataclass
class ConvergenceMonitor:
    """Decides when successive estimates have settled.

    Converged when, for ``required`` consecutive solves, excitation is sufficient, at least
    ``min_samples`` fit samples are in, the parameters moved by less than
    ``change_threshold`` of their std (RMS over the free parameters) and the held-out error
    changed by less than ``holdout_tolerance`` (relative).
    """

    min_samples: int = 500
    change_threshold: float = 0.5
    holdout_tolerance: float = 0.05
    required: int = 2
    _previous: CalibrationResult | None = None
    _previous_holdout: float = float("nan")
    _streak: int = 0
    last_change: float = float("nan")

    def update(self, result: CalibrationResult, holdout: float) -> bool:
        ok = result.sufficient_excitation and result.fit_samples >= self.min_samples
        if self._previous is not None and ok:
            std = np.where(result.std > 0, result.std, np.inf)
            rel = (result.parameters - self._previous.parameters) / std
            rel = rel[result.std > 0]
            self.last_change = float(np.sqrt(np.mean(rel ** 2))) if rel.size else 0.0
            stable = (np.isfinite(holdout) and np.isfinite(self._previous_holdout)
                      and abs(holdout - self._previous_holdout) <= self.holdout_tolerance * self._previous_holdout)
            self._streak = self._streak + 1 if (self.last_change < self.change_threshold and stable) else 0
        else:
            self._streak = 0
        self._previous, self._previous_holdout = result, holdout
        return self._streak >= self.required
