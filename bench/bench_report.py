"""Where the time of ``crosshead report`` goes, phase by phase, for one or more bags.

For each bag it prints, in milliseconds:

- ``cli``: ``crosshead report BAG`` as a fresh process, wall clock from start to exit;
- the imports a fresh process pays (each in its own fresh interpreter, cumulative: the
  report module, matplotlib.pyplot, rosbags, the calibration scoring module);
- ``in-process``: ``write_report`` as a whole in a process that has done what ``crosshead
  run`` does before it reports (imported the suite, planned the scenario, looked up the
  strategy), cold (its first report); then, in another such process, its phases one by one:
  the bag read, the run's steps, the kinematics (where the report computes them once), the
  metrics, the calibration section, matplotlib's import, the figures drawn in that process,
  and ``write_report`` once more, warm.

The bags are ``crosshead run`` output folders (``run.yaml`` beside ``bag/``) or bag folders.
Asserts nothing; the figures depend on the machine and its load.

Run: OPENBLAS_NUM_THREADS=1 AMENT_PREFIX_PATH=$PWD/.venv .venv/bin/python bench/bench_report.py RUN_DIR [RUN_DIR ...]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]

IMPORTS = ("crosshead_bringup.report", "matplotlib.pyplot", "rosbags.highlevel", "crosshead_calibration.scoring")


def _bag_dir(path: Path) -> Path:
    return path / "bag" if (path / "bag").is_dir() else path


def _fresh(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                          env=os.environ).stdout


def cli_ms(bag: Path, repeats: int) -> list[float]:
    """Wall time of ``crosshead report BAG`` as a fresh process [ms], once per repeat."""
    exe = Path(sys.executable).with_name("crosshead")
    times = []
    with tempfile.TemporaryDirectory(prefix="bench-report-") as out:
        for _ in range(repeats):
            start = time.perf_counter()
            subprocess.run([str(exe), "report", str(bag), "--out", out], check=True, capture_output=True,
                           env=os.environ)
            times.append((time.perf_counter() - start) * 1e3)
    return times


def import_ms() -> dict[str, float]:
    """Cumulative import time of each module in a fresh interpreter [ms]."""
    out = {}
    for name in IMPORTS:
        code = (f"import time; s = time.perf_counter(); import {name}; "
                f"print((time.perf_counter() - s) * 1e3)")
        out[name] = float(_fresh(code))
    return out


_PHASES = r'''
import json, sys, tempfile, time
from pathlib import Path
clock = time.perf_counter
marks = {}
s = clock()
from crosshead_bringup import run as run_module
from crosshead_bringup.suite import SCENARIOS
settings = SCENARIOS["stadium"]
run_module._check_strategy(settings.strategy)
run_module.planned_duration(settings)
marks["suite (what crosshead run does first)"] = clock() - s
bag_dir = Path(sys.argv[1])
s = clock()
from crosshead_bringup import report
marks["import report"] = clock() - s
s = clock()
run_settings = report._run_settings(bag_dir)
nominal = report.load_robot(run_settings.get("robot_file") or None)
marks["run.yaml and robot"] = clock() - s
s = clock()
bag = report.read_suite_bag(bag_dir)
marks["read bag"] = clock() - s
s = clock()
end = run_settings.get("duration_s")
run = report.bag_run(bag, nominal, float(end) if end is not None else None)
marks["steps (bag_run)"] = clock() - s
kinematics = None
if hasattr(report, "run_kinematics"):    # FK and internal torque once, for metrics and figures
    s = clock()
    kinematics = report.run_kinematics(nominal, run.positions, run.torques)
    marks["kinematics (FK, internal torque)"] = clock() - s
s = clock()
if kinematics is None:
    report.metrics(run, nominal)
else:
    report.metrics(run, nominal, kinematics=kinematics)
marks["metrics"] = clock() - s
s = clock()
report.calibration_section(bag, run, run_settings, nominal)
marks["calibration section"] = clock() - s
s = clock()
import matplotlib
matplotlib.use("Agg")
import matplotlib.backends.backend_agg, matplotlib.figure, matplotlib.pyplot
marks["import matplotlib"] = clock() - s
with tempfile.TemporaryDirectory() as out:
    s = clock()
    if kinematics is None:
        report.write_figures(bag, run, nominal, Path(out))
    else:
        report.write_figures(bag, run, nominal, Path(out), kinematics=kinematics)
    marks["figures, drawn in this process"] = clock() - s
with tempfile.TemporaryDirectory() as out:
    s = clock()
    report.write_report(bag_dir, out)
    marks["write_report, warm"] = clock() - s
print(json.dumps({k: v * 1e3 for k, v in marks.items()}))
'''

_COLD = r'''
import json, sys, tempfile, time
from pathlib import Path
from crosshead_bringup import run as run_module
from crosshead_bringup.suite import SCENARIOS
settings = SCENARIOS["stadium"]
run_module._check_strategy(settings.strategy)
run_module.planned_duration(settings)
with tempfile.TemporaryDirectory() as out:
    s = time.perf_counter()
    from crosshead_bringup.report import write_report
    write_report(Path(sys.argv[1]), out)
    cold = time.perf_counter() - s
print(json.dumps({"write_report, cold (import included)": cold * 1e3}))
'''


def phases_ms(bag: Path) -> dict[str, float]:
    """The in-process phases [ms], measured in a fresh process that imported the suite first."""
    env = dict(os.environ)
    out = {}
    for code in (_COLD, _PHASES):
        res = subprocess.run([sys.executable, "-c", code, str(bag)], check=True, capture_output=True,
                             text=True, env=env)
        out.update(json.loads(res.stdout.strip().splitlines()[-1]))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="crosshead run output folders or bag folders")
    parser.add_argument("--repeats", type=int, default=3, help="fresh CLI processes per bag (default 3)")
    args = parser.parse_args(argv)
    print("| import (fresh interpreter) | ms |\n| --- | ---: |")
    for name, ms in import_ms().items():
        print(f"| {name} | {ms:.0f} |")
    for run in args.runs:
        bag = _bag_dir(run)
        print(f"\n### {run}\n")
        print("| phase | ms |\n| --- | ---: |")
        for name, ms in phases_ms(bag).items():
            print(f"| {name} | {ms:.0f} |")
        times = cli_ms(bag, args.repeats)
        print(f"| crosshead report BAG, fresh process (best of {len(times)}) | {min(times):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
