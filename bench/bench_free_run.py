"""The suite in free-run at real time, Ts = 2 ms, for each strategy: how the loop holds up.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_free_run.py [--duration 60] [--strategies idc gpc ...]

For each strategy, one ``crosshead run --mode free_run`` (stadium, ``--laps`` to fill
``--duration`` s of sim time, four processes without the calibration, pinned as by default) and, from
its report.json, the loop's figures: state-to-command latency at the drive node (p50, p99,
max), deadline misses (commands that came after the sim had integrated the next step with
an older one, or never), watchdog trips, overrun steps (skipped to catch up), the drive
node's timer tick interval (p99), the controller's compute time and its state-to-command
answer time (p99), and the tracking (e_xy max against the kinematic floor, saturated steps).

Asserts nothing: the figures depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: One more lap of stadium takes about 1.36 s of sim time (two laps with the ramps: 3.78 s).
LAP_SECONDS = 1.36


def _run(out: Path, strategy: str, duration: float) -> dict:
    laps = max(2, round(duration / LAP_SECONDS))
    cmd = [str(Path(sys.executable).with_name("crosshead")), "run", "--mode", "free_run", "--strategy", strategy,
           "--no-calibration", "--laps", str(laps), "--out", str(out)]
    env = dict(os.environ, AMENT_PREFIX_PATH=str(ROOT / ".venv"))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=duration * 3 + 120)
    if proc.returncode != 0:
        raise RuntimeError(f"{strategy}: crosshead run failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return json.loads((out / "report.json").read_text())


def main() -> int:
    from crosshead_controller.strategy import strategy_names

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="sim time of the moving part [s] (default 60)")
    parser.add_argument("--strategies", nargs="+", default=None, help="default: every registered strategy")
    args = parser.parse_args()
    strategies = args.strategies or strategy_names()
    print(f"free run at real time, Ts = 2 ms, stadium for {args.duration:.0f} s of sim time, per strategy\n")
    print("| strategy | latency p50 / p99 / max [us] | deadline misses | watchdog trips | overrun steps "
          "| tick p99 [us] | compute p99 [us] | answer p99 [us] | e_xy max - floor [mm] | saturated |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory(prefix="bench-free-run-") as work:
        for strategy in strategies:
            r = _run(Path(work) / strategy, strategy, args.duration)
            lp, tr = r["loop"], r["tracking"]
            steps = lp.get("answered_on_time", 0) + lp.get("answered_late", 0) + lp.get("unanswered", 0)
            misses = lp.get("deadline_misses", 0)
            print(f"| {strategy} | {lp['latency_us_p50']:.0f} / {lp['latency_us_p99']:.0f} / "
                  f"{lp['latency_us_max']:.0f} | {misses} of {steps} ({100 * misses / max(steps, 1):.2f} %) "
                  f"| {lp.get('watchdog_trips', 0)} | {lp.get('overrun_steps', 0)} "
                  f"| {lp.get('tick_interval_us_p99', float('nan')):.0f} | {lp['controller_step_us_p99']:.0f} "
                  f"| {lp.get('controller_answer_us_p99', float('nan')):.0f} "
                  f"| {tr['e_xy_max_mm'] - tr['kinematic_floor_mm']:+.4f} "
                  f"| {100 * r['torque']['saturated_fraction']:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
