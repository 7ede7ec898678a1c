"""The run metrics of DESIGN §7, computed from a closed-loop run's time series.

``metrics(result, nominal)`` returns the ``tracking``, ``torque`` and ``loop`` sections of
``report.json`` with DESIGN §7's key names and units (plus a few extra keys). It works on a
``harness.RunResult`` or anything with the same attributes (t, pose, reference, torques,
positions, compute_time, saturated, period), e.g. series read back from a bag.

Definitions (the task coordinates are the mechanism's: x, y, psi on the Crosshead, x, y, z
on the Delta 3-PRS):
- tracking error: true pose (ground truth) against the reference, both at the same stamp;
  e_xy in the plane [mm], and the third coordinate on its own: e_psi [mrad] on the
  Crosshead, e_z [mm] on the Delta (``e_<name>_max_<unit>``, ``e_<name>_rms_<unit>``); max
  and RMS.
- kinematic floor: max over the run of |FK_nominal(encoder readings) - true pose| in x, y
  (mm, beside e_xy) and ``kinematic_floor_<name>_<unit>`` the same for the third coordinate
  (psi, or the Delta's z, beside its error): what even a perfect controller using the same
  model would make.
- internal torque: |(I - J J^+) u| with the nominal J at the FK pose [N m] (zero on a robot
  without redundancy).
- smoothness: total variation of u per second, sum_k sum_i |u_i(k+1) - u_i(k)| / duration.
- compute time: p50 and p99 of the controller step [us]; rtf = sim time / wall time.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import Mechanism, mechanism_of
from crosshead_model.redundancy import internal_torque


def fk_poses(nominal, positions: np.ndarray) -> np.ndarray:
    """FK of every row of encoder readings (N, n) with the nominal model -> (N, m) (NaN where
    it failed); warm-started row to row."""
    mech = mechanism_of(nominal)
    out = np.full((positions.shape[0], mech.num_task), np.nan)
    guess = None
    for k, phi in enumerate(positions):
        if not np.all(np.isfinite(phi)):
            guess = None
            continue
        try:
            fk = mech.forward_kinematics(nominal, phi, guess)
        except (CrossheadError, ValueError):
            guess = None
            continue
        out[k] = fk.pose
        guess = fk.pose
    return out


def internal_torques(nominal, poses: np.ndarray, torques: np.ndarray) -> np.ndarray:
    """|(I - J J^+) u| per row (N,) [N m], J of the nominal model at each pose (N, m)."""
    mech = mechanism_of(nominal)
    out = np.full(poses.shape[0], np.nan)
    if mech.redundancy == 0:
        out[np.all(np.isfinite(poses), axis=1)] = 0.0     # J^T is invertible: no null space
        return out
    for k, (q, u) in enumerate(zip(poses, torques)):
        if not np.all(np.isfinite(q)):
            continue
        try:
            j = mech.jacobian(nominal, q)
        except (CrossheadError, ValueError):
            continue
        out[k] = internal_torque(j, u)
    return out


def run_kinematics(nominal, positions: np.ndarray, torques: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the kinematic floor and the internal torque come from: the FK poses of the
    encoder readings (N, n) -> (N, m) (``fk_poses``) and the internal torque of the efforts
    (N, n) at them, (N,) [N m] (``internal_torques``)."""
    fk = fk_poses(nominal, positions)
    return fk, internal_torques(nominal, fk, torques)


def tracking_errors(result) -> tuple[np.ndarray, np.ndarray]:
    """e_xy [m] and the third coordinate's error (e_psi [rad], e_z [m]) per step (N,): ground
    truth against the planner's reference (``result.planned``; the controller's ``reference``
    when a series has no plan)."""
    planned = getattr(result, "planned", None)
    diff = np.asarray(result.pose) - np.asarray(result.reference if planned is None else planned)
    return np.hypot(diff[:, 0], diff[:, 1]), np.abs(diff[:, 2])


def third_axis(mech: Mechanism) -> tuple[str, str, float]:
    """(name, unit in report keys, scale to it) of the mechanism's third task coordinate:
    ("psi", "mrad", 1e3) on the Crosshead, ("z", "mm", 1e3) on the Delta."""
    coord = mech.task[2]
    return coord.name, ("mm" if coord.unit == "m" else "mrad"), 1e3


