"""``crosshead sweep``: Monte-Carlo studies of strategies over scenarios, plants and seeds, on Dask.

A sweep is a grid of *cases*, scenario x plant x strategy x seed (``Case``). Each case is
one closed-loop run of the in-process harness (the default plant of the scenario's
mechanism drawn with the case's seed, or a plant file with that seed; the planner's
trajectory; the controller) and its DESIGN §7 metrics, the ``tracking``, ``torque`` and
``loop`` sections of ``report.json``. A case is a pure function of its inputs: the plant's
deviations and every random draw come from the case's seed, so its result depends neither
on the worker that runs it nor on what that worker ran before.

The cases run on ``dask.distributed``: by default a LocalCluster on this machine with one
single-threaded worker *process* per core (the harness is CPU bound Python and holds the
GIL, so threads would not run in parallel), or any running Dask cluster by its scheduler
address. Each finished case is written at once to ``DIR/cases/<key>.json``, where the key
is a hash of everything its result depends on (``Case.key``), so an interrupted sweep
resumes where it stopped and a case already computed with the same code is never run
again. What a sweep leaves in DIR:

    cases/<key>.json   one record per case: inputs, status, error, metrics, provenance
    sweep.csv          one row per case of this grid: inputs, status, error, flattened metrics
    sweep.md           per scenario (and plant) and strategy: median, 95th percentile and
                       worst of e_xy max minus the kinematic floor, peak effort, saturated
                       fraction and internal torque
    sweep.png          box plots of e_xy max minus the kinematic floor per strategy, one
                       panel per scenario (and plant)

Example::

    from crosshead_bringup.sweep import build_cases, sweep, write_outputs
    cases = build_cases(["stadium"], ["idc", "gpc"], range(1, 11))
    result = sweep(cases, "runs/sweep", workers=2)
    write_outputs(result, "runs/sweep")
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import math
import os
import re
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

#: Layout version of a case record; part of every key, so records of another layout are
#: never taken for this one.
RECORD_VERSION = 1

#: The suite packages a case's result depends on; their source and data files make up the
#: code fingerprint (the calibration is not part of a harness run).
CODE_PACKAGES = ("crosshead_model", "crosshead_sim", "crosshead_planner", "crosshead_controller",
                 "crosshead_ros", "crosshead_bringup")
#: Numerical libraries whose version can change a result in its last digits.
NUMERIC_LIBRARIES = ("numpy", "scipy", "numba", "osqp")
_CODE_SUFFIXES = (".py", ".yaml", ".yml", ".json")

#: Case outcomes. ``ok``; ``plant_error``: the plant left its workspace (metrics of the steps
#: before); ``error``: the case raised. These three are stored and never run again with the
#: same code. ``failed``: the case did not come back from Dask (a worker died, its code
#: differs from this one's); not stored, so the next call runs it again.
STATUSES = ("ok", "plant_error", "error", "failed")
_STORED = ("ok", "plant_error", "error")

#: Metric keys that measure the machine rather than the run (wall-clock times).
WALL_CLOCK_KEYS = ("rtf", "controller_step_us_p50", "controller_step_us_p99")

#: Names of the default plant in ``--plants``.
DEFAULT_PLANT = "default"


class SweepError(ValueError):
    """A sweep that cannot be set up as asked (bad seeds, scenario, strategy, plant file)."""


class CodeMismatchError(RuntimeError):
    """A worker whose suite code differs from the client's: its results would not match the keys."""


