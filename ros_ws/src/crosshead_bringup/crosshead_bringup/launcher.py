"""Start the suite's nodes as child processes, watch them, and stop them cleanly.

What ``ros2 launch`` does for the suite, for machines without the launch system: every node
runs in its own process on a private ROS domain with discovery limited to this machine;
their output goes to one log file each; if a child dies the run stops and says which one
and why (its exit code and the last lines of its log); stopping sends SIGINT in reverse
start order (so the recorder, started first, closes the bag last), then SIGTERM and SIGKILL
to whatever does not stop in time.
"""
from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

#: Fast DDS derives its ports from the domain id; keep within the range valid on Linux.
DOMAIN_ID_RANGE = (0, 101)


@dataclass(frozen=True)
class NodeSpec:
    """One node of the suite: the package, executable and module that runs it."""

    name: str
    package: str
    executable: str
    module: str


def find_executable(spec: NodeSpec) -> list[str]:
    """The command that starts a node: the console script of this environment, else the
    colcon install (``<prefix>/lib/<pkg>/<exe>``), else ``python -m <module>``."""
    beside = Path(sys.executable).parent / spec.executable
    if beside.is_file() and os.access(beside, os.X_OK):
        return [str(beside)]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
        try:
            candidate = Path(get_package_prefix(spec.package)) / "lib" / spec.package / spec.executable
            if candidate.is_file() and os.access(candidate, os.X_OK):
                return [str(candidate)]
        except (PackageNotFoundError, ValueError, KeyError, LookupError):
            pass
    except ImportError:
        pass
    on_path = shutil.which(spec.executable)
    if on_path:
        return [on_path]
    return [sys.executable, "-m", spec.module]


def private_domain_id() -> int:
    """A domain id for one run, drawn so that two runs at once most likely differ."""
    rng = random.Random(os.getpid() ^ time.time_ns())
    return rng.randint(*DOMAIN_ID_RANGE)


def ros_environment(domain_id: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for the children: the private domain, localhost discovery, one BLAS thread."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    prefix = str(Path(sys.prefix))
    paths = env.get("AMENT_PREFIX_PATH", "")
    if prefix not in paths.split(os.pathsep):
        env["AMENT_PREFIX_PATH"] = prefix + (os.pathsep + paths if paths else "")
    return env


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log_path: Path
    log_file: object = field(repr=False, default=None)


class Supervisor:
    """Runs child processes with their output in ``log_dir/<name>.log``."""

    def __init__(self, log_dir: Path, env: dict[str, str]):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = env
        self.children: list[Child] = []

    def start(self, name: str, argv: Sequence[str]) -> Child:
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "w")
        log_file.write("$ " + " ".join(argv) + "\n")
        log_file.flush()
        # own process group: a Ctrl-C in the terminal reaches the CLI only, which then
        # stops the children in order
        proc = subprocess.Popen(list(argv), stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=self.env, start_new_session=True)
        child = Child(name, proc, log_path, log_file)
        self.children.append(child)
        return child

    def exited(self) -> list[tuple[str, int]]:
        """Children that have exited, with their return codes."""
        return [(c.name, c.process.returncode) for c in self.children if c.process.poll() is not None]

    def get(self, name: str) -> Child:
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(name)

    def tail(self, name: str, lines: int = 15) -> str:
        try:
            text = self.get(name).log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        """SIGINT one child, then SIGTERM and SIGKILL if it does not stop in time."""
        child = self.get(name)
        proc = child.process
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if proc.poll() is not None:
                break
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        if child.log_file is not None and not child.log_file.closed:
            child.log_file.close()
        return proc.returncode

    def stop_all(self, timeout: float = 10.0) -> None:
        """Stop every child, the last started first."""
        for child in reversed(self.children):
            self.stop(child.name, timeout)
