"""Every way out of `crosshead run` stops every child it started, says which child died and
why, and exits with the documented code (README "Exit codes"):

- a child that dies during the run (killed by a signal), or fails at start-up (exit code 2):
  exit 1, the child named with how it ended;
- the recorder killed during the run: the bag is recovered and a report marked partial is
  still written, exit 1;
- SIGINT (Ctrl-C): exit 130; SIGTERM to the CLI: exit 143;
- the CLI itself killed with SIGKILL: the children get SIGTERM from the kernel and end;
- an exception inside the CLI: every child is stopped.

After each, no process of that run remains (the command lines of a run's nodes hold the
path of its params file, which is unique to the run).
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

VENV_BIN = Path(sys.executable).parent


def _env():
    return dict(os.environ, AMENT_PREFIX_PATH=str(Path(sys.prefix)))


class _Run:
    """A `crosshead run` process whose error output (progress lines among it) is collected
    as it comes."""

    def __init__(self, out: Path, *args: str):
        cmd = [str(VENV_BIN / "crosshead"), "run", "--duration", "6", "--out", str(out), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=_env())
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stderr), daemon=True)
        self._reader.start()

    def err(self) -> str:
        return "".join(self.lines)

    def finish(self, timeout: float = 120.0) -> str:
        try:
            self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._reader.join(10.0)
        return self.err()


def _start_run(out: Path, *args: str) -> _Run:
    return _Run(out, *args)


def _run_processes(out: Path) -> list[psutil.Process]:
    """The node processes of the run in `out` that still run."""
    marker = str(out / "params.yaml")
    found = []
    for proc in psutil.process_iter(["cmdline"]):
        try:
            if marker in " ".join(proc.info["cmdline"] or ()) and proc.status() != psutil.STATUS_ZOMBIE:
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def _pid_of(out: Path, executable: str, timeout: float = 90.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for proc in _run_processes(out):
            if any(part.endswith(executable) for part in proc.cmdline()[:2]):
                return proc.pid
        time.sleep(0.2)
    raise AssertionError(f"{executable} of {out} did not start")


def _wait_until_looping(run: _Run, timeout: float = 120.0) -> None:
    """Until the loop has run a fifth of the run (the CLI's progress lines say so)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert run.proc.poll() is None, run.err()
        if any(line.lstrip().startswith("20 %") for line in run.lines):
            return
        time.sleep(0.1)
    raise AssertionError(f"the run did not start its loop: {run.err()}")


def _assert_nothing_left(out: Path, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while _run_processes(out) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [" ".join(p.cmdline())[:120] for p in _run_processes(out)]
    assert not left, f"processes of the run still running: {left}"


def _assert_pinned_as_planned(out: Path) -> None:
    """Every thread of every node runs on the CPUs run.yaml gives it."""
    import yaml
    plan = yaml.safe_load((out / "run.yaml").read_text())["cpus"]
    if len(os.sched_getaffinity(0)) < 2:
        assert plan == {}
        return
    for name in ("sim_node", "controller_node", "planner_node", "recorder_node"):
        pid = _pid_of(out, name)
        threads = [int(tid) for tid in os.listdir(f"/proc/{pid}/task")]
        assert len(threads) > 1                 # DDS threads started after the pinning
        for tid in threads:
            assert os.sched_getaffinity(tid) == set(plan[name]), name
    assert set(plan["sim_node"]) == set(plan["controller_node"])
    assert not set(plan["sim_node"]) & set(plan["recorder_node"])


@pytest.mark.slow
def test_a_child_killed_during_the_run_is_named_and_every_other_child_stops(tmp_path):
    out = tmp_path / "run"
    run = _start_run(out, "--no-calibration")
    try:
        _wait_until_looping(run)
        os.kill(_pid_of(out, "planner_node"), signal.SIGKILL)
    finally:
        err = run.finish()
    assert run.proc.returncode == 1, err
    assert "planner_node stopped (killed by signal SIGKILL)" in err
    _assert_nothing_left(out)


@pytest.mark.slow
def test_sigterm_to_the_cli_stops_every_child_and_exits_143(tmp_path):
    out = tmp_path / "run"
    run = _start_run(out, "--no-calibration")
    try:
        _wait_until_looping(run)
        _assert_pinned_as_planned(out)
        run.proc.send_signal(signal.SIGTERM)
    finally:
        err = run.finish()
    assert run.proc.returncode == 143, err
    assert "terminated" in err
    _assert_nothing_left(out)
    assert (out / "bag" / "metadata.yaml").exists()           # the recorder closed its bag


@pytest.mark.slow
def test_a_killed_cli_takes_its_children_with_it(tmp_path):
    out = tmp_path / "run"
    run = _start_run(out, "--no-calibration")
    try:
        _wait_until_looping(run)
        assert _run_processes(out)
        run.proc.kill()                 # no clean-up of its own: the kernel's parent-death signal
        run.finish()
        _assert_nothing_left(out, timeout=30.0)
    finally:
        run.finish()


@pytest.mark.slow
def test_a_killed_recorder_gives_a_recovered_bag_and_a_partial_report(tmp_path):
    out = tmp_path / "run"
    run = _start_run(out, "--no-calibration")
    try:
        _wait_until_looping(run)
        time.sleep(1.5)                 # past the recorder's first flush of the loop's messages
        os.kill(_pid_of(out, "recorder_node"), signal.SIGKILL)
    finally:
        err = run.finish()
    assert run.proc.returncode == 1, err
    assert "recorder_node stopped (killed by signal SIGKILL)" in err
    _assert_nothing_left(out)
    report = json.loads((out / "report.json").read_text())
    assert report["partial"] is True and "recorder_node" in report["partial_reason"]
    assert report["tracking"]["e_xy_max_mm"] is not None
    from rosbags.rosbag2 import Reader
    with Reader(out / "bag") as reader:        # the recovered bag opens in a strict reader
        assert reader.message_count > 100


def test_an_exception_inside_the_cli_stops_every_child(tmp_path, monkeypatch, capsys):
    """In-process: the monitor fails a few spins into the run; the CLI stops every child."""
    from crosshead_bringup import run as run_module
    from crosshead_bringup.cli import build_parser

    calls = {"n": 0}
    real_spin = run_module._ClockMonitor.spin

    def failing_spin(self, seconds):
        calls["n"] += 1
        if calls["n"] == 40:            # a few seconds in: nodes started, loop starting
            raise OSError("monitor failure injected by the test")
        return real_spin(self, seconds)

    monkeypatch.setattr(run_module._ClockMonitor, "spin", failing_spin)
    out = tmp_path / "run"
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(Path(sys.prefix)))
    args = build_parser().parse_args(["run", "--duration", "6", "--no-calibration", "--out", str(out)])
    status = run_module.run_suite(args)
    err = capsys.readouterr().err
    assert status == 1
    assert "internal error (OSError: monitor failure injected by the test)" in err
    _assert_nothing_left(out)
