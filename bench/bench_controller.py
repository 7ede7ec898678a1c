"""Compute time of one controller step per strategy: p50 and p99 [us] (prints, asserts nothing).

Each strategy runs the closed loop of the harness on the stadium reference (the planner's if
available, else a circle), and the controller's own per-step timing (estimation, reference,
law, redundancy resolution) is reported, plus the loop's real-time factor. Run with
OPENBLAS_NUM_THREADS=1 on an otherwise idle machine for comparable figures:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_controller.py [--period 0.002] [--duration 3]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
for sub in ("crosshead_model", "sim_node", "planner_node", "controller_node", "ros_ws/src/crosshead_bringup",
            "tests/controller"):
    sys.path.insert(0, str(ROOT / sub))

from crosshead_bringup.harness import run  # noqa: E402
from crosshead_controller.controller import ControllerSettings  # noqa: E402
from crosshead_model.plant import load_plant  # noqa: E402

STRATEGIES = ("pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque", "idc", "smc")


def reference(period: float):
    from controller_helpers import circle_trajectory, planned_scenario
    traj = planned_scenario("stadium", period=period)
    return traj if traj is not None else circle_trajectory(knot_period=period)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--period", type=float, default=0.002)
    p.add_argument("--duration", type=float, default=3.0, help="sim time per strategy [s]")
    p.add_argument("--strategies", default=",".join(STRATEGIES))
    p.add_argument("--redundancy", default="min_norm")
    args = p.parse_args(argv)
    plant = load_plant()
    traj = reference(args.period)
    run(plant, traj, ControllerSettings(strategy="idc"), period=args.period, duration=0.1)   # JIT warm-up
    print(f"controller step, Ts = {args.period} s, {args.duration} s of the stadium, redundancy {args.redundancy}")
    print(f"{'strategy':22s} {'p50 [us]':>9s} {'p99 [us]':>9s} {'max [us]':>9s} {'loop rtf':>9s}")
    for name in args.strategies.split(","):
        settings = ControllerSettings(strategy=name, redundancy=args.redundancy)
        result = run(plant, traj, settings, period=args.period, duration=args.duration)
        ok = result.compute_time[result.status == "ok"] * 1e6
        p50, p99 = np.percentile(ok, [50, 99])
        print(f"{name:22s} {p50:9.1f} {p99:9.1f} {ok.max():9.1f} {result.duration / result.wall_time:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
