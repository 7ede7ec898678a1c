"""``crosshead run``: the whole suite as separate processes in lockstep, recorded to a bag.

The run ends when the sim node reaches the run's duration (it exits 0 by itself); then the
other nodes are stopped in reverse start order, the recorder last, so the bag is complete
before the report is computed from it.

``--fault KIND:DRIVE@TIME[+DURATION][=VALUE]`` (repeatable) injects faults into the plant
(DESIGN §10): the run's plant file (``--plant`` or the mechanism's default plant, with the
faults added) is written to ``plant.yaml`` in the run directory and given to the drive node;
``run.yaml`` lists every fault of it.
"""
from __future__ import annotations

import dataclasses
import datetime
import math
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import yaml

from crosshead_ros.lifecycle import LifecycleClient, LifecycleError

from .launcher import (
    Supervisor,
    cpu_plan,
    describe_exit,
    find_executable,
    private_domain_id,
    ros_environment,
    run_profile,
)
from .suite import (
    LOOP_NODES,
    MANAGED_NODES,
    NAMESPACE,
    NODES,
    SCENARIOS,
    ScenarioSettings,
    node_parameters,
    resolve_scenario,
    start_time,
)

#: Free-run: least sim time between enabling the drives and the trajectory's start [s].
FREE_RUN_MARGIN = 0.3


class RunError(RuntimeError):
    """A run could not start or a node died; the message names the node and why."""


def planned_duration(settings: ScenarioSettings, mode: str = "lockstep") -> float:
    """Sim time a run of the scenario needs: trajectory start, its duration, and a margin."""
    from crosshead_planner.scenarios import plan_scenario
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=start_time(settings, mode),
                         **settings.planner)
    return round(plan.trajectory.end_time + 0.1, 6)


def laps_for_duration(settings: ScenarioSettings, duration: float, mode: str = "lockstep") -> int | None:
    """The laps of the scenario's path that fill ``duration`` of sim time: the fewest whose
    planned run lasts at least that long; None when the run's own laps do (or the scenario
    has no lap)."""
    from crosshead_planner.scenarios import get_scenario
    scenario = get_scenario(settings.planner_scenario)
    if not scenario.segments:
        return None
    laps = int(settings.planner.get("laps") or scenario.laps)

    def lasts(n: int) -> float:
        return planned_duration(dataclasses.replace(settings, planner={**settings.planner, "laps": n}), mode)

    one = lasts(laps)
    if one >= duration:
        return None
    per_lap = lasts(laps + 1) - one
    laps += max(1, math.ceil((duration - one) / per_lap - 1e-9))
    while lasts(laps) < duration:        # the laps of a varied path differ a little in length
        laps += 1
    return laps


def faulted_duration(settings: ScenarioSettings, faults: list, mode: str = "lockstep") -> float:
    """Sim time a run needs when a drive torque fault makes the planner re-time the rest of
    the trajectory: the end of the re-timed trajectory (the fault taken as reported 50 ms
    after it starts) and a margin; without such a fault, the planned duration."""
    import numpy as np

    from crosshead_model.mechanism import get_mechanism
    from crosshead_planner.retime import RETIMED_KINDS, retime_after_fault
    from crosshead_planner.scenarios import plan_scenario
    duration = planned_duration(settings, mode)
    mech = get_mechanism(settings.mechanism)
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=start_time(settings, mode),
                         **settings.planner)
    for fault in faults:
        if not isinstance(fault, dict) or fault.get("kind", "torque_loss") not in RETIMED_KINDS:
            continue
        in_use = np.ones(mech.num_drives, dtype=bool)
        in_use[int(fault["drive"]) - 1] = False
        if in_use.sum() < mech.num_task:
            continue
        retimed = retime_after_fault(plan.trajectory, mech.default_robot(), in_use, float(fault["time"]) + 0.05,
                                     period=settings.period)
        if retimed is not None:
            # the live re-timing starts from when the planner hears of it, and may slow more
            duration = max(duration, round(retimed.trajectory.end_time + 0.3, 6))
    return duration


