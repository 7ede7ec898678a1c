"""``crosshead run``: the whole suite as separate processes in lockstep, recorded to a bag.

The run ends when the sim node reaches the run's duration (it exits 0 by itself); then the
other nodes are stopped in reverse start order, the recorder last, so the bag is complete
before the report is computed from it.
"""
from __future__ import annotations

import datetime
import sys
import time
from pathlib import Path

import yaml

from .launcher import Supervisor, find_executable, private_domain_id, ros_environment
from .suite import NAMESPACE, NODES, SCENARIOS, ScenarioSettings, node_parameters


class RunError(RuntimeError):
    """A run could not start or a node died; the message names the node and why."""


def planned_duration(settings: ScenarioSettings) -> float:
    """Sim time a run of the scenario needs: trajectory start, its duration, and a margin."""
    from crosshead_planner.scenarios import plan_scenario
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=settings.start_time,
                         **settings.planner)
    return round(plan.trajectory.end_time + 0.1, 6)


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
    """A one-line progress bar on sim time, from /clock."""

    def __init__(self, duration: float, stream=sys.stderr):
        self.duration = duration
        self.stream = stream
        self.sim_time = 0.0
        self.start_wall = time.monotonic()
        self._last_draw = 0.0

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        frac = min(1.0, self.sim_time / self.duration) if self.duration > 0 else 0.0
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        wall = max(now - self.start_wall, 1e-9)
        self.stream.write(f"\r[{bar}] {self.sim_time:6.2f}/{self.duration:.2f} s sim  "
                          f"x{self.sim_time / wall:4.1f} real time")
        self.stream.flush()

    def done(self) -> None:
        self.draw(force=True)
        self.stream.write("\n")


