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
    """Run each strategy on the default plant of the scenario's mechanism; returns
    {strategy: (RunResult, metrics dict)}."""
    from crosshead_controller.controller import ControllerSettings
    from crosshead_model.mechanism import get_mechanism
    from crosshead_planner.scenarios import plan_scenario

    from .harness import run
    from .metrics import metrics
    from .suite import SCENARIOS

    settings = SCENARIOS[scenario]
    mech = get_mechanism(settings.mechanism)
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=settings.start_time,
                         **settings.planner)
    plant = mech.load_plant(None, seed=seed)
    out = {}
    for name in strategies:
        res = run(plant, plan.trajectory,
                  ControllerSettings.for_mechanism(mech, strategy=name, period=settings.period), duration=duration)
        out[name] = (res, metrics(res))
    return out


def _columns(results: dict) -> list[tuple[str, str, str]]:
    """COLUMNS with the third coordinate's error of the results' mechanism (e_psi or e_z)
    and its effort unit."""
    from crosshead_model.mechanism import mechanism_of

    from .metrics import third_axis
    res = next(iter(results.values()))[0]
    mech = mechanism_of(res.nominal)
    name, unit, _ = third_axis(mech)
    effort = mech.drive_units[2]
    out = []
    for label, sec, key in COLUMNS:
        if key == "e_psi_max_mrad":
            label, key = f"e_{name} max [{unit}]", f"e_{name}_max_{unit}"
        label = label.replace("[N m]", f"[{effort}]").replace("[N m/s]", f"[{effort}/s]")
        out.append((label, sec, key))
    return out


def write_comparison(results: dict, out_dir: Path, scenario: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    columns = _columns(results)
    header = ["strategy"] + [c[0] for c in columns]
    rows = [[name] + [m[sec][key] for _, sec, key in columns] for name, (_, m) in results.items()]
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
        axes[1].plot(res.t, res.torques[:, -1], lw=1, label=name)
    last = res.torques.shape[1]
    axes[0].set(xlabel="t [s]", ylabel="e_xy [mm]", title=f"tracking error on {scenario}")
    axes[1].set(xlabel="t [s]", ylabel=f"u_{last} [{columns[4][0].split('[')[1].rstrip(']')}]",
                title=f"effort of drive {last}")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png = out_dir / "comparison.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return [md_path, csv_path, png]


def compare_command(args) -> int:
    from crosshead_controller.strategy import strategy_names

    from .suite import resolve_scenario
    try:
        scenario = resolve_scenario(args.scenario, args.mechanism)
    except ValueError as exc:
        print(f"crosshead compare: {exc}", file=sys.stderr)
        return 2
    names = args.strategies or strategy_names()
    unknown = [n for n in names if n not in strategy_names()]
    if unknown:
        print(f"crosshead compare: unknown strategy {unknown[0]!r}; valid: {', '.join(strategy_names())}",
              file=sys.stderr)
        return 2
    out_dir = Path(args.out or f"runs/compare-{scenario}")
    results = compare(scenario, names, seed=args.seed, duration=args.duration)
    paths = write_comparison(results, out_dir, scenario)
    print(paths[0].read_text())
    print("written: " + ", ".join(str(p) for p in paths))
    return 0
