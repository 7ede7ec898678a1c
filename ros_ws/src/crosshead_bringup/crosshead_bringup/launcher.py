"""Start the suite's nodes as child processes, watch them, and stop them cleanly.

What ``ros2 launch`` does for the suite, for machines without the launch system: every node
runs in its own process (and process group) on a private ROS domain with discovery limited
to this machine; their output goes to one log file each; if a child dies the run stops and
says which one and why (its exit code or the signal that killed it, and the last lines of
its log). Stopping sends SIGINT to a child's whole process group, then SIGTERM and SIGKILL
to whatever does not stop in time. On Linux every child also gets SIGTERM from the kernel
when the supervising process dies, however it dies, so no node outlives its run.
"""
from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from crosshead_ros.processes import parent_death_signal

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


#: Fast DDS profile of the processes of one run.
#: Participants: one announces itself five times in its first 0.5 s, then every 3 s. The
#: nodes of a run start together but take a second or two to import; one still importing
#: while another makes its five announcements learns of it only at its next one, up to 3 s
#: later, and until then neither reaches the other's topics and services. Announcing every
#: 0.1 s for the first 5 s makes them find each other as soon as they are up.
#: Writers: a reliable writer asks its readers to acknowledge every 3 s; the drive node
#: waits for the acknowledgement of its last states before it exits (a recorder must not
#: lose them), which cost up to 2 s at the end of every run. Every 0.1 s ends that wait at once.
RUN_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="crosshead_run" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>50</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="crosshead_run_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""
PROFILES_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


@contextmanager
def run_profile() -> Iterator[None]:
    """Inside this block every ROS participant this process creates, and every child it
    starts with ``ros_environment``, has the Fast DDS settings of RUN_PROFILE (found at
    once at start-up, acknowledged at once at the end). The environment is as before once
    the block ends; a Fast DDS profiles file the user chose is left in charge."""
    if any(os.environ.get(name) for name in PROFILES_VARIABLES):
        yield
        return
    with tempfile.TemporaryDirectory(prefix="crosshead-fastdds-") as folder:
        profile = Path(folder) / "run_profile.xml"
        profile.write_text(RUN_PROFILE)
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
        try:
            yield
        finally:
            del os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]


def cpu_plan(names: Sequence[str], loop: Sequence[str], cpus: Sequence[int] | None = None) -> dict[str, set[int]]:
    """Which CPUs each child may run on: the loop's nodes on one CPU of their own, every
    other node (and the supervisor) on the rest, so that recording and estimation never
    preempt a step of the loop. In lockstep the loop's nodes take turns, so one CPU serves
    them all. Empty (no pinning) with fewer than two CPUs.

    Args:
        names: the children's names.
        loop: the names of the loop's nodes (the drive node and the controller).
        cpus: the CPUs to share out (default: those this process may run on).

    Returns:
        {name: CPUs}, and the supervisor's under "" (nothing when nothing is pinned).
    """
    available = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
    if len(available) < 2:
        return {}
    loop_cpus, other_cpus = {available[-1]}, set(available[:-1])
    plan = {name: (loop_cpus if name in loop else other_cpus) for name in names}
    plan[""] = other_cpus
    return plan


def describe_exit(code: int | None) -> str:
    """How a child ended, for a user: "exit code 2" or "killed by signal SIGKILL"."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


#: Every child gets SIGTERM from the kernel when this process dies.
_PREEXEC = parent_death_signal()


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log_path: Path
    log_file: object = field(repr=False, default=None)

    def signal_group(self, sig: int) -> None:
        """Send sig to the child's process group (it leads its own); gone is fine."""
        try:
            os.killpg(self.process.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def close_log(self) -> None:
        if self.log_file is not None and not self.log_file.closed:
            self.log_file.close()


class Supervisor:
    """Runs child processes with their output in ``log_dir/<name>.log``."""

    def __init__(self, log_dir: Path, env: dict[str, str]):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = env
        self.children: list[Child] = []

    def start(self, name: str, argv: Sequence[str], cpus: set[int] | None = None) -> Child:
        """Start one child, with its output to ``<log_dir>/<name>.log``; ``cpus``: the CPUs
        it may run on (the threads it starts later inherit them)."""
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "w")
        log_file.write("$ " + " ".join(argv) + "\n")
        log_file.flush()
        # own process group: a Ctrl-C in the terminal reaches the CLI only, which then
        # stops the children in order; the parent-death signal covers a CLI that is killed
        proc = subprocess.Popen(list(argv), stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=self.env, start_new_session=True, preexec_fn=_PREEXEC)
        if cpus:
            try:
                os.sched_setaffinity(proc.pid, cpus)
            except OSError:          # gone already (its exit is reported), or CPUs not allowed
                pass
        child = Child(name, proc, log_path, log_file)
        self.children.append(child)
        return child

    def exited(self) -> list[tuple[str, int]]:
        """Children that have exited, with their return codes (negative: killed by that signal)."""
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

    def death_notice(self, name: str) -> str:
        """Which child stopped, how, and its last output."""
        child = self.get(name)
        return (f"{name} stopped ({describe_exit(child.process.returncode)}); its last output:\n"
                f"{self.tail(name)}\n(full log: {child.log_path})")

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        """Stop one child: SIGINT, then SIGTERM and SIGKILL to its process group if it does not
        stop in time. Returns its exit code."""
        self._stop([self.get(name)], timeout)
        return self.get(name).process.returncode

    def stop_all(self, timeout: float = 10.0) -> None:
        """Stop every child at once (SIGINT to all, then SIGTERM, then SIGKILL to the
        stragglers); a child already gone has its group cleared too."""
        self._stop(list(reversed(self.children)), timeout)

    @staticmethod
    def _stop(children: list[Child], timeout: float) -> None:
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            running = [c for c in children if c.process.poll() is None]
            if not running:
                break
            for child in running:
                child.signal_group(sig)
            deadline = time.monotonic() + wait
            for child in running:
                try:
                    child.process.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for child in children:
            # whatever the child left in its group (it leads its own) goes with it
            child.signal_group(signal.SIGKILL)
            child.close_log()
