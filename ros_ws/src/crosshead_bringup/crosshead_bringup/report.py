"""``crosshead report``: DESIGN §7 metrics and figures from a recorded bag.

Only stamped data is used. The steps of the run are the stamps of ``drive_commands`` (each
answers the state of that stamp); at each step the ground truth, the encoder readings and
the command are taken at exactly that stamp, and the reference is the trajectory (by its
absolute start time) sampled there. The metrics themselves are ``metrics.metrics``, the same
function the in-process harness reports with, so a bag and a harness run of the same
scenario give the same figures.

The calibration section needs the true plant: it is rebuilt from the run's ``run.yaml``
(seed and plant file) when the bag sits in a ``crosshead run`` output folder; otherwise only
convergence is reported.

Bad input does not stop a report: messages it cannot use are skipped and counted in
``skipped_messages`` (per topic and reason, see :mod:`crosshead_bringup.bag_data`), and an
unfinished bag is read up to its last complete chunk. Such a report, or one the caller marks
(e.g. the recorder died during the run), has ``"partial": true`` and a ``partial_reason``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from crosshead_model.mechanism import Mechanism, get_mechanism, load_plant_file, load_robot_file, mechanism_of
from crosshead_model.trajectory import Trajectory
from crosshead_ros.processes import module_command

from .bag_data import BagDataError, SuiteBag, encoder_faults, read_suite_bag
from .metrics import encoder_mask, fk_in_use, metrics, run_kinematics, third_axis
from .report_figures import figure_paths

#: What a free-run drive node measures of its loop (its /diagnostics keys), for report.json's
#: ``loop``: state-to-command latency [us], commands on time and deadline misses (late or
#: never), watchdog trips, steps skipped to catch up, the timer's tick interval [us].
FREE_RUN_LOOP_KEYS = ("latency_us_p50", "latency_us_p99", "latency_us_max", "answered_on_time", "deadline_misses",
                      "answered_late", "unanswered", "watchdog_trips", "overrun_steps", "tick_interval_us_p50",
                      "tick_interval_us_p99")
COUNT_KEYS = {"answered_on_time", "deadline_misses", "answered_late", "unanswered", "watchdog_trips",
              "overrun_steps", "controller_answers_over_period", "controller_watchdog_events"}
#: Longest wait for the figure helper [s]; past it the report draws the figures itself.
FIGURE_TIMEOUT = 60.0


@dataclass
class BagRun:
    """A recorded run in the shape ``metrics.metrics`` reads (one row per answered state)."""

    t: np.ndarray
    pose: np.ndarray
    reference: np.ndarray
    torques: np.ndarray
    positions: np.ndarray
    saturated: np.ndarray
    compute_time: np.ndarray
    status: np.ndarray
    period: float
    nominal: Any
    wall_time: float = float("nan")
    #: (N, n) bool: the encoders the controller used at each step (its per-drive statuses)
    encoders_in_use: np.ndarray | None = None


def _reference_at(trajectories: list[Trajectory], t: np.ndarray) -> np.ndarray:
    """Reference pose at each stamp: the trajectory with the latest start not after it."""
    if not trajectories:
        return np.full((t.size, 3), np.nan)
    ref = np.full((t.size, trajectories[0].positions.shape[1]), np.nan)
    ordered = sorted(trajectories, key=lambda tr: tr.start_time)
    starts = np.array([tr.start_time for tr in ordered])
    which = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(ordered) - 1)
    for k, tr in enumerate(ordered):
        sel = which == k
        if np.any(sel):
            ref[sel] = tr.sample_many(t[sel])[0]
    return ref


def _at(series, t: np.ndarray) -> np.ndarray:
    """Rows of a stamped series at exactly the stamps t (NaN where absent)."""
    out = np.full((t.size, series.values.shape[1] if series.values.ndim == 2 and len(series) else 1), np.nan)
    if not len(series):
        return out
    idx = np.searchsorted(series.t, t)
    idx = np.clip(idx, 0, len(series) - 1)
    hit = np.abs(series.t[idx] - t) < 1e-9
    out[hit] = series.values[idx[hit]]
    return out


def bag_run(bag: SuiteBag, nominal, end_time: float | None = None) -> BagRun:
    """The steps of a recorded run: each command with the state of its stamp.

    Args:
        end_time: the run's duration when known (run.yaml): the state stamped at the end of a
            finished run is answered but never stepped, so commands from then on do not count.
    """
    if not len(bag.commands):
        raise BagDataError(f"{bag.path}: no usable drive_commands recorded{_skipped_note(bag, 'drive_commands')}; "
                           "was the controller running?")
    if not len(bag.ground_truth):
        raise BagDataError(f"{bag.path}: no usable ground_truth/pose recorded"
                           f"{_skipped_note(bag, 'ground_truth/pose')}")
    t = bag.commands.t if end_time is None else bag.commands.t[bag.commands.t < end_time - 1e-9]
    pose = _at(bag.ground_truth, t)
    keep = np.all(np.isfinite(pose), axis=1)
    t, pose = t[keep], pose[keep]
    torques = _at(bag.commands, t)
    positions = _at(bag.joint_positions, t)
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.002
    mech = mechanism_of(nominal)
    limit = mech.effort_limit(nominal)
    in_use = encoder_mask(t, mech.num_drives, encoder_faults(bag.diagnostics, mech.drive_names))
    return BagRun(t=t, pose=pose, reference=_reference_at(bag.trajectories, t), torques=torques,
                  positions=positions, saturated=np.abs(torques) >= limit * (1 - 1e-9),
                  compute_time=np.full(t.size, np.nan), status=np.full(t.size, "ok"), period=period,
                  nominal=nominal, encoders_in_use=in_use)


def _skipped_note(bag: SuiteBag, topic_end: str) -> str:
    """Why a topic may have come out empty: skipped messages, an unfinished bag."""
    skipped = sum(sum(reasons.values()) for topic, reasons in bag.skipped.by_topic.items()
                  if topic.endswith(topic_end))
    notes = [f"{skipped} malformed message(s) skipped"] if skipped else []
    if bag.unfinished and bag.recovery is not None:
        notes.append(f"the bag is unfinished and its complete chunks hold only "
                     f"{bag.recovery.message_count} message(s)")
    return f" ({'; '.join(notes)})" if notes else ""


def _latest_diagnostics(bag: SuiteBag, name_part: str) -> dict[str, str]:
    found: dict[str, str] = {}
    for _, name, values in bag.diagnostics:
        if name_part in name:
            found = values
    return found


def _float(values: dict[str, str], *keys: str) -> float | None:
    """The first of keys whose value is a finite number."""
    for key in keys:
        if key in values:
            try:
                value = float(values[key])
            except ValueError:
                continue
            if np.isfinite(value):
                return value
    return None


@dataclass
class Report:
    """report.json's content and where it was written."""

    data: dict[str, Any]
    path: Path
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)   # one line each: what was odd about the bag

    def summary(self) -> str:
        d = self.data
        tr, tq, lp, cal = d["tracking"], d["torque"], d["loop"], d["calibration"]
        mech = get_mechanism(d.get("mechanism", "crosshead"))
        name, unit, _ = third_axis(mech)
        effort = mech.drive_units[2]
        lines = [
            f"scenario {d['scenario']}, strategy {d['strategy']}, {d['duration_s']:.2f} s",
            f"  tracking  e_xy max {tr['e_xy_max_mm']:.4f} mm, rms {tr['e_xy_rms_mm']:.4f} mm; "
            f"e_{name} max {tr[f'e_{name}_max_{unit}']:.4f} {unit}; "
            f"kinematic floor {tr['kinematic_floor_mm']:.4f} mm{_healthy_floor(tr)}",
            f"  {'torque' if effort == 'N m' else 'force':<9} peak {tq['peak_Nm']:.2f} {effort}, "
            f"internal rms {tq['internal_rms_Nm']:.4f} {effort}, "
            f"saturated {100 * tq['saturated_fraction']:.1f} %, TV {tq['tv_per_s']:.1f} {effort}/s",
            f"  loop      rtf {lp['rtf']:.2f}, controller step p50 {lp['controller_step_us_p50']:.0f} us / "
            f"p99 {lp['controller_step_us_p99']:.0f} us, missed steps {lp['missed_steps']}",
        ]
        if "latency_us_p50" in lp:
            lines.append(f"  free run  state -> command p50 {lp['latency_us_p50']:.0f} us / p99 "
                         f"{lp['latency_us_p99']:.0f} us / max {lp['latency_us_max']:.0f} us, deadline misses "
                         f"{lp.get('deadline_misses', 0)}, watchdog trips {lp.get('watchdog_trips', 0)}, "
                         f"overrun steps {lp.get('overrun_steps', 0)}")
        for f in d.get("faults") or []:
            injected = "" if f["time_injected"] is None else f" injected at {f['time_injected']:.3f} s"
            seen = ("not detected" if f["time_detected"] is None
                    else f"detected as {f['detected_kind']} at {f['time_detected']:.3f} s")
            lines.append(f"  fault     {f['kind']} on drive {f['drive']}{injected}, {seen}")
        if d.get("partial"):
            lines.append(f"  partial   {d.get('partial_reason')}")
        skipped = d.get("skipped_messages", {}).get("total", 0)
        if skipped:
            lines.append(f"  skipped   {skipped} malformed message(s), by topic and reason in report.json")
        if cal.get("estimates"):
            lines.append(f"  calibration converged {cal['converged']}, parameter rms {cal['param_rms_um_before']:.1f} "
                         f"-> {cal['param_rms_um_after']:.1f} um, FK error {cal['fk_err_um_before']:.1f} -> "
                         f"{cal['fk_err_um_after']:.1f} um, accuracy 1:{cal['accuracy_ratio']:.1f}")
        lines.append(f"  report    {self.path}")
        return "\n".join(lines)