def run_suite(args) -> int:
    settings = SCENARIOS[args.scenario]
    strategy = args.strategy or settings.strategy
    try:
        _check_strategy(strategy)
    except RunError as exc:
        print(f"crosshead run: {exc}", file=sys.stderr)
        return 2
    duration = args.duration if args.duration is not None else planned_duration(settings)
    if duration <= 0:
        print("crosshead run: --duration must be positive", file=sys.stderr)
        return 2
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or f"runs/{stamp}-{args.scenario}-{strategy}").resolve()
    bag_dir = out / "bag"
    if bag_dir.exists() and any(bag_dir.iterdir()):
        print(f"crosshead run: {bag_dir} already holds a bag; choose another --out", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    params = node_parameters(settings, strategy=strategy, seed=args.seed, duration=duration,
                             bag_dir=str(bag_dir), plant_file=args.plant, robot_file=args.robot,
                             calibration_output=str(out / "calibrated_robot.yaml"))
    nodes = [n for n in NODES if not (args.no_calibration and n.name == "calibration_node")]
    if args.no_calibration:
        params.pop("calibration_node")
        params["sim_node"]["wait_for_subscribers"] = 2
    params_file = out / "params.yaml"
    write_params_file(params_file, params)
    (out / "run.yaml").write_text(yaml.safe_dump({
        "scenario": args.scenario, "strategy": strategy, "seed": args.seed, "duration_s": duration,
        "period": settings.period, "plant_file": args.plant, "robot_file": args.robot,
        "mode": "single_process" if args.single_process else "processes"}))
    print(f"crosshead run: scenario {args.scenario}, strategy {strategy}, {duration:.2f} s sim, output {out}")
    if args.single_process:
        from .single_process import run_single_process
        status = run_single_process(nodes, params, duration)
    else:
        domain = args.domain_id if args.domain_id is not None else private_domain_id()
        status = _run_processes(nodes, params_file, out, duration, domain)
    if status != 0:
        return status
    if args.no_report:
        return 0
    from .report import write_report
    report = write_report(bag_dir, out, scenario=args.scenario, strategy=strategy)
    print(report.summary())
    return 0


def _run_processes(nodes, params_file: Path, out: Path, duration: float, domain: int) -> int:
    env = ros_environment(domain)
    sup = Supervisor(out / "logs", env)
    progress = _Progress(duration)
    monitor = None
    try:
        monitor = _ClockMonitor(domain, progress)
        for spec in nodes:
            if spec.name == "sim_node":
                # the sim starts the loop: first the controller (and the recorder) must hold
                # the trajectory, or the controller would join a reference already under way
                _wait_until_ready(sup, monitor, subscribers=2 if any(n.name == "recorder_node" for n in nodes) else 1)
            argv = find_executable(spec) + ["--ros-args", "-r", f"__ns:={NAMESPACE}", "-r", f"__node:={spec.name}",
                                            "--params-file", str(params_file)]
            sup.start(spec.name, argv)
        while True:
            monitor.spin(0.1)
            progress.draw()
            exited = dict(sup.exited())
            if "sim_node" in exited and exited["sim_node"] == 0:
                progress.sim_time = max(progress.sim_time, duration)
                progress.done()
                break
            for name, code in exited.items():
                progress.done()
                print(f"crosshead run: {name} stopped with exit code {code}; its last output:\n"
                      f"{sup.tail(name)}\n(full log: {sup.get(name).log_path})", file=sys.stderr)
                return 1
    except KeyboardInterrupt:
        print("\ncrosshead run: interrupted; stopping the nodes", file=sys.stderr)
        sup.stop_all()
        return 130
    except RunError as exc:
        print(f"crosshead run: {exc}", file=sys.stderr)
        sup.stop_all()
        return 1
    finally:
        if monitor is not None:
            monitor.close()
    # the recorder first, while the others still run: it drains what it has queued (it may
    # lag the loop) and closes the bag; then the rest
    if any(c.name == "recorder_node" for c in sup.children):
        sup.stop("recorder_node", timeout=40.0)
    sup.stop_all()
    bad = [(n, c) for n, c in sup.exited() if c not in (0, -2, 130)]
    for name, code in bad:
        print(f"crosshead run: {name} exited with code {code} at shutdown (log: {sup.get(name).log_path})",
              file=sys.stderr)
    return 0


def _wait_until_ready(sup: Supervisor, monitor: "_ClockMonitor", subscribers: int, timeout: float = 60.0) -> None:
    """Wait until the planner publishes the trajectory and enough nodes subscribe to it."""
    topic = f"{NAMESPACE}/trajectory"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        monitor.spin(0.05)
        for name, code in sup.exited():
            raise RunError(f"{name} stopped with exit code {code} during start-up; its last output:\n"
                           f"{sup.tail(name)}\n(full log: {sup.get(name).log_path})")
        node = monitor.node
        if node.count_publishers(topic) >= 1 and node.count_subscribers(topic) >= subscribers:
            monitor.spin(0.3)   # let the latched trajectory arrive
            return
    raise RunError(f"the planner's {topic} did not reach {subscribers} subscriber(s) within {timeout:.0f} s; "
                   f"see the logs in {sup.log_dir}")


class _ClockMonitor:
    """Listens to /clock on the run's domain for the progress bar (never holds the loop up)."""

    def __init__(self, domain: int, progress: _Progress):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from rosgraph_msgs.msg import Clock

        self._context = Context()
        rclpy.init(context=self._context, domain_id=domain)
        self._node = rclpy.create_node("crosshead_run_monitor", context=self._context)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)

        def on_clock(msg):
            progress.sim_time = msg.clock.sec + 1e-9 * msg.clock.nanosec

        self._node.create_subscription(Clock, "/clock", on_clock, qos_profile_sensor_data)

    @property
    def node(self):
        return self._node

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._executor.spin_once(timeout_sec=max(0.0, end - time.monotonic()))

    def close(self) -> None:
        self._executor.shutdown()
        self._node.destroy_node()
        self._context.try_shutdown()