# -- cases ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """The inputs of one run of a sweep.

    Attributes:
        scenario: a scenario of ``suite.SCENARIOS``.
        strategy: a registered control strategy.
        seed: seed of the plant's deviations (>= 0).
        plant: plant YAML file ("" = the default plant of the scenario's mechanism).
        plant_sha256: hash of the plant file's content and of the robot file it names
            (``plant_digest``); "" for the default plant.
        duration: sim time to run [s]; None = the trajectory with its hold plus 0.2 s.
        faults: fault specs ``KIND:DRIVE@TIME[=VALUE]`` (DESIGN §10); part of the key, not
            run yet.
    """

    scenario: str
    strategy: str
    seed: int
    plant: str = ""
    plant_sha256: str = ""
    duration: float | None = None
    faults: tuple[str, ...] = ()

    def inputs(self) -> dict[str, Any]:
        """The inputs as a JSON mapping (the plant by path and content hash)."""
        return {"scenario": self.scenario, "strategy": self.strategy, "seed": int(self.seed),
                "plant": self.plant, "plant_sha256": self.plant_sha256,
                "duration": None if self.duration is None else float(self.duration),
                "faults": list(self.faults)}

    def key(self, code: str) -> str:
        """The cache key: a hash of what the result depends on, for suite code ``code``
        (``code_fingerprint()``). The plant enters by content, not by path: an edited
        plant file is a new case, the same file elsewhere is the same case."""
        what = {k: v for k, v in self.inputs().items() if k != "plant"}
        what.update(code=code, record=RECORD_VERSION)
        text = json.dumps(what, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:24]



def parse_seeds(items: Iterable[str | int]) -> list[int]:
    """Seeds from ``N`` and ``A-B`` (both ends included) items, in order, without repeats.

    Raises:
        SweepError: an item that is neither, or a range whose end is below its start.
    """
    seeds: list[int] = []
    for item in items:
        text = str(item).strip()
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", text)
        if match is None:
            raise SweepError(f"bad seed {text!r}: expected N or A-B with integers A <= B >= 0")
        first = int(match.group(1))
        last = first if match.group(2) is None else int(match.group(2))
        if last < first:
            raise SweepError(f"bad seed range {text!r}: the end {last} is below the start {first}")
        seeds.extend(s for s in range(first, last + 1) if s not in seeds)
    if not seeds:
        raise SweepError("no seeds given")
    return seeds


def _nominal_file(data: dict, base: Path) -> Path | None:
    nominal = data.get("nominal", "default")
    if nominal in (None, "default"):
        return None
    path = Path(nominal)
    return path if path.is_absolute() else base / path


def plant_digest(path: str | Path) -> str:
    """SHA-256 of a plant file's bytes and of the nominal robot file it names (a change in
    either changes the plant)."""
    from crosshead_model.geometry import read_yaml_mapping
    path = Path(path)
    digest = hashlib.sha256(path.read_bytes())
    nominal = _nominal_file(dict(read_yaml_mapping(path, "plant file")), path.parent)
    if nominal is not None:
        digest.update(b"\0nominal\0" + nominal.read_bytes())
    return digest.hexdigest()


def build_cases(scenarios: Sequence[str], strategies: Sequence[str], seeds: Iterable[int], *,
                plants: Sequence[str] | None = None, duration: float | None = None,
                faults: Sequence[str] = ()) -> list[Case]:
    """The grid scenario x plant x strategy x seed, in that order, checked.

    Args:
        scenarios: scenario names (either mechanism).
        strategies: strategy names.
        seeds: plant seeds (>= 0).
        plants: plant YAML files, ``"default"`` for the default plant (None: only the
            default). Each file goes with the scenarios of its own mechanism.
        duration: sim time per case [s] (None: each scenario's trajectory and hold).
        faults: fault specs ``KIND:DRIVE@TIME[+DURATION][=VALUE]`` every case gets, after
            the plant file's own (checked against each scenario's mechanism).

    Raises:
        SweepError: an unknown scenario or strategy, a bad seed or duration, a plant file
            that cannot be read or that fits none of the scenarios.
    """
    from crosshead_controller.strategy import strategy_names
    from crosshead_model.errors import CrossheadError
    from crosshead_model.mechanism import plant_mechanism

    from .suite import SCENARIOS
    if not scenarios:
        raise SweepError("no scenarios given")
    for name in scenarios:
        if name not in SCENARIOS:
            raise SweepError(f"unknown scenario {name!r}; valid: {', '.join(sorted(SCENARIOS))}")
    valid = strategy_names()
    if not strategies:
        raise SweepError("no strategies given")
    for name in strategies:
        if name not in valid:
            raise SweepError(f"unknown strategy {name!r}; valid: {', '.join(valid)}")
    seeds = [int(s) for s in seeds]
    if not seeds or min(seeds) < 0:
        raise SweepError(f"seeds must be integers >= 0, got {seeds[:5]}")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise SweepError(f"duration must be a positive number of seconds, got {duration}")
    if faults:
        from crosshead_model.mechanism import get_mechanism
        from crosshead_model.plant import fault_entries
        for mech_name in {SCENARIOS[s].mechanism for s in scenarios}:
            try:
                fault_entries(faults, get_mechanism(mech_name).num_drives)
            except ValueError as exc:
                raise SweepError(f"{exc} (for the {mech_name} scenarios)") from None
    # (path, sha, mechanism) per plant; None mechanism: the default plant of any scenario
    plant_list: list[tuple[str, str, str | None]] = []
    for item in (plants or [DEFAULT_PLANT]):
        if item == DEFAULT_PLANT:
            plant_list.append(("", "", None))
            continue
        path = Path(item)
        if not path.is_file():
            raise SweepError(f"plant file {item}: not found")
        try:
            mech = plant_mechanism(path).name
            sha = plant_digest(path)
        except (CrossheadError, OSError, ValueError) as exc:
            raise SweepError(f"plant file {item}: {exc}") from None
        if not any(SCENARIOS[s].mechanism == mech for s in scenarios):
            raise SweepError(f"plant file {item} is a {mech} plant, but none of the scenarios "
                             f"{', '.join(scenarios)} is a {mech} scenario")
        plant_list.append((str(path), sha, mech))
    cases: list[Case] = []
    seen: set[Case] = set()
    for scenario in scenarios:
        own = SCENARIOS[scenario].mechanism
        for path, sha, mech in plant_list:
            if mech is not None and mech != own:
                continue            # a plant file runs the scenarios of its mechanism only
            for strategy in strategies:
                for seed in seeds:
                    case = Case(scenario, strategy, seed, path, sha, duration, tuple(faults))
                    if case not in seen:
                        seen.add(case)
                        cases.append(case)
    return cases


# -- provenance ----------------------------------------------------------------------------
def code_fingerprint() -> str:
    """A hash of the suite code a case runs: the source and data files of ``CODE_PACKAGES``
    and the versions of Python and ``NUMERIC_LIBRARIES`` (about 10 ms).

    It is part of every case key, so a result computed by other code is never reused: any
    edit of these packages, committed or not, invalidates the cache (a git commit would miss
    uncommitted edits and change with every unrelated commit). A sweep takes it anew at
    every call; a worker once (``worker_fingerprint``), near the time it imports the code.
    """
    import importlib.metadata
    import importlib.util
    digest = hashlib.sha256(f"python {sys.version_info[:3]}".encode())
    for lib in NUMERIC_LIBRARIES:
        try:
            version = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            version = "-"
        digest.update(f"\0{lib} {version}".encode())
    for package in CODE_PACKAGES:
        spec = importlib.util.find_spec(package)
        roots = list(spec.submodule_search_locations or []) if spec is not None else []
        for root in roots:
            root_path = Path(root)
            files = sorted(p for p in root_path.rglob("*")
                           if p.suffix in _CODE_SUFFIXES and "__pycache__" not in p.parts and p.is_file())
            for path in files:
                digest.update(f"\0{package}/{path.relative_to(root_path).as_posix()}\0".encode())
                digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@lru_cache(maxsize=1)
def worker_fingerprint() -> str:
    """``code_fingerprint()`` of this process, taken at its first case: the code it imported."""
    return code_fingerprint()


@lru_cache(maxsize=1)
def git_commit() -> str:
    """The git commit of the suite's checkout ("" when it is none or git is missing); for
    provenance only, the key uses ``code_fingerprint``."""
    here = Path(__file__).resolve().parent
    try:
        proc = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return ""
    if proc.returncode != 0:
        return ""
    return proc.stdout.strip() + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


# -- one case ------------------------------------------------------------------------------
def controller_settings(scenario, mechanism, strategy: str):
    """The controller settings of a case: the mechanism's defaults at the scenario's period,
    plus the scenario's own controller parameters when the strategy is the scenario's (the
    same rule as ``crosshead run``, e.g. the GPC setting of ``paper``)."""
    from crosshead_controller.controller import ControllerSettings
    from crosshead_controller.parameters import setting_value

    settings = ControllerSettings.for_mechanism(mechanism, strategy=strategy, period=scenario.period)
    if strategy != scenario.strategy:
        return settings
    for name, value in scenario.controller.items():
        value = setting_value(name, value)
        if name.startswith("gains."):
            _, owner, gain = name.split(".", 2)
            settings = settings.with_gains(owner, **{gain: value})
        else:
            settings = settings.replace(**{name: tuple(value) if isinstance(value, list) else value})
    return settings


def _json_safe(value):
    """Floats as they are (NaN and inf included, which Python's json reads back), numpy
    scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        return value.item()
    return value


def run_case(case: Case, code: str | None = None) -> dict[str, Any]:
    """Run one case through the harness and return its record (what the worker sends back).

    Args:
        case: the inputs.
        code: the client's ``code_fingerprint()``; a worker with other code refuses.

    Returns:
        {"key", "inputs", "mechanism", "status", "error", "metrics" (the report.json
        sections, or None), "steps", "sim_s" [s], "wall_s" and "cpu_s" (the whole case:
        wall and CPU time of the worker [s]; wall above CPU means it waited for a core),
        "code", "commit", "worker"}.

    Raises:
        CodeMismatchError: this process's suite code is not ``code``'s (nothing is run).
    """
    own = worker_fingerprint()
    if code is not None and code != own:
        raise CodeMismatchError(f"worker {socket.gethostname()}:{os.getpid()} has suite code {own}, "
                                f"the sweep expects {code}: install the same version on every worker")
    start, cpu = time.perf_counter(), time.process_time()
    record: dict[str, Any] = {"key": case.key(own), "inputs": case.inputs(), "mechanism": "", "status": "ok",
                              "error": "", "metrics": None, "steps": 0, "sim_s": 0.0}
    try:
        if case.plant and case.plant_sha256 and plant_digest(case.plant) != case.plant_sha256:
            raise SweepError(f"plant file {case.plant} differs from the one the sweep was set up with")
        from crosshead_model.mechanism import get_mechanism, load_plant_file
        from crosshead_planner.scenarios import plan_scenario

        from .harness import run
        from .metrics import metrics
        from .suite import SCENARIOS
        scenario = SCENARIOS[case.scenario]
        mech = get_mechanism(scenario.mechanism)
        record["mechanism"] = mech.name
        overrides: dict[str, Any] = {"seed": int(case.seed)}
        if case.faults:
            from crosshead_model.geometry import read_yaml_mapping
            from crosshead_model.plant import fault_entries
            own = list(read_yaml_mapping(Path(case.plant), "plant file").get("faults") or []) if case.plant else []
            overrides["faults"] = own + fault_entries(case.faults, mech.num_drives)
        if case.plant:
            plant = load_plant_file(case.plant, mechanism=mech.name, **overrides)
        else:
            plant = mech.load_plant(None, **overrides)
        plan = plan_scenario(scenario.planner_scenario, period=scenario.period, start_time=scenario.start_time,
                             **scenario.planner)
        result = run(plant, plan.trajectory, controller_settings(scenario, mech, case.strategy),
                     duration=case.duration)
        record.update(metrics=_json_safe(metrics(result)), steps=result.steps, sim_s=float(result.duration),
                      declared_faults=[{"kind": f.kind, "drive": f.drive + 1, "time": float(f.time)}
                                       for f in result.faults])
        if result.error is not None:
            record.update(status="plant_error", error=result.error)
    except Exception as exc:        # one case's failure is its record, not the sweep's end
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" ({Path(last[0].filename).name}:{last[0].lineno})" if last else ""
        record.update(status="error", error=f"{type(exc).__name__}: {exc}{where}")
    record.update(wall_s=time.perf_counter() - start, cpu_s=time.process_time() - cpu, code=own, commit=git_commit(),
                  worker=f"{socket.gethostname()}:{os.getpid()}")
    return record


def warm_up(scenarios: Sequence[str], strategies: Sequence[str], duration: float = 0.05) -> float:
    """Run a short case of every scenario and strategy here: imports, compiled kernels from
    the numba cache, the strategies' set-up. Returns the wall time [s]."""
    start = time.perf_counter()
    for scenario in scenarios:
        for strategy in strategies:
            run_case(Case(scenario, strategy, 0, duration=duration))
    return time.perf_counter() - start


# -- the case store ------------------------------------------------------------------------
class CaseStore:
    """One JSON file per finished case in ``<out>/cases/<key>.json``, written atomically
    (a temporary file renamed over), so a killed sweep leaves whole records only."""

    def __init__(self, out_dir: str | Path):
        self.dir = Path(out_dir) / "cases"

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def load(self, key: str) -> dict[str, Any] | None:
        """The stored record of ``key``, or None (missing, unreadable or not a finished one)."""
        try:
            record = json.loads(self.path(key).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(record, dict) or record.get("key") != key or record.get("status") not in _STORED:
            return None
        return record

    def save(self, record: dict[str, Any]) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.path(record["key"])
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(record, indent=1))
        os.replace(tmp, path)
        return path


# -- running on Dask -----------------------------------------------------------------------
def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def local_cluster(workers: int | None = None):
    """A LocalCluster on this machine: ``workers`` worker processes (default one per core)
    of one thread each, everything on the loopback interface, no dashboard.

    Raises:
        SweepError: a worker count below 1.
    """
    import logging

    import dask
    from dask.distributed import LocalCluster
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise SweepError(f"workers must be >= 1, got {n}")
    # processes, not threads: the harness holds the GIL. The scheduler's HTTP server (health
    # and metrics routes, started even without a dashboard) on a free port: a fixed one
    # would clash with a second cluster on the machine. No statistical profiler in the
    # workers: it samples every stack every 10 ms for a dashboard nobody sees.
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                            silence_logs=logging.ERROR)