def _healthy_floor(tracking: dict[str, Any]) -> str:
    """The floor of every encoder beside the reported one when they differ (an encoder left out)."""
    healthy = tracking.get("kinematic_floor_healthy_mm")
    if healthy is None or healthy == tracking["kinematic_floor_mm"]:
        return ""
    return f" (of the encoders in use; of all {healthy:.4f} mm)"


def _run_settings(bag_dir: Path) -> dict[str, Any]:
    path = bag_dir.parent / "run.yaml"
    if path.exists():
        try:
            data = yaml.safe_load(path.read_text())
            return data if isinstance(data, dict) else {}
        except yaml.YAMLError:
            return {}
    return {}


def calibration_section(bag: SuiteBag, run: BagRun, settings: dict[str, Any], nominal) -> dict:
    """Convergence from the estimates on the bag; errors against the truth when the plant is known."""
    out: dict[str, Any] = {"converged": False, "param_rms_um_before": float("nan"),
                           "param_rms_um_after": float("nan"), "fk_err_um_before": float("nan"),
                           "fk_err_um_after": float("nan"), "accuracy_ratio": float("nan"),
                           "estimates": len(bag.calibration)}
    diag = _latest_diagnostics(bag, "calibration")
    if diag:
        out["converged"] = str(diag.get("converged", "")).lower() in ("true", "1", "yes")
        out["status"] = diag.get("status", "")
    if not len(bag.calibration) or "seed" not in settings:
        return out
    try:
        from crosshead_calibration.scoring import report_section
    except ImportError:
        return out
    mech = mechanism_of(nominal)
    plant = load_plant_file(settings.get("plant_file") or None, mechanism=mech.name, seed=int(settings["seed"]))
    if settings.get("robot_file"):
        plant = dataclasses.replace(plant, nominal=nominal)
    # held-out poses off the run's path (the calibration package's test set), DESIGN §7 keys
    out.update(report_section(bag.calibration.values[-1, :mech.num_parameters], plant, converged=out["converged"]))
    return out