def parse_fault_options(specs, mechanism: str) -> list[dict]:
    """The plant-file entries of ``--fault`` options (``KIND:DRIVE@TIME[+DURATION][=VALUE]``),
    each checked against the mechanism's drives.

    Raises:
        ValueError: naming the option and why (its syntax, or the value at fault).
    """
    from crosshead_model.mechanism import get_mechanism
    from crosshead_model.plant import fault_entries
    return fault_entries(specs, get_mechanism(mechanism).num_drives)


def _default_plant_resource(mechanism: str) -> str:
    if mechanism == "crosshead":
        from crosshead_model.plant import PLANT_FILE
        return PLANT_FILE
    if mechanism == "delta_3prs":
        from crosshead_model.delta_3prs import PLANT_FILE as DELTA_PLANT_FILE
        return DELTA_PLANT_FILE
    raise RunError(f"no default plant file known for mechanism {mechanism!r}; give --plant")


def write_fault_plant(path: Path, plant_file: str, mechanism: str, faults: list[dict]) -> list[dict]:
    """Write the run's plant file to ``path``: ``plant_file`` (the mechanism's default plant if
    "") with ``faults`` (plant-file entries) after its own, its nominal robot path made
    absolute; then load it as the drive node will. Returns every fault of it as entries.

    Raises:
        GeometryError: the plant file is bad or of another mechanism.
    """
    from importlib import resources

    from crosshead_model.errors import GeometryError
    from crosshead_model.geometry import read_yaml_mapping
    from crosshead_model.mechanism import load_plant_file
    if plant_file:
        base = Path(plant_file).resolve()
        data = dict(read_yaml_mapping(base, "plant file"))
        nominal = data.get("nominal", "default")
        if nominal not in (None, "default") and not Path(str(nominal)).is_absolute():
            data["nominal"] = str(base.parent / str(nominal))
        source = str(base)
    else:
        resource = _default_plant_resource(mechanism)
        data = yaml.safe_load(resources.files("crosshead_model").joinpath(resource).read_text())
        source = f"the default plant of {mechanism} ({resource})"
    own = data.get("faults") or []
    if not isinstance(own, list):
        raise GeometryError(f"{source}: plant.faults must be a list, got {own!r}")
    data["faults"] = own + list(faults)
    path.write_text(f"# {source}, with the faults of crosshead run --fault\n"
                    + yaml.safe_dump(data, sort_keys=False))
    plant = load_plant_file(path, mechanism=mechanism)
    return [f.to_entry() for f in plant.faults]


def listed_faults(plant_file: str, mechanism: str) -> list:
    """The faults of a plant file as entries, for run.yaml ([] for a default plant); the
    file's own entries as they are if they do not read (the drive node will say why)."""
    if not plant_file:
        return []
    from crosshead_model.geometry import read_yaml_mapping
    from crosshead_model.mechanism import get_mechanism
    from crosshead_model.plant import faults_from_entries
    try:
        raw = read_yaml_mapping(Path(plant_file), "plant file").get("faults") or []
    except (OSError, ValueError):
        return []
    try:
        return [f.to_entry() for f in faults_from_entries(raw, get_mechanism(mechanism).num_drives)]
    except ValueError:
        return list(raw) if isinstance(raw, list) else [raw]


def write_params_file(path: Path, params: dict[str, dict]) -> None:
    """The ROS 2 parameters YAML (``/<ns>/<node>: ros__parameters: ...``)."""
    data = {f"{NAMESPACE}/{name}": {"ros__parameters": p} for name, p in params.items()}
    path.write_text(yaml.safe_dump(data, sort_keys=False))


def _check_strategy(strategy: str) -> None:
    from crosshead_controller.strategy import strategy_names
    names = strategy_names()
    if strategy not in names:
        raise RunError(f"unknown strategy {strategy!r}; valid: {', '.join(names)}")


