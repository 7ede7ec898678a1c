"""``crosshead compare``: several strategies on one scenario, in-process, side by side.

Each strategy runs the scenario through the closed-loop harness (plant, planner trajectory,
controller objects stepped in one loop, no ROS) on the same plant; the DESIGN §7 metrics of
each go into comparison.md, comparison.csv and comparison.png.
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

COLUMNS = (
    ("e_xy max [mm]", "tracking", "e_xy_max_mm"), ("e_xy rms [mm]", "tracking", "e_xy_rms_mm"),
    ("e_psi max [mrad]", "tracking", "e_psi_max_mrad"), ("kinematic floor [mm]", "tracking", "kinematic_floor_mm"),
    ("peak [N m]", "torque", "peak_Nm"), ("internal rms [N m]", "torque", "internal_rms_Nm"),
    ("saturated", "torque", "saturated_fraction"), ("TV [N m/s]", "torque", "tv_per_s"),
    ("step p50 [us]", "loop", "controller_step_us_p50"), ("step p99 [us]", "loop", "controller_step_us_p99"),
)


def compare(scenario: str, strategies: list[str], *, seed: int = 1, duration: float | None = None):
    """Run each strategy; returns {strategy: (RunResult, metrics dict)}."""
    from crosshead_model.plant import load_plant

    from .harness import run
    from .metrics import metrics
    from .suite import SCENARIOS

    settings = SCENARIOS[scenario]
    from crosshead_controller.controller import ControllerSettings
    from crosshead_planner.scenarios import plan_scenario
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=settings.start_time,
                         **settings.planner)
    plant = load_plant(seed=seed)
    out = {}
    for name in strategies:
        res = run(plant, plan.trajectory, ControllerSettings(strategy=name, period=settings.period),
                  duration=duration)
        out[name] = (res, metrics(res))
    return out


def write_comparison(results: dict, out_dir: Path, scenario: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    header = ["strategy"] + [c[0] for c in COLUMNS]
    rows = [[name] + [m[sec][key] for _, sec, key in COLUMNS] for name, (_, m) in results.items()]
    md = [f"# Strategies on `{scenario}`", "", "| " + " | ".join(header) + " |",
          "|" + "---|" * len(header)]
    for r in rows:
        md.append("| " + " | ".join([r[0]] + [f"{v:.4g}" for v in r[1:]]) + " |")
    md_path = out_dir / "comparison.md"
    md_path.write_text("\n".join(md) + "\n")
    csv_path = out_dir / "comparison.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, (res, _) in results.items():
        diff = res.pose - res.reference
        axes[0].plot(res.t, np.hypot(diff[:, 0], diff[:, 1]) * 1e3, lw=1, label=name)
        axes[1].plot(res.t, res.torques[:, 3], lw=1, label=name)
    axes[0].set(xlabel="t [s]", ylabel="e_xy [mm]", title=f"tracking error on {scenario}")
    axes[1].set(xlabel="t [s]", ylabel="u_4 [N m]", title="torque of drive 4")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png = out_dir / "comparison.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return [md_path, csv_path, png]


def compare_command(args) -> int:
    from crosshead_controller.strategy import strategy_names

    from .suite import SCENARIOS
    if args.scenario not in SCENARIOS:
        print(f"crosshead compare: unknown scenario {args.scenario!r}; valid: {', '.join(sorted(SCENARIOS))}",
              file=sys.stderr)
        return 2
    names = args.strategies or strategy_names()
    unknown = [n for n in names if n not in strategy_names()]
    if unknown:
        print(f"crosshead compare: unknown strategy {unknown[0]!r}; valid: {', '.join(strategy_names())}",
              file=sys.stderr)
        return 2
    out_dir = Path(args.out or f"runs/compare-{args.scenario}")
    results = compare(args.scenario, names, seed=args.seed, duration=args.duration)
    paths = write_comparison(results, out_dir, args.scenario)
    print(paths[0].read_text())
    print("written: " + ", ".join(str(p) for p in paths))
    return 0