def fault_section(bag: SuiteBag, settings: dict[str, Any], mech: Mechanism) -> list[dict[str, Any]]:
    """The run's faults: each one injected (``run.yaml``'s ``faults``, from ``--fault`` or the
    plant file) with the controller's detection of it on that drive, if any (its per-drive
    status on /diagnostics), and each detection nothing injected explains (a false alarm, or a
    fault of a real robot). Drives 1-based; times [s] of sim time; None where unknown."""
    detected: dict[int, dict[str, str]] = {}
    for _, name, values in bag.diagnostics:
        node, _, what = name.partition(": ")
        if "controller" in node and what in mech.drive_names and values.get("kind"):
            detected[mech.drive_names.index(what) + 1] = values

    def _time(values: dict[str, str]) -> float | None:
        try:
            return float(values.get("time_detected", ""))
        except ValueError:
            return None

    out: list[dict[str, Any]] = []
    for entry in settings.get("faults") or []:
        drive = int(entry.get("drive", 0))
        found = detected.pop(drive, None)
        out.append({"kind": entry.get("kind", "torque_loss"), "drive": drive,
                    "time_injected": float(entry.get("time", float("nan"))),
                    "time_detected": None if found is None else _time(found),
                    "detected_kind": None if found is None else found.get("kind")})
    for drive, found in sorted(detected.items()):
        out.append({"kind": found.get("kind"), "drive": drive, "time_injected": None,
                    "time_detected": _time(found), "detected_kind": found.get("kind")})
    return out


