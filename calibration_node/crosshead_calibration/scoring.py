"""Scoring a geometry estimate against the true plant (DESIGN §4 and §7).

Drive angles cannot see 7 gauge freedoms, so an estimate is compared with the truth after
aligning it over them: a similarity transform of the frame (translation t, rotation alpha,
scale e^sigma), a change of the platform frame (origin c, rotation beta) and the encoder
offset shift that the frame rotation implies (o' = o - alpha). With the estimate g and
transform theta = (t_x, t_y, alpha, sigma, c_x, c_y, beta):

    A' = e^sigma R(alpha) A + t,   a' = e^sigma a,   l' = e^sigma l,
    b' = e^sigma R(beta)^T (b - c),   o' = o - alpha,

which leaves every encoder reading of every motion unchanged (the poses transform along).
Errors are taken in metres with encoder offsets as arc lengths (offset x nominal outer
arm length). The aligned RMS divides the squared error by the 21 = 28 - 7 parameters the
alignment leaves free (the aligned error vector lives in a 21-dimensional space), so the
figure is per identifiable parameter. The absolute error (no alignment, over all 28) is
reported apart: it needs an external reference to be small.

An estimate with the encoder eccentricity terms (the 36-vector) is scored on its 28
geometry parameters the same way (N is a figure of the geometry the controller runs); its
8 terms are compared with the plant's (s, c) = e (cos ph, sin ph) apart
(:func:`eccentricity_report`, in urad). A frame rotation alpha turns each pair (s, c) by
-alpha (``gauge_transform`` of a 36-vector), a change of about alpha e, a fraction of a
urad for the gauge freedoms an estimate needs; the terms are compared as estimated, in the
datum's gauge, which is the plant's (its datum quantities are exact).

Other mechanisms (calibrated in external mode, ``estimator.MechanismEstimator``): the
tracker fixes the frame, so only the mechanism's own unobservable directions remain (found
numerically, ``mechanism_identification.gauge_directions``: for the Delta 3-PRS a column
moved with its platform joint). An estimate is moved along them onto the truth's datum,
and the parameter RMS is taken per identifiable parameter (the Delta's 12: column -
platform joint in x and y, bar lengths and encoder offsets, all in m). The FK error is the
position error of the platform frame [m] (``Mechanism.frame_pose``) on random poses of
the workspace, and the accuracy ratio the parameter RMS in encoder counts.

Plain numpy/scipy; no rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from crosshead_model.geometry import Geometry
from crosshead_model.kinematics import forward_kinematics, inverse_kinematics
from crosshead_model.mechanism import Mechanism, mechanism_of

from .identification import NUM_PARAMETERS, eccentricity_terms, parameter_scale
from .mechanism_identification import LegIdentification, gauge_directions
from .sampling import plant_readings

GAUGE_FREEDOMS = 7


def gauge_transform(parameters: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Apply the gauge transform theta (7,) to a 28-vector, or to a 36-vector with the
    eccentricity terms (see module docstring)."""
    p = np.asarray(parameters, dtype=float)
    tx, ty, alpha, sigma, cx, cy, beta = np.asarray(theta, dtype=float)
    k = np.exp(sigma)
    ca, sa, cb, sb = np.cos(alpha), np.sin(alpha), np.cos(beta), np.sin(beta)
    bx, by = p[0:4], p[4:8]
    px, py = p[16:20] - cx, p[20:24] - cy
    out = np.empty(len(p))
    out[0:4] = k * (ca * bx - sa * by) + tx
    out[4:8] = k * (sa * bx + ca * by) + ty
    out[8:16] = k * p[8:16]
    out[16:20] = k * (cb * px + sb * py)
    out[20:24] = k * (-sb * px + cb * py)
    out[24:28] = p[24:28] - alpha
    if len(p) > NUM_PARAMETERS:
        # s sin(theta) + c cos(theta) = s' sin(theta + alpha) + c' cos(theta + alpha)
        sin_terms, cos_terms = p[28:32], p[32:36]
        out[28:32] = ca * sin_terms + sa * cos_terms
        out[32:36] = -sa * sin_terms + ca * cos_terms
    return out


@dataclass(frozen=True)
class Alignment:
    """Result of aligning an estimate to the truth.

    Attributes:
        theta: the gauge transform (7,) applied to the estimate.
        error: aligned error in metres (offsets as arc lengths), (28,).
        rms: aligned RMS per identifiable parameter [m].
        absolute_rms: RMS over all 28 without alignment [m].
    """

    theta: np.ndarray
    error: np.ndarray
    rms: float
    absolute_rms: float


