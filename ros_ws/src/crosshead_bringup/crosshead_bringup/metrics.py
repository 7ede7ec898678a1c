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
  model would make. The FK is that of the encoders the controller uses at each step: all
  of them until it declares an encoder fault, the ones still in use from the step of the
  declaration on (``encoder_mask``, ``fk_in_use``), and of those the ones that read (a
  missing reading, NaN, is done without). ``kinematic_floor_healthy_mm`` and
  ``kinematic_floor_healthy_<name>_<unit>`` are the floors of the FK of every encoder
  throughout (steps with a missing reading left out), the floor of a controller that never
  leaves one out; with every reading there and no encoder fault both are the same numbers.
- internal torque: |(I - J J^+) u| with the nominal J at the FK pose [N m] (zero on a robot
  without redundancy).
- smoothness: total variation of u per second, sum_k sum_i |u_i(k+1) - u_i(k)| / duration.
- compute time: p50 and p99 of the controller step [us]; rtf = sim time / wall time.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import Mechanism, mechanism_of, subset_pose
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


def encoder_mask(t: np.ndarray, num_drives: int,
                 encoder_faults: Iterable[tuple[float, int]] = ()) -> np.ndarray:
    """Which encoders the controller uses at each step (N, n) bool: every one, except an
    encoder with a declared fault from the first step stamped at or after the declaration
    (the controller leaves it out already at that step).

    Args:
        t: the steps' stamps (N,) [s].
        encoder_faults: (time declared [s], drive index 0-based) per encoder fault.
    """
    t = np.asarray(t, dtype=float)
    in_use = np.ones((t.size, int(num_drives)), dtype=bool)
    for time, drive in encoder_faults:
        if not 0 <= int(drive) < num_drives:
            raise ValueError(f"encoder fault on drive index {drive}: the robot has {num_drives} drives (0-based)")
        in_use[t >= float(time) - 1e-9, int(drive)] = False
    return in_use


def encoder_faults_of(faults: Iterable[Any]) -> list[tuple[float, int]]:
    """(time declared [s], drive index) of each encoder fault among a controller's declared
    faults (``Controller.faults``: anything with ``kind``, ``drive`` 0-based and ``time``)
    that leaves the encoder out; drive faults, stops that name no encoder and dropouts are
    left out (the controller uses a dropped-out encoder again when its readings return;
    while they are missing, the NaN readings tell)."""
    return [(float(f.time), int(f.drive)) for f in faults
            if str(f.kind).startswith("encoder_") and f.kind != "encoder_dropout" and int(f.drive) >= 0]


def fk_in_use(nominal, positions: np.ndarray, in_use: np.ndarray | None,
              fk: np.ndarray | None = None) -> np.ndarray:
    """FK of the encoders in use at each step (N, m) (NaN where it failed or fewer than the
    task's degrees of freedom report).

    Rows where every encoder is in use and reads are ``fk`` (``fk_poses`` of the readings,
    computed when not given) unchanged; the others, a reading missing (NaN: the controller
    does without it) or an encoder left out, are solved from the finite readings of the
    encoders in use,
    warm-started from the previous such row, else from the row's FK of every encoder or the
    previous row's pose, else from the mechanism's cold starts.
    """
    positions = np.asarray(positions, dtype=float)
    fk = fk_poses(nominal, positions) if fk is None else np.asarray(fk, dtype=float)
    if in_use is None:
        return fk
    in_use = np.asarray(in_use, dtype=bool)
    if in_use.shape != positions.shape:
        raise ValueError(f"encoders in use must be ({positions.shape[0]}, {positions.shape[1]}) bool, "
                         f"got {in_use.shape}")
    use_all = in_use & np.isfinite(positions)
    partial = ~use_all.all(axis=1)
    out = fk.copy()
    if not partial.any():
        return out
    mech = mechanism_of(nominal)
    data = mech.create_data(nominal)
    previous: tuple[int, np.ndarray] | None = None
    for k in np.flatnonzero(partial):
        use = use_all[k]
        out[k] = np.nan
        if use.sum() < mech.num_task:
            previous = None
            continue
        starts = [] if previous is None or previous[0] != k - 1 else [previous[1]]
        starts += [q for q in (fk[k], out[k - 1] if k else fk[k]) if np.all(np.isfinite(q))]
        pose = None
        for start in starts:
            pose = subset_pose(mech, nominal, data, positions[k], use, start)
            if pose is not None:
                break
        if pose is None:       # no nearby pose: the assembly mode's solution nearest home
            found = [q for q in (subset_pose(mech, nominal, data, positions[k], use, s)
                                 for s in mech.cold_start_poses(nominal)) if q is not None]
            home = mech.home_pose(nominal)
            lengths = np.array([c.unit == "m" for c in mech.task])
            pose = min(found, key=lambda q: float(np.linalg.norm((q - home)[lengths]))) if found else None
        if pose is None:
            previous = None
            continue
        out[k] = pose
        previous = (k, pose)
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
            kinematics: tuple[np.ndarray, np.ndarray] | None = None,
            encoders_in_use: np.ndarray | None = None,
            encoder_faults: Iterable[tuple[float, int]] | None = None,
            used_poses: np.ndarray | None = None) -> dict[str, dict[str, Any]]:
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
        encoders_in_use: (N, n) bool, the encoders the controller used at each step of the
            whole run; default ``result.encoders_in_use`` when the series has it (a bag's),
            else from ``encoder_faults``, else every encoder at every step.
        encoder_faults: (time declared [s], drive index 0-based) of each encoder fault the
            controller declared, e.g. ``encoder_faults_of(controller.faults)`` of a harness
            run (``encoder_mask`` makes the mask of it).
        used_poses: ``fk_in_use(nominal, result.positions, encoders_in_use, fk)`` of the
            whole run when the caller has it already (with ``kinematics``).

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
    if used_poses is not None:
        if start is not None or end is not None:
            raise ValueError("used_poses are the whole run's: pass them without start or end")
        used = np.asarray(used_poses, dtype=float)
        if used.shape != fk.shape:
            raise ValueError(f"used_poses must be FK poses {fk.shape}, got {used.shape}")
    else:
        in_use = encoders_in_use
        if in_use is None:
            in_use = getattr(result, "encoders_in_use", None)
        if in_use is None and encoder_faults is not None:
            in_use = encoder_mask(t, mech.num_drives, encoder_faults)
        if in_use is None and not np.all(np.isfinite(positions)):
            in_use = np.ones(np.asarray(result.positions).shape, dtype=bool)      # the readings there are
        used = fk if in_use is None else fk_in_use(nominal, positions, np.asarray(in_use, dtype=bool)[mask], fk)
    healthy = np.hypot(fk[:, 0] - pose[:, 0], fk[:, 1] - pose[:, 1])
    floor = np.hypot(used[:, 0] - pose[:, 0], used[:, 1] - pose[:, 1])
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
            f"kinematic_floor_{name}_{unit}": _max(np.abs(used[:, 2] - pose[:, 2])) * scale,
            "kinematic_floor_healthy_mm": _max(healthy) * 1e3,
            f"kinematic_floor_healthy_{name}_{unit}": _max(np.abs(fk[:, 2] - pose[:, 2])) * scale,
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
