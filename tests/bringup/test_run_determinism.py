"""Same inputs, same run: two `crosshead run`s of the calibration_legacy scenario with the
calibration applied during the run give the same report.json, tracking and calibration,
bit for bit; in processes (once with the machine loaded by another process) and in a single
process. Everything that acts on the loop acts on sim time: the calibration solves every so
many seconds of sample stamps, applies at a sim time, and solves once more with every
sample at the end."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

VENV_BIN = Path(sys.executable).parent
#: Long enough for the estimate to converge and be applied during the run (adopted at the
#: 14 s batch of the default plant, applied from 15 s).
DURATION = "18"


def _run(out: Path, *extra: str) -> dict:
    cmd = [str(VENV_BIN / "crosshead"), "run", "--scenario", "calibration_legacy", "--duration", DURATION,
           "--seed", "1", "--out", str(out), *extra]
    env = dict(os.environ, AMENT_PREFIX_PATH=str(Path(sys.prefix)))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    log = (out / "logs" / "calibration_node.log").read_text() if (out / "logs" / "calibration_node.log").exists() \
        else proc.stderr
    applied = [float(t) for t in re.findall(r"applying calibrated geometry from t = ([0-9.]+)", log)]
    return {"tracking": report["tracking"], "torque": report["torque"], "calibration": report["calibration"],
            "applied_at": applied}


def _load():
    """Another process keeping one core busy."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_identical_runs_give_the_same_report_in_processes_also_under_load(tmp_path):
    first = _run(tmp_path / "first")
    hog = _load()
    try:
        second = _run(tmp_path / "second")
    finally:
        hog.kill()
        hog.wait()
    # a calibration applied during the run, so that it changed the tracking from then on
    assert first["applied_at"] and first["applied_at"][0] < float(DURATION) - 1.0, first["applied_at"]
    assert first == second


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_identical_single_process_runs_give_the_same_report(tmp_path):
    first = _run(tmp_path / "first", "--single-process")
    second = _run(tmp_path / "second", "--single-process")
    assert first == second