class _Progress:
    """Progress on sim time, from /clock: a one-line bar in a terminal, otherwise (a log, CI)
    one line at every tenth of the run."""

    def __init__(self, duration: float, stream=None):
        self.duration = duration
        self.stream = sys.stderr if stream is None else stream
        self.sim_time = 0.0
        self.start_wall = time.monotonic()
        self._last_draw = 0.0
        self._tenths_shown = 0
        self._finished = False
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = bool(isatty and isatty())

    def _fraction(self) -> float:
        return min(1.0, self.sim_time / self.duration) if self.duration > 0 else 0.0

    def _rate(self, now: float) -> float:
        return self.sim_time / max(now - self.start_wall, 1e-9)

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        frac = self._fraction()
        if not self.terminal:
            tenths = int(frac * 10 + 1e-9)
            if tenths > self._tenths_shown:
                self._tenths_shown = tenths
                self.stream.write(f"{tenths * 10:3d} %  {self.sim_time:6.2f}/{self.duration:.2f} s sim  "
                                  f"x{self._rate(now):4.1f} real time\n")
                self.stream.flush()
            return
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        self.stream.write(f"\r[{bar}] {self.sim_time:6.2f}/{self.duration:.2f} s sim  "
                          f"x{self._rate(now):4.1f} real time")
        self.stream.flush()

    def done(self) -> None:
        """Close the progress output (once; later calls do nothing)."""
        if self._finished:
            return
        self._finished = True
        self.draw(force=True)
        if self.terminal:
            self.stream.write("\n")
            self.stream.flush()


class RunStopped(Exception):
    """SIGINT or SIGTERM reached the CLI; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class ChildDied(RuntimeError):
    """A node process stopped before the run's end; ``name`` says which."""

    def __init__(self, name: str, code: int):
        super().__init__(f"{name} stopped ({describe_exit(code)})")
        self.name = name
        self.code = code


#: Exit code of the CLI for each way a run can end (README "Exit codes").
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_SIGINT, EXIT_SIGTERM = 0, 1, 2, 130, 143