def _max(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else float("nan")


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def metrics(result, nominal=None, *, start: float | None = None,
            end: float | None = None, preload: float | None = None,
            kinematics: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, dict[str, Any]]:
    """The DESIGN §7 figures of a run (optionally over the window start <= t < end).

    Args:
        result: a ``harness.RunResult`` (or the same attributes).
        nominal: the model for the kinematic floor and internal torque; default
            ``result.nominal``.
        preload: the commanded preload to report beside the internal torque [N m]; default
            from the run's settings when its redundancy is ``preload``.
        kinematics: ``run_kinematics(nominal, result.positions, result.torques)`` when the
            caller has it already (a report that also plots it); the whole run's, so only
            without ``start`` and ``end``.

    Returns:
        {"tracking": {...}, "torque": {...}, "loop": {...}} with DESIGN §7's keys.
    """
    nominal = getattr(result, "nominal", None) if nominal is None else nominal
    mech = mechanism_of(nominal)
    m = mech.num_task
    t = np.asarray(result.t)
    mask = np.ones(t.size, dtype=bool)
    if start is not None:
        mask &= t >= start - 1e-12
    if end is not None:
        mask &= t < end - 1e-12
    period = float(result.period)
    e_xy, e_psi = tracking_errors(result)
    e_xy, e_psi = e_xy[mask], e_psi[mask]
    positions = np.asarray(result.positions)[mask]
    pose = np.asarray(result.pose)[mask]
    u = np.asarray(result.torques)[mask]
    if kinematics is None:
        fk, internal = run_kinematics(nominal, positions, u)
    elif start is not None or end is not None:
        raise ValueError("kinematics are the whole run's: pass them without start or end")
    else:
        fk, internal = (np.asarray(a, dtype=float) for a in kinematics)
        if fk.shape != (t.size, m) or internal.shape != (t.size,):
            raise ValueError(f"kinematics must be FK poses ({t.size}, {m}) and internal torques ({t.size},), "
                             f"got {fk.shape} and {internal.shape}")
    floor = np.hypot(fk[:, 0] - pose[:, 0], fk[:, 1] - pose[:, 1])
    name, unit, scale = third_axis(mech)
    duration = mask.sum() * period
    tv = float(np.abs(np.diff(u, axis=0)).sum() / duration) if u.shape[0] > 1 else 0.0
    sat = np.asarray(result.saturated)[mask]
    ctime = np.asarray(result.compute_time)[mask]
    status = np.asarray(getattr(result, "status", np.full(t.size, "ok")))[mask]
    settings = getattr(result, "settings", None)
    if preload is None and settings is not None and getattr(settings, "redundancy", "") == "preload":
        preload = float(settings.preload)
    wall = float(getattr(result, "wall_time", np.nan))
    ok_times = ctime[status == "ok"] if status.size == ctime.size else ctime
    p50, p99 = (np.percentile(ok_times, [50, 99]) * 1e6) if ok_times.size else (np.nan, np.nan)
    return {
        "tracking": {
            "e_xy_max_mm": _max(e_xy) * 1e3,
            "e_xy_rms_mm": _rms(e_xy) * 1e3,
            f"e_{name}_max_{unit}": _max(e_psi) * scale,
            f"e_{name}_rms_{unit}": _rms(e_psi) * scale,
            "kinematic_floor_mm": _max(floor) * 1e3,
            f"kinematic_floor_{name}_{unit}": _max(np.abs(fk[:, 2] - pose[:, 2])) * scale,
        },
        "torque": {
            "peak_Nm": float(np.max(np.abs(u))) if u.size else float("nan"),
            "internal_rms_Nm": _rms(internal),
            "internal_max_Nm": _max(internal),
            "internal_final_Nm": float(internal[-1]) if internal.size else float("nan"),
            "preload_Nm": 0.0 if preload is None else float(preload),
            "saturated_fraction": float(sat.any(axis=1).mean()) if sat.size else 0.0,
            "tv_per_s": tv,
        },
        "loop": {
            "rtf": float(t.size * period / wall) if wall and np.isfinite(wall) and wall > 0 else float("nan"),
            "controller_step_us_p50": float(p50),
            "controller_step_us_p99": float(p99),
            "missed_steps": int(np.sum(status != "ok")) if status.size else 0,
        },
    }