@contextlib.contextmanager
def open_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A ``dask.distributed`` Client: of the running cluster at ``scheduler``
    (``tcp://HOST:PORT``), or of a ``local_cluster(workers)``, closed at the end.

    Raises:
        SweepError: both given, or a worker count below 1.
        OSError: the scheduler cannot be reached.
    """
    from dask.distributed import Client
    if scheduler and workers is not None:
        raise SweepError("--workers sets the size of the local cluster; with --scheduler the cluster has its own")
    with contextlib.ExitStack() as stack:
        if scheduler:
            client = Client(scheduler, timeout="15s")
        else:
            client = Client(stack.enter_context(local_cluster(workers)))
        stack.callback(client.close)
        yield client


class Progress:
    """Progress over cases: a one-line bar in a terminal, otherwise (a log, CI) one line at
    every tenth of the cases."""

    def __init__(self, total: int, stream=None):
        self.total = total
        self.stream = sys.stderr if stream is None else stream
        self.done = 0
        self.failed = 0
        self.start = time.monotonic()
        self._tenths = 0
        self._last_draw = 0.0
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = bool(isatty and isatty())

    def update(self, record: dict[str, Any]) -> None:
        self.done += 1
        self.failed += record["status"] != "ok"
        self.draw()

    def _text(self) -> str:
        elapsed = time.monotonic() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        eta = f", {left:.0f} s left" if math.isfinite(left) and self.done < self.total else ""
        return f"{self.done}/{self.total} cases, {self.failed} not ok, {rate:.2f} cases/s{eta}"

    def draw(self, force: bool = False) -> None:
        frac = self.done / self.total if self.total else 1.0
        if not self.terminal:
            tenths = int(frac * 10 + 1e-9)
            if tenths > self._tenths:
                self._tenths = tenths
                self.stream.write(f"{tenths * 10:3d} %  {self._text()}\n")
                self.stream.flush()
            return
        now = time.monotonic()
        if not force and now - self._last_draw < 0.2 and self.done < self.total:
            return
        self._last_draw = now
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        self.stream.write(f"\r[{bar}] {self._text()}\033[K")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


@dataclass
class SweepResult:
    """What a sweep produced.

    Attributes:
        cases: the grid, in order. records: one per case, in the same order.
        computed: cases run by this call. cached: cases taken from DIR/cases.
        workers: worker processes of the cluster (0 when nothing had to run).
        wall_s: wall time of the call [s]. code: the code fingerprint. commit: the git
        commit ("" if none). scheduler: the scheduler's address.
    """

    cases: list[Case]
    records: list[dict[str, Any]]
    computed: int
    cached: int
    workers: int
    wall_s: float
    code: str
    commit: str
    scheduler: str = ""

    @property
    def not_ok(self) -> int:
        """Cases whose status is not ``ok``."""
        return sum(r["status"] != "ok" for r in self.records)


def _failed_record(case: Case, code: str, exc: BaseException) -> dict[str, Any]:
    return {"key": case.key(code), "inputs": case.inputs(), "mechanism": "", "status": "failed",
            "error": f"{type(exc).__name__}: {exc}", "metrics": None, "steps": 0, "sim_s": 0.0, "wall_s": 0.0,
            "cpu_s": 0.0, "code": code, "commit": git_commit(), "worker": ""}


def sweep(cases: Sequence[Case], out_dir: str | Path, *, workers: int | None = None, scheduler: str | None = None,
          client=None, progress: bool | Progress = False,
          on_record: Callable[[dict[str, Any]], None] | None = None) -> SweepResult:
    """Run the cases that DIR/cases does not hold yet on Dask, store each as it finishes.

    Args:
        cases: the grid (``build_cases``).
        out_dir: DIR; its ``cases/`` is the cache.
        workers: size of the local cluster (default one per core).
        scheduler: address of a running Dask scheduler to use instead.
        client: a Client to use as it is (neither cluster is started then).
        progress: draw a progress bar on stderr (or into the given Progress).
        on_record: called with each finished record, after it was stored.

    Returns:
        A :class:`SweepResult`; a ``failed`` record for a case that did not come back.

    Raises:
        KeyboardInterrupt: interrupted; the cases finished until then are stored, the
            others cancelled.
    """
    started = time.perf_counter()
    code = code_fingerprint()
    store = CaseStore(out_dir)
    keys = [c.key(code) for c in cases]
    records: dict[str, dict[str, Any]] = {}
    for key in dict.fromkeys(keys):
        rec = store.load(key)
        if rec is not None:
            records[key] = rec
    cached = len(records)
    todo = [c for c, k in zip(cases, keys) if k not in records]
    todo = list({c.key(code): c for c in todo}.values())
    n_workers = 0
    address = ""
    if todo:
        with contextlib.ExitStack() as stack:
            if client is None:
                client = stack.enter_context(open_client(workers, scheduler))
            n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            address = str(getattr(client.scheduler, "address", "") or "")
            bar = progress if isinstance(progress, Progress) else (Progress(len(todo)) if progress else None)
            if bar is not None:
                bar.draw(force=True)
            records.update(_run_on(client, todo, code, store, bar, on_record))
    out = [records[k] for k in keys]
    return SweepResult(list(cases), out, len(todo), cached, n_workers, time.perf_counter() - started, code,
                       git_commit(), address)


def _run_on(client, todo: list[Case], code: str, store: CaseStore, bar: Progress | None,
            on_record) -> dict[str, dict[str, Any]]:
    from dask.distributed import as_completed
    by_key = {c.key(code): c for c in todo}
    futures = client.map(run_case, todo, code=code, key=[f"sweep-case-{k}" for k in by_key], pure=False)
    done: dict[str, dict[str, Any]] = {}
    try:
        for future in as_completed(futures):
            key = future.key.removeprefix("sweep-case-")
            try:
                record = future.result()
            except Exception as exc:    # the worker died or refused: retried on the next call
                record = _failed_record(by_key[key], code, exc)
            else:
                store.save(record)
            done[key] = record
            future.release()
            if bar is not None:
                bar.update(record)
            if on_record is not None:
                on_record(record)
    except BaseException:
        client.cancel([f for f in futures if not f.done()])
        raise
    return done


# -- outputs -------------------------------------------------------------------------------
INPUT_COLUMNS = ("key", "scenario", "mechanism", "strategy", "seed", "plant", "plant_sha256", "duration", "faults")
RUN_COLUMNS = ("status", "error", "steps", "sim_s", "wall_s", "cpu_s", "e_xy_over_floor_mm", "declared_faults")


def declared_text(record: dict[str, Any]) -> str:
    """The faults the controller declared in a case, ``KIND:DRIVE@TIME`` (the --fault syntax)."""
    return " ".join(f"{f['kind']}:{f['drive']}@{f['time']:.3f}" for f in record.get("declared_faults") or [])


def e_xy_over_floor(record: dict[str, Any]) -> float:
    """e_xy max minus the kinematic floor [mm] of a record (NaN without metrics): what the
    controller adds to the error that its model's geometry makes anyway."""
    tracking = (record.get("metrics") or {}).get("tracking") or {}
    try:
        return float(tracking["e_xy_max_mm"]) - float(tracking["kinematic_floor_mm"])
    except (KeyError, TypeError, ValueError):
        return float("nan")


def flat_row(record: dict[str, Any]) -> dict[str, Any]:
    """A sweep.csv row: the inputs, the outcome, ``e_xy_over_floor_mm`` and every metric as
    ``<section>.<key>``."""
    inputs = record["inputs"]
    row: dict[str, Any] = {"key": record["key"], "mechanism": record.get("mechanism", ""),
                           **{k: inputs.get(k) for k in INPUT_COLUMNS if k in inputs}}
    row["duration"] = "" if inputs.get("duration") is None else inputs["duration"]
    row["faults"] = " ".join(inputs.get("faults") or [])
    row.update(status=record["status"], error=record.get("error", ""), steps=record.get("steps", 0),
               sim_s=record.get("sim_s", 0.0), wall_s=record.get("wall_s", 0.0), cpu_s=record.get("cpu_s", 0.0),
               e_xy_over_floor_mm=e_xy_over_floor(record), declared_faults=declared_text(record))
    for section, values in (record.get("metrics") or {}).items():
        for key, value in values.items():
            row[f"{section}.{key}"] = value
    return row


def write_csv(records: Sequence[dict[str, Any]], path: Path) -> Path:
    rows = [flat_row(r) for r in records]
    metric_columns: list[str] = []
    for row in rows:
        metric_columns.extend(k for k in row if "." in k and k not in metric_columns)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, [*INPUT_COLUMNS, *RUN_COLUMNS, *metric_columns], restval="")
        writer.writeheader()
        writer.writerows(rows)
    return path


