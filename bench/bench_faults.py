"""Fault detection, isolation and accommodation on stadium: one table over fault kind x drive x
fault time x strategy (prints, asserts nothing).

Each case runs the closed loop of the harness twice on the same faulty plant: with the fault
monitor (``fault_detection`` on) and without it, for comparison. Columns:

- delay [ms]: the first declared fault's stamp minus the fault's start. For a drive fault the
  start is the first step at or after the fault time at which that drive's command is
  |u| >= ``DRIVE_VISIBLE`` (a drive with no command loses nothing yet); for an encoder fault
  it is the fault time. Negative: declared before it (a false alarm).
- isolation: the first declared fault's drive and kind against the injected ones: right,
  wrong (what was declared) or none. A ``locked`` drive is right when its drive is the first
  named and is declared ``locked`` (first as a torque loss or gain and then locked counts).
- e_xy max, the kinematic floor of metrics() (FK of all four encoders, so for an encoder fault
  it carries the fault), floor3 (encoder faults: FK of the three good encoders with the
  nominal model), e_xy max minus each floor [mm], peak torque [N m], how the run ended (the
  controller's last status, or ``stopped``: the platform left the workspace) and every fault
  the monitor declared.

A second table for the locked drives (with the monitor): the delay to the ``locked``
declaration, how far the platform went after it (the largest xy distance from its true pose
at the declaration [mm], and psi [mrad]), the peak torque after it [N m], the final hold
error (true pose minus the held pose, xy [mm] and psi [mrad]; the estimate's part of it, the
estimated minus the held pose, after the slash) and whether the platform stayed within the
soft workspace.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_faults.py [--quick] [--strategies idc gpc]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
for sub in ("crosshead_model", "sim_node", "planner_node", "controller_node", "ros_ws/src/crosshead_bringup"):
    sys.path.insert(0, str(ROOT / sub))

from crosshead_bringup.harness import run  # noqa: E402
from crosshead_bringup.metrics import metrics  # noqa: E402
from crosshead_controller.controller import Controller, ControllerSettings  # noqa: E402
from crosshead_controller.estimator import StateEstimator  # noqa: E402
from crosshead_model.errors import CrossheadError  # noqa: E402
from crosshead_model.plant import load_plant  # noqa: E402
from crosshead_planner.scenarios import plan_scenario  # noqa: E402

#: kind -> extra plant-file fields (value, duration); sized to be a few encoder counts or a
#: clear share of the drive's torque, i.e. what the monitor is meant to catch.
KINDS: dict[str, dict] = {
    "torque_loss": {},
    "torque_gain": {"value": 0.5},
    "locked": {},
    "encoder_freeze": {},
    "encoder_jump": {"value": 1e-3},
    "encoder_noise": {"value": 5e-4, "duration": 0.3},
    "encoder_dropout": {"duration": 0.1},
}
DRIVE_FAULTS = ("torque_loss", "torque_gain", "locked")
#: A drive fault only shows once the drive is asked for torque [N m].
DRIVE_VISIBLE = 0.3


def fault_start(result, kind: str, drive: int, time: float) -> float:
    """When the fault can first be seen [s] (NaN: a drive fault whose drive is never asked)."""
    if kind not in DRIVE_FAULTS:
        return time
    after = result.t >= time - 1e-9
    seen = after & (np.abs(result.torques[:, drive - 1]) >= DRIVE_VISIBLE)
    return float(result.t[np.argmax(seen)]) if seen.any() else math.nan


def floor_without(result, drive: int) -> float:
    """Kinematic floor [mm] of the three encoders other than ``drive`` (1-based): the
    estimator's missing-reading path, the faulty column NaN for the whole run."""
    est = StateEstimator(result.nominal, velocity_source="differenced")
    phi = np.array(result.positions, dtype=float)
    phi[:, drive - 1] = np.nan
    err = np.full(result.steps, np.nan)
    for k, (stamp, row) in enumerate(zip(result.t, phi)):
        try:
            pose = est.update(float(stamp), row).pose
        except CrossheadError:
            est.reset()
            continue
        err[k] = math.hypot(pose[0] - result.pose[k, 0], pose[1] - result.pose[k, 1])
    return float(np.nanmax(err)) * 1e3 if np.isfinite(err).any() else math.nan