def _clean(value):
    """JSON-safe floats (NaN -> None)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_report(bag_dir: str | Path, out_dir: str | Path | None = None, *, scenario: str | None = None,
                 strategy: str | None = None, figures: bool = True,
                 partial_reason: str | None = None) -> Report:
    """Compute the report of a bag, write report.json (and PNG figures) to out_dir.

    Args:
        bag_dir: the bag directory (or its .mcap file).
        out_dir: where report.json and the figures go; default beside the bag.
        scenario, strategy: names for the report; default from the run's run.yaml.
        figures: also write the PNG figures.
        partial_reason: mark the report partial (``"partial": true``) for this reason,
            e.g. that the recorder died during the run. An unfinished bag marks it partial
            by itself; both reasons are kept.

    Raises:
        BagDataError: the bag cannot be read or lacks the commands or ground truth.
    """
    bag_dir = Path(bag_dir)
    out_dir = Path(out_dir) if out_dir is not None else bag_dir.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    helper = _FigureHelper() if figures else None
    try:
        report, arrays = _report(bag_dir, out_dir, scenario, strategy, partial_reason, helper)
        if helper is not None:
            problem = helper.finish()
            if problem:
                report.notes.append(f"the figure helper failed ({problem}); figures drawn in this process")
                from .report_figures import draw_figures
                try:
                    report.figures = draw_figures(arrays, out_dir)
                except Exception as exc:  # noqa: BLE001 - report.json stands without its figures
                    report.notes.append(f"no figures: {type(exc).__name__}: {exc}")
            else:
                report.figures = figure_paths(arrays, out_dir)
    finally:
        if helper is not None:
            helper.close()
    return report


def _report(bag_dir: Path, out_dir: Path, scenario: str | None, strategy: str | None,
            partial_reason: str | None, helper: _FigureHelper | None) -> tuple[Report, dict[str, np.ndarray]]:
    """report.json written, and the figures' arrays (handed to the helper as soon as known)."""
    settings = _run_settings(bag_dir)
    mech = get_mechanism(str(settings.get("mechanism", "crosshead")))
    nominal = load_robot_file(settings.get("robot_file") or None, mechanism=mech.name)
    bag = read_suite_bag(bag_dir, mechanism=mech)
    end = settings.get("duration_s")
    run = bag_run(bag, nominal, float(end) if end is not None else None)
    kinematics = run_kinematics(nominal, run.positions, run.torques)   # for the metrics and the figures
    used = fk_in_use(nominal, run.positions, run.encoders_in_use, kinematics[0])
    sim = _latest_diagnostics(bag, "sim")
    faults = fault_section(bag, settings, mech)
    arrays = _figure_arrays(bag, run, kinematics, sim, mech, used)
    arrays["fault_injected_t"] = np.array([f["time_injected"] for f in faults if f["time_injected"] is not None])
    arrays["fault_detected_t"] = np.array([f["time_detected"] for f in faults if f["time_detected"] is not None])
    if helper is not None:
        helper.draw(arrays, out_dir)
    m = metrics(run, nominal, kinematics=kinematics, used_poses=used)
    rtf = _float(sim, "loop_rtf", "rtf")     # the whole run's, else the last status's
    if rtf is not None:
        m["loop"]["rtf"] = rtf
    missed = _float(sim, "republishes")   # states whose command did not come in time
    if missed is not None:
        m["loop"]["missed_steps"] = int(missed)
    if sim.get("mode") == "free_run":
        # state published -> its command back at the drive node, and what came too late
        for key in FREE_RUN_LOOP_KEYS:
            v = _float(sim, key)
            if v is not None:
                m["loop"][key] = int(v) if key in COUNT_KEYS else v
        if "deadline_misses" in m["loop"]:
            m["loop"]["missed_steps"] = m["loop"]["deadline_misses"]
    ctrl = _latest_diagnostics(bag, "controller_node: control")   # not its per-drive statuses
    for key, name in (("controller_step_us_p50", "compute_us_p50"), ("controller_step_us_p99", "compute_us_p99"),
                      ("controller_answer_us_p50", "answer_us_p50"), ("controller_answer_us_p99", "answer_us_p99"),
                      ("controller_answer_us_max", "answer_us_max"),
                      ("controller_answers_over_period", "answers_over_period"),
                      ("controller_watchdog_events", "watchdog_events")):
        v = _float(ctrl, name)
        if v is not None:
            m["loop"][key] = int(v) if key in COUNT_KEYS else v
    reasons = [reason for reason in (partial_reason, _unfinished_reason(bag)) if reason]
    data = {"scenario": scenario or settings.get("scenario", "unknown"),
            "strategy": strategy or settings.get("strategy", "unknown"),
            "mechanism": mech.name,
            "duration_s": float(run.t[-1] - run.t[0] + run.period) if run.t.size else 0.0,
            **m, "calibration": calibration_section(bag, run, settings, nominal),
            "faults": faults,
            "bag": str(bag_dir), "topics": bag.topics,
            "partial": bool(reasons), "partial_reason": "; ".join(reasons) if reasons else None,
            "bag_complete": not bag.bag_problem,
            "skipped_messages": bag.skipped.as_dict()}
    path = out_dir / "report.json"
    path.write_text(json.dumps(_clean(data), indent=2) + "\n")
    return Report(data=data, path=path, notes=_notes(bag)), arrays