class StopSignals:
    """Notes SIGINT and SIGTERM while the run goes on; ``check()`` raises RunStopped at a point
    of the CLI's own choosing. (Raised from the handler, the exception could surface inside
    an rclpy callback, which turns it into another error.) A second signal while the nodes
    are being stopped only says that the stop is bounded."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> StopSignals:
        self._previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _on_signal(self, signum, _frame) -> None:
        if self.signum is None:
            self.signum = signum
        else:
            print(f"crosshead run: {signal.Signals(signum).name} again; stopping the nodes (bounded), "
                  "please wait", file=sys.stderr)

    def check(self) -> None:
        if self.signum is not None:
            raise RunStopped(self.signum)


@dataclass
class RunOutcome:
    """How the nodes' part of a run ended.

    Attributes:
        status: the CLI's exit code so far (EXIT_*).
        reason: why the run did not complete ('' when it did).
        recorder_failed: the recorder did not close its bag itself (died, or had to be killed).
    """

    status: int = EXIT_OK
    reason: str = ""
    recorder_failed: bool = False


def run_suite(args) -> int:
    try:
        scenario = resolve_scenario(args.scenario, args.mechanism)
    except ValueError as exc:
        print(f"crosshead run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    args.scenario = scenario
    settings = SCENARIOS[scenario]
    if args.laps is not None:
        if args.laps < 1:
            print("crosshead run: --laps must be at least 1", file=sys.stderr)
            return EXIT_USAGE
        settings = dataclasses.replace(settings, planner={**settings.planner, "laps": args.laps})
    strategy = args.strategy or settings.strategy
    try:
        _check_strategy(strategy)
    except RunError as exc:
        print(f"crosshead run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    duration = args.duration if args.duration is not None else planned_duration(settings, args.mode)
    if duration <= 0:
        print("crosshead run: --duration must be positive", file=sys.stderr)
        return EXIT_USAGE
    if args.duration is not None and args.laps is None:
        # a run longer than the scenario's repeats its lap until the end
        laps = laps_for_duration(settings, duration, args.mode)
        if laps is not None:
            settings = dataclasses.replace(settings, planner={**settings.planner, "laps": laps})
    fault_options = list(getattr(args, "fault", None) or [])
    try:
        injected = parse_fault_options(fault_options, settings.mechanism)
    except ValueError as exc:
        print(f"crosshead run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or f"runs/{stamp}-{args.scenario}-{strategy}").resolve()
    bag_dir = out / "bag"
    if bag_dir.exists() and any(bag_dir.iterdir()):
        print(f"crosshead run: {bag_dir} already holds a bag; choose another --out", file=sys.stderr)
        return EXIT_USAGE
    out.mkdir(parents=True, exist_ok=True)
    plant_file = args.plant
    if injected:
        from crosshead_model.errors import GeometryError
        plant_file = str(out / "plant.yaml")
        try:
            faults = write_fault_plant(Path(plant_file), args.plant, settings.mechanism, injected)
        except (GeometryError, RunError, OSError) as exc:
            print(f"crosshead run: --fault: the run's plant file: {exc}", file=sys.stderr)
            return EXIT_USAGE
    else:
        faults = listed_faults(args.plant, settings.mechanism)
    if args.duration is None and faults:
        # a drive fault makes the planner slow the rest down: run until it ends
        duration = faulted_duration(settings, faults, args.mode)
    params = node_parameters(settings, strategy=strategy, seed=args.seed, duration=duration,
                             bag_dir=str(bag_dir), plant_file=plant_file, robot_file=args.robot,
                             calibration_output=str(out / "calibrated_robot.yaml"),
                             calibration=not args.no_calibration, mode=args.mode, backend=args.backend)
    if args.single_process and "calibration_node" in params:
        # one interpreter for every node: the solves in a child, off the loop's interpreter lock
        params["calibration_node"]["solver_process"] = True
    nodes = [n for n in NODES if n.name in params]
    params_file = out / "params.yaml"
    write_params_file(params_file, params)
    plan = {} if args.single_process or args.no_pinning else cpu_plan([spec.name for spec in nodes], LOOP_NODES)
    (out / "run.yaml").write_text(yaml.safe_dump({
        "scenario": args.scenario, "mechanism": settings.mechanism, "strategy": strategy, "seed": args.seed,
        "duration_s": duration,
        "period": settings.period, "plant_file": plant_file, "robot_file": args.robot, "faults": faults,
        **({"plant_source": args.plant} if injected else {}),
        "mode": "single_process" if args.single_process else "processes", "loop": args.mode,
        "cpus": {name or "crosshead": sorted(cpus) for name, cpus in plan.items()}}))
    print(f"crosshead run: scenario {args.scenario}, strategy {strategy}, {duration:.2f} s sim, output {out}"
          + (f", faults {' '.join(fault_options)}" if fault_options else ""))
    if args.single_process:
        from .single_process import run_single_process
        outcome = run_single_process(nodes, params, duration)
    else:
        domain = args.domain_id if args.domain_id is not None else private_domain_id()
        outcome = _run_processes(nodes, params_file, out, duration, domain, plan,
                                 free_run_start=start_time(settings, args.mode) if args.mode == "free_run" else None)
    if args.no_report:
        return outcome.status
    return _finish_report(bag_dir, out, args.scenario, strategy, outcome)


def _finish_report(bag_dir: Path, out: Path, scenario: str, strategy: str, outcome: RunOutcome) -> int:
    """Write report.json from the bag (recovered first if the recorder did not close it);
    a run that did not complete gets a report marked partial, if its bag holds anything."""
    if not (bag_dir / "metadata.yaml").exists() and not list(bag_dir.glob("*.mcap")):
        return outcome.status
    if outcome.recorder_failed:
        from .bag_recover import BagRecoveryError, recover_bag
        try:
            recovery = recover_bag(bag_dir)
            print(f"crosshead run: the recorder did not close the bag; {recovery.summary()}", file=sys.stderr)
        except (BagRecoveryError, OSError) as exc:
            print(f"crosshead run: could not recover the bag {bag_dir}: {exc}", file=sys.stderr)
            return outcome.status or EXIT_FAILED
    from .report import write_report
    try:
        if outcome.status == EXIT_OK and not outcome.recorder_failed:
            report = write_report(bag_dir, out, scenario=scenario, strategy=strategy)
        else:
            report = write_report(bag_dir, out, scenario=scenario, strategy=strategy,
                                  partial_reason=outcome.reason or "the run did not complete")
    except Exception as exc:          # a report that cannot be made must not hide the run's outcome
        print(f"crosshead run: no report: {type(exc).__name__}: {exc}", file=sys.stderr)
        return outcome.status or EXIT_FAILED
    print(report.summary())
    if outcome.recorder_failed and outcome.status == EXIT_OK:
        return EXIT_FAILED
    return outcome.status


def _run_processes(nodes, params_file: Path, out: Path, duration: float, domain: int,
                   plan: dict[str, set[int]], free_run_start: float | None = None) -> RunOutcome:
    """Run the nodes as processes until the sim ends the run, a child dies, or the CLI is
    stopped; every child is stopped on every way out. ``plan``: the CPUs of each child and
    of this process ("") while the nodes run (``launcher.cpu_plan``; empty: any CPU).
    ``free_run_start``: in free-run, the sim time the trajectory starts at (the loop must be
    active before it)."""
    own_cpus = os.sched_getaffinity(0)
    if plan:
        os.sched_setaffinity(0, plan[""])
    try:
        with run_profile(), StopSignals() as stop:
            sup = Supervisor(out / "logs", ros_environment(domain))
            return _supervise(sup, nodes, params_file, duration, domain, _Progress(duration), stop, plan,
                              free_run_start)
    finally:
        os.sched_setaffinity(0, own_cpus)      # the report may use every CPU


def _start_and_watch(sup: Supervisor, nodes, params_file: Path, duration: float, monitor: _ClockMonitor,
                     progress: _Progress, stop: StopSignals, plan: dict[str, set[int]],
                     free_run_start: float | None = None) -> None:
    """Start every node at once, configure the managed ones, wait until everyone is
    connected, activate the controller and then the drive node, and watch them until the
    sim has ended the run (and the calibration has made its final estimate).

    Raises:
        ChildDied, RunStopped or RunError.
    """
    managed = {name: LifecycleClient(monitor.node, f"{NAMESPACE}/{name}", monitor.spin, retry_after=0.5)
               for name in MANAGED_NODES if any(spec.name == name for spec in nodes)}
    for spec in nodes:
        argv = find_executable(spec) + ["--ros-args", "-r", f"__ns:={NAMESPACE}", "-r",
                                        f"__node:={spec.name}", "--params-file", str(params_file)]
        sup.start(spec.name, argv, cpus=plan.get(spec.name))
    # configured together: the controller's warm-up and the drives' set-up overlap
    deadline = time.monotonic() + 60.0
    while not all(client.ready() for client in managed.values()) and time.monotonic() < deadline:
        monitor.spin(0.05)
        for name, code in sup.exited():
            raise ChildDied(name, code)
    sent = {name: client.send("configure") for name, client in managed.items()}
    for name, client in managed.items():
        stop.check()
        _transition(sup, client, name, "configure", sent=sent[name])
    # the sim starts the loop: first every node must be connected (the recorder to every
    # stream, the controller and the recorder holding the latched trajectory), or a node
    # would miss the start or join a reference already under way
    _wait_until_connected(sup, monitor, [spec.name for spec in nodes])
    # the managed nodes' order: the controller answers before the drives are enabled
    for name in ("controller_node", "sim_node"):
        if name in managed:
            _transition(sup, managed[name], name, "activate")
    if free_run_start is not None:
        # free-run: sim time has run since the drive node's configure; the drives must be
        # enabled, and the controller holding the pose, before the reference moves
        monitor.spin(0.05)
        if progress.sim_time > free_run_start - FREE_RUN_MARGIN:
            raise RunError(f"free run: the drives were enabled only at t = {progress.sim_time:.2f} s of sim "
                           f"time, too close to the trajectory's start at {free_run_start:.2f} s (the nodes "
                           f"took too long to come up); not running into a start transient")
    while True:
        monitor.spin(0.1)
        progress.draw()
        exited = dict(sup.exited())
        if exited.get("sim_node") == 0:
            progress.sim_time = max(progress.sim_time, duration)
            progress.done()
            break
        for name, code in exited.items():
            raise ChildDied(name, code)
    if any(spec.name == "calibration_node" for spec in nodes):
        _wait_for_final_calibration(sup, monitor)
    if "controller_node" in managed:
        _transition(sup, managed["controller_node"], "controller_node", "deactivate")


def _transition(sup: Supervisor, client: LifecycleClient, name: str, transition: str, sent=None) -> None:
    """One lifecycle transition of a managed child; a child that dies meanwhile is named."""
    try:
        client.change(transition, sent=sent)
    except LifecycleError as exc:
        for died, code in sup.exited():
            if died == name:
                raise ChildDied(name, code) from None
        raise RunError(f"{exc}; its last output:\n{sup.tail(name)}\n(full log: {sup.get(name).log_path})") from None


def _supervise(sup: Supervisor, nodes, params_file: Path, duration: float, domain: int, progress: _Progress,
               stop: StopSignals, plan: dict[str, set[int]], free_run_start: float | None = None) -> RunOutcome:
    """Run the suite; whatever happens, stop every child and say how the run ended."""
    monitor = None
    outcome = RunOutcome()
    try:
        monitor = _ClockMonitor(domain, progress, stop)
        _start_and_watch(sup, nodes, params_file, duration, monitor, progress, stop, plan, free_run_start)
    except ChildDied as exc:
        progress.done()
        print(f"crosshead run: {sup.death_notice(exc.name)}", file=sys.stderr)
        outcome = RunOutcome(EXIT_FAILED, str(exc), recorder_failed=exc.name == "recorder_node")
    except RunStopped as exc:
        progress.done()
        print(f"\ncrosshead run: {'interrupted' if exc.signum == signal.SIGINT else 'terminated'}; "
              "stopping the nodes", file=sys.stderr)
        outcome = RunOutcome(EXIT_SIGINT if exc.signum == signal.SIGINT else EXIT_SIGTERM,
                             f"stopped by {exc}")
    except RunError as exc:
        progress.done()
        print(f"crosshead run: {exc}", file=sys.stderr)
        outcome = RunOutcome(EXIT_FAILED, str(exc))
    except Exception as exc:
        progress.done()
        traceback.print_exc()
        print(f"crosshead run: internal error ({type(exc).__name__}: {exc}); stopping the nodes",
              file=sys.stderr)
        outcome = RunOutcome(EXIT_FAILED, f"internal error: {type(exc).__name__}: {exc}")
    finally:
        if monitor is not None:
            monitor.close()
        recorder_code = _stop_in_order(sup)
    if recorder_code not in (None, 0):
        outcome.recorder_failed = True
        if outcome.status == EXIT_OK:
            outcome = RunOutcome(EXIT_FAILED, f"recorder_node {describe_exit(recorder_code)} at shutdown",
                                 recorder_failed=True)
    if outcome.status == EXIT_OK:
        for name, code in sup.exited():
            if code not in (0, -signal.SIGINT, 130):
                print(f"crosshead run: {name} ended with {describe_exit(code)} at shutdown "
                      f"(log: {sup.get(name).log_path})", file=sys.stderr)
    return outcome


def _stop_in_order(sup: Supervisor) -> int | None:
    """The drive node first (if it still runs: the drives stop before anything else), then
    the recorder, while the others still run: it drains what it has queued (it may lag the
    loop) and closes the bag; then every other child at once. Returns the recorder's exit
    code (None when it was not started)."""
    names = [c.name for c in sup.children]
    if "sim_node" in names:
        sup.stop("sim_node")
    code = None
    if "recorder_node" in names:
        code = sup.stop("recorder_node", timeout=40.0)
    sup.stop_all()
    return code


def _wait_for_final_calibration(sup: Supervisor, monitor: _ClockMonitor, timeout: float = 30.0) -> None:
    """After the last state: give the calibration node the time to take every sample and
    publish its final estimate (it says so on /diagnostics) before the recorder closes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not monitor.calibration_final:
        monitor.spin(0.05)
        for name, _ in sup.exited():
            if name == "calibration_node":
                return      # gone already: nothing more to wait for (its exit is reported later)
    if not monitor.calibration_final:
        print(f"crosshead run: the calibration node did not report its final estimate within {timeout:.0f} s",
              file=sys.stderr)


