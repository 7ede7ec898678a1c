"""Compute time of one controller step per strategy: p50 and p99 [us] (prints, asserts nothing).

Each strategy runs the closed loop of the harness on the stadium reference (the planner's if
available, else a circle), and the controller's own per-step timing (estimation, reference,
law, redundancy resolution) is reported, plus the loop's real-time factor. Run with
OPENBLAS_NUM_THREADS=1 on an otherwise idle machine for comparable figures:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_controller.py [--period 0.002] [--duration 3]

``--fighting-png PATH`` also draws the standstill fighting of paper 001 Figs. 5 and 8
(internal torque of pid_joint against pid_joint_projected on the default plant).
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
    p.add_argument("--fighting-png", default=None, help="also plot the standstill fighting to this PNG")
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
    if args.fighting_png:
        plot_fighting(plant, args.fighting_png)
    return 0


def plot_fighting(plant, path: str, duration: float = 16.0) -> None:
    """Internal torque and drive torques at standstill, pid_joint vs pid_joint_projected."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crosshead_bringup.metrics import fk_poses, internal_torques
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110, sharey=True)
    for ax, name in zip(axes, ("pid_joint", "pid_joint_projected")):
        r = run(plant, None, ControllerSettings(strategy=name), duration=duration)
        internal = internal_torques(r.nominal, fk_poses(r.nominal, r.positions), r.torques)
        for i in range(4):
            ax.plot(r.t, r.torques[:, i], lw=1.0, label=f"u{i + 1}")
        ax.plot(r.t, internal, "k--", lw=1.2, label="|(I - J J+) u|")
        ax.set_title(f"{name} at standstill, default plant", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("torque [N m]")
    axes[1].legend(fontsize=8, loc="center right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