def _unfinished_reason(bag: SuiteBag) -> str:
    if not bag.unfinished:
        return ""
    kept = bag.recovery.message_count if bag.recovery is not None else 0
    return f"bag {bag.bag_problem}; the report reads the {kept} message(s) of its complete chunks"


def _notes(bag: SuiteBag) -> list[str]:
    notes = []
    if bag.bag_problem:
        kept = bag.recovery.message_count if bag.recovery is not None else 0
        what = f"is {bag.bag_problem}" if bag.unfinished else f"has a {bag.bag_problem}"
        notes.append(f"bag {bag.path} {what}; reading the {kept} message(s) of its complete chunks from a "
                     f"recovered copy; the bag is unchanged (`crosshead bag recover {bag.path}` repairs it)")
    if bag.skipped.total:
        topics = ", ".join(f"{topic} {sum(reasons.values())}"
                           for topic, reasons in sorted(bag.skipped.by_topic.items()))
        notes.append(f"skipped {bag.skipped.total} malformed message(s): {topics}")
    return notes


def _latency_histogram(sim: dict[str, str]) -> np.ndarray:
    """A free-run drive node's state-to-command latency histogram (counts of 250 us bins
    from 0), or an empty array."""
    try:
        counts = np.array([int(n) for n in sim.get("latency_histogram", "").split()], dtype=int)
    except ValueError:
        return np.zeros(0, dtype=int)
    return counts if counts.size and (counts >= 0).all() else np.zeros(0, dtype=int)