def _wait_until_connected(sup: Supervisor, monitor: _ClockMonitor, names: list[str], timeout: float = 60.0) -> None:
    """Wait until every subscription the loop needs is matched: joint_states by the
    controller, the calibration and the recorder; the recorder on every per-step stream and
    /clock; the planner's latched trajectory by the controller and the recorder, and the
    controller has said (on /diagnostics) that it took it."""
    deadline = time.monotonic() + timeout
    missing = ["(nothing heard yet)"]
    while time.monotonic() < deadline:
        monitor.spin(0.05)
        for name, code in sup.exited():
            raise ChildDied(name, code)
        missing = unconnected(monitor.node, names)
        if "controller_node" in names and "planner_node" in names and not monitor.controller_has_trajectory:
            # the planner's publisher exists before its plan is made: wait for the controller
            # to say it has the trajectory, or the loop could start without a reference
            missing.append("the controller's trajectory")
        if not missing:
            monitor.spin(0.05)  # the recorder takes the latched trajectory on the same match
            return
    raise RunError(f"not every node connected within {timeout:.0f} s (waiting on {', '.join(missing)}); "
                   f"see the logs in {sup.log_dir}")


def unconnected(node, names: list[str]) -> list[str]:
    """The topics of the loop not yet matched by everyone who must read them, seen from
    ``node``: joint_states (controller, calibration, recorder), drive_commands (sim,
    recorder), the latched trajectory (its planner, the controller, the recorder), and for
    the recorder every per-step stream and /clock."""
    recorder = "recorder_node" in names
    wanted = {f"{NAMESPACE}/trajectory": 1 + recorder,
              f"{NAMESPACE}/joint_states": 1 + recorder + ("calibration_node" in names),
              f"{NAMESPACE}/drive_commands": 1 + recorder}
    if recorder:
        wanted.update({f"{NAMESPACE}/ground_truth/pose": 1, f"{NAMESPACE}/estimated_pose": 1, "/clock": 1})
    missing = [topic for topic, count in wanted.items() if node.count_subscribers(topic) < count]
    if node.count_publishers(f"{NAMESPACE}/trajectory") < 1:
        missing.append(f"{NAMESPACE}/trajectory (no planner yet)")
    return missing