def align(estimate: np.ndarray, truth: np.ndarray, nominal: Geometry) -> Alignment:
    """Align ``estimate`` to ``truth`` over the 7 gauge freedoms, least squares in metres
    (their 28 geometry parameters: eccentricity terms after them are left out)."""
    w = parameter_scale(nominal)
    est = np.asarray(estimate, dtype=float)[:NUM_PARAMETERS]
    tru = np.asarray(truth, dtype=float)[:NUM_PARAMETERS]

    def resid(theta):
        return w * (gauge_transform(est, theta) - tru)

    sol = least_squares(resid, np.zeros(GAUGE_FREEDOMS), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    err = resid(sol.x)
    rms = float(np.sqrt(np.sum(err ** 2) / (NUM_PARAMETERS - GAUGE_FREEDOMS)))
    absolute = float(np.sqrt(np.mean((w * (est - tru)) ** 2)))
    return Alignment(sol.x, err, rms, absolute)


def accuracy_ratio(parameter_rms: float, encoder_resolution: float, outer_length: float) -> float:
    """N of the accuracy ratio 1:N (DESIGN §7): parameter RMS / (one count x outer arm)."""
    return float(parameter_rms / (encoder_resolution * outer_length))


@dataclass(frozen=True)
class PoseErrors:
    """Forward-kinematics error on test poses.

    Attributes:
        position: |FK_xy - true_xy| per pose, (N,) [m].
        angle: |FK_psi - true_psi| per pose, (N,) [rad].
    """

    position: np.ndarray
    angle: np.ndarray

    @property
    def position_rms(self) -> float:
        return float(np.sqrt(np.mean(self.position ** 2)))

    @property
    def position_max(self) -> float:
        return float(np.max(self.position))


def fk_pose_errors(model_geometry: Geometry, plant, poses: np.ndarray,
                   rng: np.random.Generator | None = None) -> PoseErrors:
    """FK error of ``model_geometry`` on the plant's encoder readings at true poses (N, 3).

    Args:
        plant: a crosshead_model.plant.PlantSpec (its ``model.geometry`` is the truth and
            ``encoder_readings`` the sensor, quantization and all).
    """
    truth = plant.model.geometry
    pos, ang = [], []
    for q in np.asarray(poses, dtype=float):
        phi = plant.encoder_readings(inverse_kinematics(truth, q).arm_angles, rng)
        fk = forward_kinematics(model_geometry, phi, q)
        pos.append(np.hypot(*(fk.pose[:2] - q[:2])))
        ang.append(abs(fk.pose[2] - q[2]))
    return PoseErrors(np.array(pos), np.array(ang))


def parameter_report(estimate: np.ndarray, truth: np.ndarray, nominal: Geometry,
                     encoder_resolution: float) -> dict:
    """Aligned and absolute RMS before (nominal) and after (estimate), and the ratio N.

    The geometry parameters only: the first 28 of a vector with eccentricity terms.

    Returns:
        dict with param_rms_um_before, param_rms_um_after, param_abs_rms_um_before,
        param_abs_rms_um_after, accuracy_ratio.
    """
    before = align(nominal.to_vector(), truth, nominal)
    after = align(estimate, truth, nominal)
    outer = float(np.mean(nominal.outer_length))
    return {
        "param_rms_um_before": before.rms * 1e6,
        "param_rms_um_after": after.rms * 1e6,
        "param_abs_rms_um_before": before.absolute_rms * 1e6,
        "param_abs_rms_um_after": after.absolute_rms * 1e6,
        "accuracy_ratio": accuracy_ratio(after.rms, encoder_resolution, outer),
    }


def plant_eccentricity_terms(plant) -> np.ndarray:
    """The plant's encoder eccentricity as the 8 terms of the estimate (s[1..4], c[1..4]) [rad]."""
    return eccentricity_terms(plant.eccentricity, plant.eccentricity_phase)


def eccentricity_report(estimate: np.ndarray, plant, std: np.ndarray | None = None) -> dict:
    """Error of the eccentricity terms of a 36-vector against the plant's.

    Args:
        estimate: the 36-vector (its last 8 are the terms).
        plant: a Crosshead PlantSpec.
        std: the reported std (36,), or None.

    Returns:
        dict with eccentricity_rms_urad_before (the terms at zero), eccentricity_rms_urad_after
        (RMS over the 8 terms), eccentricity_max_urad and, with ``std``, eccentricity_max_std
        (largest error in reported stds).
    """
    est = np.asarray(estimate, dtype=float)
    if est.shape != (NUM_PARAMETERS + 8,):
        raise ValueError(f"expected a 36-vector with eccentricity terms, got shape {est.shape}")
    truth = plant_eccentricity_terms(plant)
    err = est[NUM_PARAMETERS:] - truth
    out = {"eccentricity_rms_urad_before": float(np.sqrt(np.mean(truth ** 2))) * 1e6,
           "eccentricity_rms_urad_after": float(np.sqrt(np.mean(err ** 2))) * 1e6,
           "eccentricity_max_urad": float(np.max(np.abs(err))) * 1e6}
    if std is not None:
        s = np.asarray(std, dtype=float)[NUM_PARAMETERS:]
        out["eccentricity_max_std"] = float(np.max(np.abs(err) / np.where(s > 0, s, np.inf)))
    return out


def held_out_poses(count: int = 150, *, seed: int = 99) -> np.ndarray:
    """Random poses (count, 3) in the calibration box (|x|, |y| <= 0.1 m, |psi| <= 0.5 rad),
    reproducible by seed: the FK test set of the DESIGN §7 figures."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (int(count), 3)) * np.array([0.1, 0.1, 0.5])


def report_section(estimate: np.ndarray, plant, *, converged: bool, poses: np.ndarray | None = None) -> dict:
    """The ``calibration`` section of report.json (DESIGN §7) for an estimate on a plant.

    Args:
        estimate: the 28-vector (another mechanism's: its geometry vector); a 36-vector with
            the eccentricity terms adds the :func:`eccentricity_report` keys.
        plant: the PlantSpec the samples came from (truth and sensor), of any mechanism.
        converged: what the estimator decided.
        poses: FK test poses (N, 3); default ``held_out_poses()`` (another mechanism's:
            :func:`workspace_poses`).

    Returns:
        dict with converged, param_rms_um_before/after (aligned), fk_err_um_before/after
        (RMS FK position error on the test poses), accuracy_ratio, and the absolute RMS
        param_abs_rms_um_before/after.
    """
    mech = mechanism_of(plant.model)
    if mech.name != "crosshead":
        return _mechanism_report_section(mech, estimate, plant, converged=converged, poses=poses)
    nominal = plant.nominal.geometry
    rep = parameter_report(estimate, plant.model.geometry.to_vector(), nominal, plant.model.encoder_resolution)
    test = held_out_poses() if poses is None else np.asarray(poses, dtype=float)
    vector = np.asarray(estimate, dtype=float)
    before = fk_pose_errors(nominal, plant, test)
    after = fk_pose_errors(Geometry.from_vector(vector[:NUM_PARAMETERS], elbow=nominal.elbow), plant, test)
    section = {"converged": bool(converged), "param_rms_um_before": rep["param_rms_um_before"],
               "param_rms_um_after": rep["param_rms_um_after"], "fk_err_um_before": before.position_rms * 1e6,
               "fk_err_um_after": after.position_rms * 1e6, "accuracy_ratio": rep["accuracy_ratio"],
               "param_abs_rms_um_before": rep["param_abs_rms_um_before"],
               "param_abs_rms_um_after": rep["param_abs_rms_um_after"]}
    if len(vector) > NUM_PARAMETERS:
        section.update(eccentricity_report(vector, plant))
    return section


# -- any mechanism (external mode) -----------------------------------------------------------------------
def workspace_poses(mechanism: Mechanism, model: Any, count: int = 150, *, seed: int = 99) -> np.ndarray:
    """Random poses (count, m) inside the workspace of ``model`` (uniform in the mechanism's
    soft workspace box, those with ``workspace_margin`` > 0), reproducible by seed: the FK
    test set of another mechanism."""
    rng = np.random.default_rng(seed)
    lower, upper = (np.asarray(b, dtype=float) for b in mechanism.soft_limits)
    out: list[np.ndarray] = []
    while len(out) < count:
        q = rng.uniform(lower, upper)
        if mechanism.workspace_margin(model, q)[0] > 0.0:
            out.append(q)
    return np.array(out)


def mechanism_parameter_report(estimate: np.ndarray, plant, *, poses: np.ndarray | None = None) -> dict:
    """Parameter errors of an external-mode estimate of any mechanism's plant, in m.

    The estimate (and the nominal geometry, for "before") is first moved along the
    directions no measured pose sees (:func:`gauge_directions` at ``poses``) so that its
    datum entries match the truth's; the RMS divides by the identifiable count (P minus
    those directions). Every parameter counts as a length (true of the Delta 3-PRS).

    Returns:
        dict with param_rms_um_before/after, param_abs_rms_um_before/after (no moving,
        over all P), identifiable (the count), accuracy_ratio (RMS after in encoder counts;
        NaN for rotary drives, whose count is an angle).
    """
    mech = mechanism_of(plant.model)
    nominal = plant.nominal
    truth = mech.geometry_vector(plant.model)
    test = workspace_poses(mech, plant.model, 60, seed=7) if poses is None else np.asarray(poses, dtype=float)
    res = mech.encoder_resolution(plant.model)
    ident = LegIdentification(mech, nominal, encoder_sigma=res, pose_sigma=np.ones(mech.num_task))
    start = mech.geometry_vector(nominal)
    gauge = gauge_directions(ident, start, plant_readings(plant, test), test)
    datum = mech.datum_indices()
    identifiable = mech.num_parameters - gauge.shape[1]

    def errors(vector: np.ndarray) -> tuple[float, float]:
        v = np.asarray(vector, dtype=float)
        shift = np.linalg.lstsq(gauge[datum], truth[datum] - v[datum], rcond=None)[0] if gauge.size else []
        moved = v + gauge @ shift if gauge.size else v
        rms = float(np.sqrt(np.sum((moved - truth) ** 2) / max(identifiable, 1)))
        return rms, float(np.sqrt(np.mean((v - truth) ** 2)))

    before, after = errors(start), errors(estimate)
    ratio = after[0] / res if mech.drive_kind == "prismatic" else float("nan")
    return {"param_rms_um_before": before[0] * 1e6, "param_rms_um_after": after[0] * 1e6,
            "param_abs_rms_um_before": before[1] * 1e6, "param_abs_rms_um_after": after[1] * 1e6,
            "identifiable": int(identifiable), "accuracy_ratio": float(ratio)}


def mechanism_fk_errors(model: Any, plant, poses: np.ndarray, rng: np.random.Generator | None = None) -> PoseErrors:
    """FK error of ``model`` on the plant's readings at true poses (N, m), any mechanism:
    the platform frame's position error [m] and yaw error [rad] (``Mechanism.frame_pose``)."""
    mech = mechanism_of(plant.model)
    qs = np.asarray(poses, dtype=float)
    readings = plant_readings(plant, qs, rng)
    pos, ang = [], []
    for q, phi in zip(qs, readings):
        fk = mech.forward_kinematics(model, phi, q)
        (p_fk, yaw_fk), (p_true, yaw_true) = mech.frame_pose(fk.pose), mech.frame_pose(q)
        pos.append(float(np.linalg.norm(p_fk - p_true)))
        ang.append(abs(yaw_fk - yaw_true))
    return PoseErrors(np.array(pos), np.array(ang))


def _mechanism_report_section(mech: Mechanism, estimate: np.ndarray, plant, *, converged: bool,
                              poses: np.ndarray | None) -> dict:
    test = workspace_poses(mech, plant.model) if poses is None else np.asarray(poses, dtype=float)
    rep = mechanism_parameter_report(estimate, plant)
    before = mechanism_fk_errors(plant.nominal, plant, test)
    after = mechanism_fk_errors(mech.with_geometry_vector(plant.nominal, np.asarray(estimate, dtype=float)),
                                plant, test)
    return {"converged": bool(converged), "param_rms_um_before": rep["param_rms_um_before"],
            "param_rms_um_after": rep["param_rms_um_after"], "fk_err_um_before": before.position_rms * 1e6,
            "fk_err_um_after": after.position_rms * 1e6, "accuracy_ratio": rep["accuracy_ratio"],
            "param_abs_rms_um_before": rep["param_abs_rms_um_before"],
            "param_abs_rms_um_after": rep["param_abs_rms_um_after"]}


__all__ = ["GAUGE_FREEDOMS", "Alignment", "PoseErrors", "accuracy_ratio", "align", "eccentricity_report",
           "fk_pose_errors", "gauge_transform", "held_out_poses", "mechanism_fk_errors",
           "mechanism_parameter_report", "parameter_report", "plant_eccentricity_terms", "report_section",
           "workspace_poses"]
