"""The whole suite's speed against a baseline revision, both measured in this one run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_suite.py [--baseline REV] [--repeats N]

For the code of this checkout and of a baseline revision (checked out with `git worktree`
into a temporary folder and imported from there through PYTHONPATH, so that the same venv
runs both), it measures:

- `crosshead run` on stadium as five processes (sim, controller, planner, calibration,
  recorder) with idc and with gpc: the wall time from the command to the last figure (what
  `./run.sh` takes), the loop's real-time factor (`loop.rtf` of report.json), the
  controller step p50/p99 inside the suite;
- `crosshead run --single-process` (stadium, idc): the loop's real-time factor;
- that the tracking figures of both are the same.

Timings on this shared 2-core machine are noisy: each case runs --repeats times and the
median is printed, old and new side by side. Nothing is asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: main before the loop was made fast (the state of the suite when the work began).
DEFAULT_BASELINE = "8dc39e5"
PACKAGE_FOLDERS = ("crosshead_model", "crosshead_ros", "sim_node", "planner_node", "controller_node",
                   "calibration_node", "ros_ws/src/crosshead_bringup")


def _env(tree: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["AMENT_PREFIX_PATH"] = str(ROOT / ".venv")
    paths = [str(tree / f) for f in PACKAGE_FOLDERS if (tree / f).is_dir()]
    env["PYTHONPATH"] = os.pathsep.join(paths + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def _run(tree: Path, out: Path, *args: str) -> dict:
    """One `crosshead run` of the code in ``tree``: wall time, report figures, stderr."""
    cmd = [sys.executable, "-m", "crosshead_bringup.cli", "run", "--out", str(out), *args]
    start = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(tree), cwd=tree, timeout=600)
    wall = time.monotonic() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} in {tree} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    report = json.loads((out / "report.json").read_text())
    single = re.search(r"loop at ([0-9.]+)x real time", proc.stderr)
    return {"wall": wall, "rtf": report["loop"]["rtf"], "p50": report["loop"]["controller_step_us_p50"],
            "p99": report["loop"]["controller_step_us_p99"], "single_rtf": float(single.group(1)) if single else None,
            "e_xy_max": report["tracking"]["e_xy_max_mm"], "e_xy_rms": report["tracking"]["e_xy_rms_mm"]}


def _median(runs: list[dict], key: str) -> float:
    values = [r[key] for r in runs if r[key] is not None]
    return statistics.median(values) if values else float("nan")


CASES = {
    "processes, idc": ("--scenario", "stadium", "--strategy", "idc"),
    "processes, gpc": ("--scenario", "stadium", "--strategy", "gpc"),
    "single process, idc": ("--scenario", "stadium", "--strategy", "idc", "--single-process"),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", default=DEFAULT_BASELINE, help=f"git revision (default {DEFAULT_BASELINE})")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-suite-"))
    base = work / "baseline"
    subprocess.run(["git", "worktree", "add", "--detach", str(base), args.baseline], cwd=ROOT, check=True,
                   capture_output=True)
    try:
        trees = {"baseline": base, "now": ROOT}
        results: dict[str, dict[str, list[dict]]] = {case: {} for case in CASES}
        for k in range(args.repeats):           # interleaved: both see the same machine
            for case, case_args in CASES.items():
                for label, tree in trees.items():
                    out = work / f"{label}-{case.replace(', ', '-').replace(' ', '_')}-{k}"
                    results[case].setdefault(label, []).append(_run(tree, out, *case_args))
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        print(f"crosshead run on stadium, median of {args.repeats}; baseline {args.baseline}, "
              f"now {head.stdout.strip()}")
        print("\n| case | figure | baseline | now |")
        print("| --- | --- | --- | --- |")
        for case, by in results.items():
            old, new = by["baseline"], by["now"]
            rows = [("wall time, command to last figure [s]", "wall", "{:.1f}"),
                    ("loop real-time factor", "single_rtf" if "single" in case else "rtf", "{:.2f}"),
                    ("controller step p50 [us]", "p50", "{:.0f}"), ("controller step p99 [us]", "p99", "{:.0f}"),
                    ("e_xy max [mm]", "e_xy_max", "{:.6f}"), ("e_xy rms [mm]", "e_xy_rms", "{:.6f}")]
            for label, key, fmt in rows:
                print(f"| {case} | {label} | {fmt.format(_median(old, key))} | {fmt.format(_median(new, key))} |")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