def holds_trajectory(status) -> bool:
    """True for the controller's /diagnostics status once it has taken a trajectory."""
    if "controller" not in status.name:
        return False
    values = {kv.key: kv.value for kv in status.values}
    return values.get("trajectories_taken", "0") != "0"


def is_final_calibration_status(status) -> bool:
    """True for the calibration node's /diagnostics status after its final solve."""
    if "calibration" not in status.name:
        return False
    values = {kv.key: kv.value for kv in status.values}
    return values.get("final") == "True"


class _ClockMonitor:
    """Listens on the run's domain (never holding the loop up): /clock for the progress bar,
    /diagnostics for the calibration node's final estimate."""

    def __init__(self, domain: int, progress: _Progress, stop: StopSignals | None = None):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from rclpy.signals import SignalHandlerOptions
        from rosgraph_msgs.msg import Clock

        self._context = Context()
        # the CLI handles SIGINT and SIGTERM itself (stop every child, then exit)
        rclpy.init(context=self._context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node("crosshead_run_monitor", context=self._context)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self.calibration_final = False
        #: the controller said it took a trajectory (its /diagnostics)
        self.controller_has_trajectory = False
        self._stop = stop

        def on_clock(msg):
            progress.sim_time = msg.clock.sec + 1e-9 * msg.clock.nanosec

        def on_diagnostics(msg):
            if any(is_final_calibration_status(s) for s in msg.status):
                self.calibration_final = True
            if any(holds_trajectory(s) for s in msg.status):
                self.controller_has_trajectory = True

        self._node.create_subscription(Clock, "/clock", on_clock, qos_profile_sensor_data)
        self._node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 50)

    @property
    def node(self):
        return self._node

    def spin(self, seconds: float) -> None:
        """Serve the subscriptions for ``seconds``; raises RunStopped once a stop signal came."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))
            if self._stop is not None:
                self._stop.check()

    def close(self) -> None:
        self._executor.shutdown()
        self._node.destroy_node()
        self._context.try_shutdown()