def isolation(faults, kind: str, drive: int) -> str:
    if not faults:
        return "none"
    f = faults[0].as_dict()
    if kind == "locked" and f["drive"] == drive:
        kinds = [x.kind for x in faults if x.drive == drive - 1]
        return "right" if "locked" in kinds else f"wrong: {'+'.join(kinds)} d{drive}"
    if f["drive"] == drive and f["kind"] == kind:
        return "right"
    return f"wrong: {f['kind']} d{f['drive']}"


def locked_figures(result, ctrl, start: float) -> dict:
    """The stop after a ``locked`` declaration (empty when there was none)."""
    lock = next((f for f in ctrl.faults if f.kind == "locked"), None)
    if lock is None or ctrl.locked_stop is None:
        return {}
    k = int(np.searchsorted(result.t, lock.time - 1e-9))
    after = result.pose[k:]
    held = ctrl.locked_stop.positions[-1]
    lower, upper = ctrl.settings.workspace_lower, ctrl.settings.workspace_upper
    return {
        "delay": (lock.time - start) * 1e3 if np.isfinite(start) else math.nan,
        "moved": float(np.max(np.hypot(*(after[:, :2] - after[0, :2]).T))) * 1e3,
        "turned": float(np.max(np.abs(after[:, 2] - after[0, 2]))) * 1e3,
        "peak": float(np.max(np.abs(result.torques[k:]))),
        "hold_xy": math.hypot(*(result.pose[-1, :2] - held[:2])) * 1e3,
        "hold_psi": abs(result.pose[-1, 2] - held[2]) * 1e3,
        "est_xy": math.hypot(*(result.estimated_pose[-1, :2] - held[:2])) * 1e3,
        "est_psi": abs(result.estimated_pose[-1, 2] - held[2]) * 1e3,
        "inside": bool(np.all((result.pose >= lower) & (result.pose <= upper))) and result.error is None,
    }


def declared(faults) -> str:
    """Every declared fault, in order: kind, drive (1-based, 0: none) and stamp [s]."""
    items = (x.as_dict() for x in faults)
    return ", ".join(f"{f['kind']} d{f['drive']} @{f['time_detected']:.3f}" for f in items) or "-"


def one_case(traj, seed, strategy, kind, drive, time, duration) -> list[dict]:
    entry = {"kind": kind, "drive": drive, "time": time, **KINDS[kind]}
    plant = load_plant(seed=seed, faults=[entry])
    rows = []
    for monitor in (True, False):
        settings = ControllerSettings(strategy=strategy, fault_detection=monitor)
        ctrl = Controller(plant.nominal, settings)
        result = run(plant, traj, settings, controller=ctrl, duration=duration)
        met = metrics(result)
        faults = ctrl.faults
        start = fault_start(result, kind, drive, time)
        # per run: the platform's path, and so the three encoders' FK error, differs with the monitor
        floor3 = None if kind in DRIVE_FAULTS else floor_without(result, drive)
        delay = (faults[0].time - start) * 1e3 if faults and np.isfinite(start) else math.nan
        e_xy, floor = met["tracking"]["e_xy_max_mm"], met["tracking"]["kinematic_floor_mm"]
        rows.append({
            "strategy": strategy, "kind": kind, "drive": drive, "time": time, "monitor": monitor,
            "delay": delay if monitor else None, "isolation": isolation(faults, kind, drive) if monitor else "-",
            "e_xy": e_xy, "floor": floor, "floor3": floor3, "excess": e_xy - floor,
            "excess3": None if floor3 is None else e_xy - floor3, "declared": declared(faults),
            "peak": met["torque"]["peak_Nm"], "error": result.error,
            "status": "stopped" if result.error else str(result.status[-1]),
            "locked": locked_figures(result, ctrl, start) if monitor and kind == "locked" else {},
        })
    return rows