def _figure_arrays(bag: SuiteBag, run: BagRun, kinematics: tuple[np.ndarray, np.ndarray],
                   sim: dict[str, str], mech: Mechanism, used: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """What the figures show, as ``report_figures.FIGURE_ARRAYS`` (``sim``: the drive node's
    last /diagnostics values, for a free run's latency histogram; ``used``: the FK poses of
    the encoders in use, ``metrics.fk_in_use``, whose error is the floor drawn; default the
    FK of every encoder)."""
    fk, internal = kinematics
    floor_fk = fk if used is None else used
    calibration = bag.calibration
    p, n = mech.num_parameters, mech.num_drives
    # the std devs of the lengths: every geometry field but the encoder offsets
    lengths = np.array([p + k * n + i for k, f in enumerate(mech.geometry_fields) if f != "encoder_offset"
                        for i in range(n)], dtype=int)
    std = (np.sqrt(np.mean(calibration.values[:, lengths] ** 2, axis=1)) if len(calibration)
           else np.zeros(0))
    return {"t": run.t, "pose": run.pose, "reference": run.reference,
            "floor": np.hypot(floor_fk[:, 0] - run.pose[:, 0], floor_fk[:, 1] - run.pose[:, 1]),
            "torques": run.torques, "internal": internal,
            "calibration_t": calibration.t if len(calibration) else np.zeros(0), "calibration_std": std,
            "latency_counts": _latency_histogram(sim),
            "task_names": np.array(mech.task_names), "task_units": np.array([c.unit for c in mech.task]),
            "effort_unit": np.array(mech.drive_units[2]), "drive_names": np.array(mech.drive_names)}


def write_figures(bag: SuiteBag, run: BagRun, nominal, out_dir: Path, *,
                  kinematics: tuple[np.ndarray, np.ndarray] | None = None) -> list[Path]:
    """Draw the PNG figures in this process (``report_figures.draw_figures``): report.png
    (path against reference, tracking errors, torques, internal torque) and, when the bag
    has calibration estimates, calibration.png (convergence).

    Args:
        kinematics: ``metrics.run_kinematics`` of the run when the caller has it already.
    """
    from .report_figures import draw_figures

    if kinematics is None:
        kinematics = run_kinematics(nominal, run.positions, run.torques)
    used = fk_in_use(nominal, run.positions, run.encoders_in_use, kinematics[0])
    return draw_figures(_figure_arrays(bag, run, kinematics, _latest_diagnostics(bag, "sim"), mechanism_of(nominal),
                                       used), out_dir)


class _FigureHelper:
    """The figures drawn by a helper process, ``python -m crosshead_bringup.report_figures``
    with this process's sys.path, started before the bag is read: matplotlib's import and the
    drawing, most of a report's time, then run on another core beside the rest of the report.
    When the helper cannot draw them the report draws them itself (:meth:`finish` says why).
    """

    def __init__(self):
        argv, env = module_command("crosshead_bringup.report_figures")
        self.job: Path | None = None
        try:
            self.process = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.PIPE, env=env)
            self.problem = ""
        except OSError as exc:
            self.process, self.problem = None, f"it did not start: {exc}"

    def draw(self, arrays: dict[str, np.ndarray], out_dir: Path) -> None:
        """Hand the arrays over: a pickle file the helper reads, so that nothing here waits."""
        if self.process is None:
            return
        handle, name = tempfile.mkstemp(prefix="crosshead-figures-", suffix=".pickle")
        self.job = Path(name)
        with os.fdopen(handle, "wb") as job:
            pickle.dump({"arrays": arrays, "out_dir": str(out_dir)}, job, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self.process.stdin.write(f"{name}\n".encode())
            self.process.stdin.flush()      # the helper reads one line; finish() closes the pipe
        except OSError as exc:          # it died already; finish() reports how
            self.problem = f"it did not take the figures: {exc}"

    def finish(self, timeout: float = FIGURE_TIMEOUT) -> str:
        """Wait for the helper: '' when it wrote the figures, else why not."""
        if self.process is None:
            return self.problem
        try:
            _, err = self.process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.close()
            return f"it did not finish within {timeout:g} s"
        finally:
            if self.job is not None:
                self.job.unlink(missing_ok=True)
        if self.process.returncode != 0:
            reason = err.decode(errors="replace").strip().splitlines()
            return self.problem or f"it exited with {self.process.returncode}: {reason[-1] if reason else ''}"
        return ""

    def close(self) -> None:
        """Stop the helper if it still runs (the report failed or gave up on it)."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        if self.job is not None:
            self.job.unlink(missing_ok=True)


def report_command(args) -> int:
    try:
        report = write_report(args.bag, args.out, scenario=args.scenario, strategy=args.strategy)
    except (BagDataError, OSError) as exc:
        print(f"crosshead report: {exc}", file=sys.stderr)
        return 1
    for note in report.notes:
        print(f"crosshead report: {note}", file=sys.stderr)
    print(report.summary())
    return 0