def group_label(record: dict[str, Any]) -> str:
    """The panel or section a record belongs to: its scenario, and its plant file if any."""
    inputs = record["inputs"]
    return inputs["scenario"] + (f", plant {Path(inputs['plant']).name}" if inputs.get("plant") else "")


def groups(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """{group label: {strategy: [records]}}, in the grid's order."""
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for record in records:
        out.setdefault(group_label(record), {}).setdefault(record["inputs"]["strategy"], []).append(record)
    return out


def _stats(values: Sequence[float]) -> tuple[float, float, float]:
    """(median, 95th percentile, worst = max) of the finite values (NaN if none)."""
    import numpy as np
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if not x.size:
        return (float("nan"),) * 3
    return float(np.median(x)), float(np.percentile(x, 95)), float(x.max())


def _fmt(stats: tuple[float, float, float], digits: str = ".3f") -> str:
    return " / ".join("-" if not math.isfinite(v) else format(v, digits) for v in stats)


def summary_markdown(result: SweepResult) -> str:
    """sweep.md: per scenario (and plant) a table of the strategies with median / 95th
    percentile / worst over the finished cases (status ok)."""
    from crosshead_model.mechanism import get_mechanism

    from .suite import SCENARIOS
    seeds = sorted({c.seed for c in result.cases})
    lines = [f"# Sweep: {len(result.cases)} cases", "",
             f"Seeds {_seed_text(seeds)}; code {result.code}"
             + (f", commit {result.commit[:12]}{'+dirty' if result.commit.endswith('+dirty') else ''}"
                if result.commit else "") + ". Each cell: median / 95th percentile / worst over the cases "
             "that finished (status ok).", ""]
    for label, by_strategy in groups(result.records).items():
        scenario = next(iter(by_strategy.values()))[0]["inputs"]["scenario"]
        mech = get_mechanism(SCENARIOS[scenario].mechanism)
        effort = mech.drive_units[2]
        lines += [f"## {label} ({mech.name})", "",
                  f"| strategy | ok / cases | faults declared | e_xy max - floor [mm] | peak [{effort}] "
                  f"| saturated [%] | internal rms [{effort}] |", "|---|---|---|---|---|---|---|"]
        for strategy, recs in by_strategy.items():
            ok = [r for r in recs if r["status"] == "ok"]
            torque = [r["metrics"]["torque"] for r in ok]
            declared = sum(1 for r in ok if r.get("declared_faults"))
            lines.append("| " + " | ".join([
                strategy, f"{len(ok)} / {len(recs)}", f"{declared} case(s)",
                _fmt(_stats([e_xy_over_floor(r) for r in ok]), ".4f"),
                _fmt(_stats([t["peak_Nm"] for t in torque]), ".2f"),
                _fmt(_stats([100.0 * t["saturated_fraction"] for t in torque]), ".1f"),
                _fmt(_stats([t["internal_rms_Nm"] for t in torque]), ".3g")]) + " |")
        lines.append("")
    declared = [r for r in result.records if r.get("declared_faults")]
    if declared:
        lines += [f"## Faults declared: {len(declared)} case(s)", "", "| case | injected | declared |", "|---|---|---|"]
        for r in declared[:50]:
            lines.append(f"| {_label(r['inputs'])} | {' '.join(r['inputs'].get('faults') or []) or '-'} "
                         f"| {declared_text(r)} |")
        if len(declared) > 50:
            lines.append(f"| ... {len(declared) - 50} more in sweep.csv | | |")
        lines.append("")
    bad = [r for r in result.records if r["status"] != "ok"]
    if bad:
        lines += [f"## Not ok: {len(bad)} case(s)", "", "| case | status | error |", "|---|---|---|"]
        for r in bad[:50]:
            error = str(r.get("error", "")).replace("|", "\\|").replace("\n", " ")
            lines.append(f"| {_label(r['inputs'])} | {r['status']} | {error} |")
        if len(bad) > 50:
            lines.append(f"| ... {len(bad) - 50} more in sweep.csv | | |")
        lines.append("")
    return "\n".join(lines)


def _label(inputs: dict[str, Any]) -> str:
    plant = f", plant {Path(inputs['plant']).name}" if inputs.get("plant") else ""
    return f"{inputs['scenario']}/{inputs['strategy']} seed {inputs['seed']}{plant}"


def _seed_text(seeds: Sequence[int]) -> str:
    if seeds and seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


def write_outputs(result: SweepResult, out_dir: str | Path) -> list[Path]:
    """Write sweep.csv, sweep.md and sweep.png into ``out_dir``; returns their paths."""
    from .sweep_figures import box_plots
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = write_csv(result.records, out / "sweep.csv")
    md_path = out / "sweep.md"
    md_path.write_text(summary_markdown(result))
    png = box_plots(groups(result.records), out / "sweep.png", e_xy_over_floor)
    return [csv_path, md_path, png]


# -- the command ---------------------------------------------------------------------------
def add_sweep_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the arguments of ``crosshead sweep`` to a parser."""
    parser.description = ("Run every case of scenarios x plants x strategies x seeds through the in-process "
                          "harness on Dask; write DIR/cases/<key>.json per case, sweep.csv, sweep.md and sweep.png. "
                          "The same command again resumes: finished cases are not run twice.")
    parser.add_argument("--scenarios", nargs="+", required=True, metavar="NAME",
                        help="scenarios (either mechanism's, e.g. stadium stadium_fast delta_square)")
    parser.add_argument("--strategies", nargs="+", default=None, metavar="NAME",
                        help="control strategies (default: every registered one)")
    parser.add_argument("--seeds", nargs="+", default=["1"], metavar="A-B",
                        help="plant seeds: N or ranges A-B, both ends included (default 1)")
    parser.add_argument("--plants", nargs="+", default=None, metavar="FILE",
                        help="plant YAML files, each run with the scenarios of its mechanism and every seed; "
                             "'default' is the scenario's default plant (default: only that)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="sim time per case [s] (default: the scenario's trajectory and hold)")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND:DRIVE@TIME[+DURATION][=VALUE]",
                        help="a fault every case's plant gets (repeatable), e.g. torque_loss:2@1.0")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes of the local cluster (default: one per core)")
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help="run on this running Dask cluster instead of a local one")
    parser.add_argument("--out", default="runs/sweep", metavar="DIR",
                        help="output directory; its cases/ keeps every finished case, so the same "
                             "command resumes (default runs/sweep)")
    return parser


def sweep_command(args: argparse.Namespace) -> int:
    """Run ``crosshead sweep``; returns the exit code: 0 every case finished (a case that
    raised or whose plant left the workspace counts as finished, with its error in
    sweep.csv), 1 a case did not come back from its worker or the scheduler is unreachable,
    2 bad arguments, 130 interrupted."""
    from crosshead_controller.strategy import strategy_names
    try:
        if args.workers is not None and args.workers < 1:
            raise SweepError(f"--workers must be >= 1, got {args.workers}")
        if args.scheduler and args.workers is not None:
            raise SweepError("--workers sets the size of the local cluster; with --scheduler the cluster has its own")
        if args.scheduler and not re.fullmatch(r"(tcp|tls|inproc|ucx|ws|wss)://\S+", args.scheduler):
            raise SweepError(f"--scheduler must be an address like tcp://HOST:PORT, got {args.scheduler!r}")
        cases = build_cases(args.scenarios, args.strategies or strategy_names(), parse_seeds(args.seeds),
                            plants=args.plants, duration=args.duration, faults=args.fault)
    except SweepError as exc:
        print(f"crosshead sweep: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    where = args.scheduler or f"a local cluster of {args.workers or default_workers()} worker(s)"
    print(f"crosshead sweep: {len(cases)} cases on {where}; results in {out}", file=sys.stderr)
    done = [0]
    try:
        result = sweep(cases, out, workers=args.workers, scheduler=args.scheduler, progress=True,
                       on_record=lambda _: done.__setitem__(0, done[0] + 1))
    except KeyboardInterrupt:
        print(f"\ncrosshead sweep: interrupted; {done[0]} case(s) of this call finished and are kept in "
              f"{out / 'cases'}: the same command resumes", file=sys.stderr)
        return 130
    except OSError as exc:
        what = f"cannot reach the scheduler {args.scheduler}" if args.scheduler else "the local cluster failed"
        print(f"crosshead sweep: {what}: {exc}", file=sys.stderr)
        return 1
    paths = write_outputs(result, out)
    counts = {s: sum(r["status"] == s for r in result.records) for s in STATUSES}
    print(paths[1].read_text())
    print(f"{len(cases)} cases: {result.computed} run now, {result.cached} from {out / 'cases'}; "
          + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + f"; {result.wall_s:.1f} s")
    print("written: " + ", ".join(str(p) for p in paths))
    return 1 if counts["failed"] else 0