def fmt(x, spec="8.3f", width=8) -> str:
    if x is None:
        return "-".rjust(width)
    if isinstance(x, float) and not np.isfinite(x):
        return "n/a".rjust(width)
    return format(x, spec)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--strategies", nargs="+", default=["idc", "gpc"])
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    p.add_argument("--drives", nargs="+", type=int, default=[1, 2, 3, 4], help="1-based, as in plant files")
    p.add_argument("--times", nargs="+", type=float, default=[1.0, 2.0], help="fault start [s]")
    p.add_argument("--seed", type=int, default=1, help="plant seed")
    p.add_argument("--period", type=float, default=0.002)
    p.add_argument("--duration", type=float, default=None, help="sim time per run [s] (default: stadium + 0.2 s)")
    p.add_argument("--quick", action="store_true", help="one drive, one time, one strategy (the first of each)")
    args = p.parse_args(argv)
    if args.quick:
        args.strategies, args.drives, args.times = args.strategies[:1], args.drives[:1], args.times[:1]
    traj = plan_scenario("stadium", period=args.period, start_time=0.2).trajectory
    print(f"faults on stadium, plant seed {args.seed}, Ts = {args.period} s; delay from the first step at or after "
          f"the fault time with |u_drive| >= {DRIVE_VISIBLE} N m (drive faults) or from the fault time (encoder)")
    print()
    print("| strategy | fault | drive | t [s] | monitor | delay [ms] | isolation | e_xy max [mm] | floor [mm] "
          "| floor3 [mm] | e_xy - floor [mm] | e_xy - floor3 [mm] | peak [N m] | end | declared |")
    print("|---|---|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---|---|")
    locked = []
    for strategy in args.strategies:
        for kind in args.kinds:
            for drive in args.drives:
                for time in args.times:
                    for r in one_case(traj, args.seed, strategy, kind, drive, time, args.duration):
                        if kind == "locked" and r["monitor"]:
                            locked.append(r)
                        print(f"| {r['strategy']} | {r['kind']} | {r['drive']} | {r['time']:.1f} "
                              f"| {'on' if r['monitor'] else 'off'} | {fmt(r['delay'], '.0f', 1)} "
                              f"| {r['isolation']} | {fmt(r['e_xy'], '.3f', 1)} | {fmt(r['floor'], '.3f', 1)} "
                              f"| {fmt(r['floor3'], '.3f', 1)} | {fmt(r['excess'], '+.3f', 1)} "
                              f"| {fmt(r['excess3'], '+.3f', 1)} | {fmt(r['peak'], '.3f', 1)} | {r['status']} "
                              f"| {r['declared'] if r['monitor'] else '-'} |", flush=True)
    if locked:
        print()
        print("| strategy | drive | t [s] | declared | delay to locked [ms] | moved after [mm] | turned after [mrad] "
              "| peak after [N m] | hold error xy [mm] (estimate) | hold error psi [mrad] (estimate) | in workspace |")
        print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---|")
        for r in locked:
            f = r["locked"]
            if not f:
                print(f"| {r['strategy']} | {r['drive']} | {r['time']:.1f} | {r['declared']} | no stop "
                      "|  |  |  |  |  |  |")
                continue
            print(f"| {r['strategy']} | {r['drive']} | {r['time']:.1f} | {r['declared']} | {fmt(f['delay'], '.0f', 1)} "
                  f"| {f['moved']:.2f} | {f['turned']:.1f} | {f['peak']:.2f} | {f['hold_xy']:.3f} ({f['est_xy']:.3f}) "
                  f"| {f['hold_psi']:.2f} ({f['est_psi']:.2f}) | {'yes' if f['inside'] else 'no'} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
