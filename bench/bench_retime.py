"""Re-timing after a drive torque fault on stadium_fast, whose speed the three drives left
cannot carry (20-30 N m against 15 N m): a table over drive x fault time x strategy (prints,
asserts nothing).

Each case runs the harness twice on the same faulty plant (a torque_loss, the drive free-
wheels): with the re-timing the planner node does (``crosshead_planner.retime``, the harness's
``retime_on_fault``) and without, the fault monitor on in both. Columns:

- detected [ms]: the declared fault's stamp minus the fault time; switch [ms]: the re-timed
  trajectory's start minus the detection (the planner learns of the fault when the controller
  reports it, once it told loss from gain);
- g: the time scale after the transition (1/g times slower), the transition's length and its
  peak effort against the limit (its first instants need what the old timing needed);
- e_xy max minus the kinematic floor [mm], with and without the re-timing, the peak torque
  after the transition and how the run ended (``ok`` or ``left the workspace``).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_retime.py [--strategies idc gpc] [--times 0.8 1.0]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
for sub in ("crosshead_model", "sim_node", "planner_node", "controller_node", "ros_ws/src/crosshead_bringup"):
    sys.path.insert(0, str(ROOT / sub))

from crosshead_bringup.harness import run  # noqa: E402
from crosshead_bringup.metrics import metrics  # noqa: E402
from crosshead_controller.controller import Controller, ControllerSettings  # noqa: E402
from crosshead_model.plant import load_plant  # noqa: E402
from crosshead_planner.scenarios import plan_scenario  # noqa: E402

#: The run's start time of ``crosshead run`` (lockstep), so the phases match a suite run.
START = 0.2


def case(trajectory, strategy: str, drive: int, fault_time: float) -> dict:
    plant = load_plant(faults=[{"drive": drive, "time": fault_time}])
    out: dict = {}
    for retime in (True, False):
        ctrl = Controller(plant.nominal, ControllerSettings(strategy=strategy))
        wall = time.perf_counter()
        result = run(plant, trajectory, ControllerSettings(strategy=strategy), controller=ctrl,
                     retime_on_fault=retime)
        wall = time.perf_counter() - wall
        tracking = metrics(result)["tracking"]
        over = tracking["e_xy_max_mm"] - tracking["kinematic_floor_mm"]
        if not retime:
            out["without"] = over
            continue
        declared = ctrl.faults[0] if ctrl.faults else None
        out.update(over=over, ended="ok" if result.error is None else "left the workspace", wall=wall,
                   declared=f"{declared.kind}@{declared.drive + 1}" if declared else "none",
                   delay=(declared.time - fault_time) * 1e3 if declared else np.nan)
        if result.retimed:
            r = result.retimed[0]
            after = result.t >= r.switch_time + r.transition
            out.update(switch=(r.switch_time - declared.time) * 1e3, g=r.time_scale, transition=r.transition * 1e3,
                       transition_peak=100 * r.transition_fraction,
                       peak_after=float(np.abs(result.torques[after]).max()) if after.any() else np.nan)
        else:
            out.update(switch=np.nan, g=1.0, transition=np.nan, transition_peak=np.nan,
                       peak_after=float(np.abs(result.torques).max()))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategies", nargs="+", default=["idc", "gpc"])
    parser.add_argument("--drives", nargs="+", type=int, default=[1, 2, 3, 4])
    parser.add_argument("--times", nargs="+", type=float, default=[0.8, 1.0, 1.2, 1.4])
    args = parser.parse_args()
    trajectory = plan_scenario("stadium_fast", period=0.002, start_time=START).trajectory
    print(f"stadium_fast from {START} s to {trajectory.end_time:.3f} s; torque_loss, the drive free-wheels\n")
    print("| strategy | drive | fault [s] | declared | detected [ms] | switch [ms] | g | transition [ms] "
          "| its peak [%] | e_xy - floor [mm] | without re-timing [mm] | peak after [N m] | ended |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    overs, withouts = [], []
    for strategy in args.strategies:
        for drive in args.drives:
            for fault_time in args.times:
                c = case(trajectory, strategy, drive, fault_time)
                overs.append(c["over"])
                withouts.append(c["without"])
                print(f"| {strategy} | {drive} | {fault_time:.2f} | {c['declared']} | {c['delay']:.0f} "
                      f"| {c['switch']:.0f} | {c['g']:.2f} | {c['transition']:.0f} | {c['transition_peak']:.0f} "
                      f"| {c['over']:.3f} | {c['without']:.3f} | {c['peak_after']:.1f} | {c['ended']} |",
                      flush=True)
    print(f"\ne_xy max - floor [mm]: median {np.median(overs):.3f}, worst {np.max(overs):.3f} with the re-timing; "
          f"median {np.median(withouts):.3f}, worst {np.max(withouts):.3f} without")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
