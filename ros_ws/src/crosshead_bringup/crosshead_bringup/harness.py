"""The in-process closed loop: plant simulator, reference and controller in one process, no ROS.

One step of ``run`` is one lockstep exchange of DESIGN §3 without the messages: the plant's
state of step k (stamped t_k) goes to ``Controller.step``, whose torques the plant holds for
one period. The same loop backs the tests, ``crosshead compare`` and the run report, so the
numbers agree with a run through the nodes (same algorithms, same stamps).

Example::

    from crosshead_bringup.harness import run
    from crosshead_bringup.metrics import metrics
    result = run(load_plant(), trajectory, ControllerSettings(strategy="idc"))
    print(metrics(result, result.nominal)["tracking"])
"""
from __future__ import annotations

import time as _time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.reference import ReferenceFollower
from crosshead_model.mechanism import mechanism_of
from crosshead_model.plant_simulator import PlantError
from crosshead_model.trajectory import Trajectory

from .metrics import encoder_faults_of, encoder_mask

#: (time [s], action(controller)) applied before the step stamped at or after ``time``.
Event = tuple[float, Callable[[Controller], Any]]


@dataclass
class RunResult:
    """Time series of one closed-loop run, one row per control step k (stamp t_k).

    Attributes:
        t: stamps (N,) [s].
        pose: true platform pose (N, m) (the sim's ground truth, for evaluation only).
        reference: reference pose the controller used (N, m) (NaN where it did not run the law;
            clamped to the soft workspace limits).
        planned: the planner's reference at each stamp (N, m): the trajectories (latest start
            wins) or the start pose before any, unclamped; DESIGN §7 tracking uses this.
        torques: commanded efforts (N, n) [N m or N] (as the controller sent them, within the limit).
        estimated_pose: the controller's FK estimate (N, m).
        positions: encoder readings (N, n) [rad or m].
        fk_residual: norm of the controller's FK residual (N,) [m].
        saturated: drives at the limit (N, n) bool (the controller's report).
        compute_time: wall time of each controller step (N,) [s].
        status: the controller's status per step (N,) (``ok``, ``estop``, ...).
        period: Ts [s]. strategy: name at the start. settings: the initial settings.
        nominal: the model the controller started with. plant: the plant.
        wall_time: total wall time of the loop [s].
        error: why the run stopped early (the platform left the workspace), else None.
        events: the event times that were applied.
        retimed: the re-timings after drive faults (``crosshead_planner.retime.RetimeResult``).
        faults: the faults the controller declared (``fault_monitor.Fault``), in order.
        encoders_in_use: (N, n) bool, the encoders the controller used at each step (every one
            until it declared an encoder fault); the kinematic floor of ``metrics`` uses them.
    """

    t: np.ndarray
    pose: np.ndarray
    reference: np.ndarray
    planned: np.ndarray
    torques: np.ndarray
    estimated_pose: np.ndarray
    positions: np.ndarray
    fk_residual: np.ndarray
    saturated: np.ndarray
    compute_time: np.ndarray
    status: np.ndarray
    period: float
    strategy: str
    settings: ControllerSettings
    nominal: Any
    plant: Any
    wall_time: float
    error: str | None = None
    events: list[float] = field(default_factory=list)
    retimed: list[Any] = field(default_factory=list)
    faults: list[Any] = field(default_factory=list)

    @property
    def encoders_in_use(self) -> np.ndarray:
        return encoder_mask(self.t, self.positions.shape[1], encoder_faults_of(self.faults))

    @property
    def steps(self) -> int:
        return int(self.t.size)

    @property
    def duration(self) -> float:
        """Simulated time covered [s]."""
        return self.steps * self.period

    def window(self, start: float | None = None, end: float | None = None) -> np.ndarray:
        """Boolean mask (N,) of the steps with start <= t < end."""
        mask = np.ones(self.steps, dtype=bool)
        if start is not None:
            mask &= self.t >= start - 1e-12
        if end is not None:
            mask &= self.t < end - 1e-12
        return mask


def plan_scenario(scenario, model, *, period: float = 0.002) -> Trajectory:
    """The planner's trajectory for a scenario (a DESIGN §9 name or a crosshead_planner
    Scenario), with knots every control period and the scenario's torque allowance and hold."""
    from crosshead_planner.planner import PlannerSettings, plan_path
    from crosshead_planner.scenarios import get_scenario
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    settings = PlannerSettings(period=period, knot_period=period, torque_fraction=sc.torque_fraction)
    return plan_path(sc.path(), sc.limits, model, settings=settings, hold=sc.hold).trajectory


def _trajectories(reference, model=None, period: float = 0.002) -> list[Trajectory]:
    """Accept a Trajectory, a scenario name or planner Scenario (planned with ``model``),
    something with a ``trajectory`` attribute (a plan result), a sequence of those, or None
    (hold the start pose)."""
    if reference is None:
        return []
    if isinstance(reference, Trajectory):
        return [reference]
    if isinstance(reference, str) or (hasattr(reference, "limits") and hasattr(reference, "path")):
        return [plan_scenario(reference, model, period=period)]
    traj = getattr(reference, "trajectory", None)
    if isinstance(traj, Trajectory):
        return [traj]
    if isinstance(reference, (list, tuple)):
        out: list[Trajectory] = []
        for item in reference:
            out.extend(_trajectories(item, model, period))
        return out
    raise TypeError(f"reference must be a Trajectory, a scenario, an object with .trajectory or a list of "
                    f"them, got {type(reference).__name__}")


def run(plant, reference=None, settings: ControllerSettings | None = None, *,
        duration: float | None = None, period: float | None = None, nominal=None,
        initial_pose=None, initial_velocity=None, start_time: float = 0.0,
        events: Iterable[Event] = (), controller: Controller | None = None,
        substeps: int | None = None, retime_on_fault: bool = True) -> RunResult:
    """Run the closed loop for ``duration`` seconds of sim time.

    Args:
        plant: the true robot of any mechanism (e.g. ``crosshead_model.plant.load_plant()``,
            ``crosshead_model.mechanism.load_plant_file(path)``).
        reference: Trajectory; scenario name (e.g. "stadium") or crosshead_planner Scenario,
            planned here with the nominal model at the control period; a plan result (an
            object with ``.trajectory``); a list of those; or None (hold).
        settings: controller settings (default: the mechanism's defaults);
            ``settings.period`` is overridden by ``period`` when given.
        duration: sim time to run [s]; default: until the last trajectory's end + 0.2 s
            (0.5 s when holding).
        period: control period Ts [s]; default ``settings.period``.
        nominal: the model the controller knows; default the plant's nominal robot.
        initial_pose: the plant's start pose; default the first trajectory's first knot, or
            home. initial_velocity: default at rest.
        start_time: sim time of the first step [s].
        events: (time, action) pairs, e.g. ``(1.0, lambda c: c.configure(...))``.
        controller: an existing controller to drive instead of building one.
        substeps: plant RK4 substeps (default: the stable count).
        retime_on_fault: do what the planner node does when the controller declares a drive
            torque fault: re-time the rest of the running trajectory for the drives left
            (``crosshead_planner.retime``, its default lead and allowance).

    Returns:
        A :class:`RunResult` (``error`` set if the plant left its workspace; the series then
        stop there).
    """
    mech = mechanism_of(plant.model)
    settings = ControllerSettings.for_mechanism(mech) if settings is None else settings
    if period is not None:
        settings = settings.replace(period=float(period))
    period = settings.period
    nominal = plant.nominal if nominal is None else nominal
    trajs = _trajectories(reference, nominal, period)
    n, m = mech.num_drives, mech.num_task
    if initial_pose is None:
        initial_pose = trajs[0].positions[0] if trajs else mech.home_pose(nominal)
    if initial_velocity is None:
        initial_velocity = np.zeros(m)
    until_end = duration is None
    if duration is None:
        duration = (max(tr.end_time for tr in trajs) - start_time + END_MARGIN) if trajs else 0.5
    steps = int(round(duration / period))
    ctrl = Controller(nominal, settings) if controller is None else controller
    for tr in trajs:
        ctrl.set_trajectory(tr)
    sim = mech.create_plant_simulator(plant, period=period, substeps=substeps, initial_pose=initial_pose,
                                      initial_velocity=initial_velocity)
    sim.reset(initial_pose, initial_velocity, time=start_time)
    pending: list[Event] = sorted(events, key=lambda ev: ev[0])
    applied: list[float] = []
    retimer = FaultRetimer(nominal, trajs, period) if retime_on_fault else None

    rows = _Series(steps, n, m)
    error = None
    wall0 = _time.perf_counter()
    k = 0
    while k < steps:
        stamp = start_time + k * period
        while pending and pending[0][0] <= stamp + 1e-12:
            applied.append(pending[0][0])
            pending.pop(0)[1](ctrl)
        readings = sim.read()
        # the efforts as the drives report them, as joint_states carries them to the node
        reported = readings.efforts if readings.reported_efforts is None else readings.reported_efforts
        out = ctrl.step(stamp, readings.positions, readings.velocities, reported)
        rows.t[k] = stamp
        rows.pose[k] = sim.pose
        rows.positions[k] = readings.positions
        rows.torques[k] = out.torques
        rows.sat[k] = out.saturated
        rows.ctime[k] = out.compute_time
        rows.status[k] = out.status
        if out.reference is not None:
            rows.ref[k] = out.reference.pose
        if out.estimate is not None:
            rows.est[k] = out.estimate.pose
            rows.resid[k] = out.estimate.residual_norm
        if retimer is not None and retimer.after_step(ctrl, stamp) and until_end:
            # a re-timed rest ends later: run to its end as to the planned one's
            steps = max(steps, int(round((trajs[-1].end_time - start_time + END_MARGIN) / period)))
            if steps > rows.size:
                rows.grow(steps)
        k += 1
        try:
            sim.step(out.torques)
        except PlantError as exc:
            error = str(exc)
            break
    wall = _time.perf_counter() - wall0
    done = k
    planner = ReferenceFollower(*mech.soft_limits)
    planner.hold(initial_pose)
    for tr in trajs:
        planner.add(tr)
    r = rows
    planned = planner.sample_many(r.t[:done], clamp=False)[0]
    return RunResult(r.t[:done], r.pose[:done], r.ref[:done], planned, r.torques[:done], r.est[:done],
                     r.positions[:done], r.resid[:done], r.sat[:done], r.ctime[:done], r.status[:done], period,
                     settings.strategy, settings,
                     nominal, plant, wall, error, applied, [] if retimer is None else retimer.results,
                     list(ctrl.faults))


#: A run without a duration lasts until the last trajectory's end plus this [s].
END_MARGIN = 0.2


class _Series:
    """The per-step arrays of a run (rows as ``RunResult``'s), grown when a re-timed
    trajectory makes the run longer; rows not written keep their fill (NaN: no reference or
    estimate at that step)."""

    def __init__(self, steps: int, n: int, m: int):
        # name: (row shape, fill, dtype)
        self._layout = {"t": ((), 0.0, float), "pose": ((m,), 0.0, float), "ref": ((m,), np.nan, float),
                        "torques": ((n,), 0.0, float), "est": ((m,), np.nan, float),
                        "positions": ((n,), 0.0, float), "resid": ((), np.nan, float),
                        "sat": ((n,), False, bool), "ctime": ((), 0.0, float), "status": ((), None, object)}
        self.size = 0
        self.grow(steps)

    def grow(self, steps: int) -> None:
        for name, (shape, fill, dtype) in self._layout.items():
            new = np.full((steps, *shape), fill, dtype=dtype)
            if self.size:
                new[:self.size] = getattr(self, name)
            setattr(self, name, new)
        self.size = steps


class FaultRetimer:
    """The planner node's answer to a drive torque fault, in process: when the controller
    starts commanding a drive zero (it reports that at once, before it told the fault's
    kind), the rest of the trajectory in force is re-timed for the drives left and handed to
    the controller (it takes over at its start, the first knot ``DEFAULT_LEAD`` after that
    step). The new trajectories are appended to ``trajectories`` (so that the planned
    reference of the run includes them)."""

    def __init__(self, model, trajectories: list[Trajectory], period: float):
        self.model, self.trajectories, self.period = model, trajectories, period
        self.failed = np.zeros(mechanism_of(model).num_drives, dtype=bool)
        self.failed_count = 0           # the monitor's drive_faults last seen
        self.results: list[Any] = []

    def after_step(self, ctrl: Controller, stamp: float) -> bool:
        """React to the drives the step stopped using; True when a re-timed trajectory was handed over."""
        monitor = ctrl.monitor
        if monitor is None or not self.trajectories or monitor.drive_faults == self.failed_count:
            return False
        failed = monitor.failed_drives.copy()
        newly = failed & ~self.failed
        self.failed, self.failed_count = failed, monitor.drive_faults
        if not (newly & ~monitor.locked_drives).any() or (~failed).sum() < mechanism_of(self.model).num_task:
            return False
        from crosshead_planner.retime import retime_after_fault
        running = max((tr for tr in self.trajectories if tr.start_time <= stamp + 1e-12),
                      key=lambda tr: tr.start_time, default=self.trajectories[0])
        result = retime_after_fault(running, self.model, ~failed, stamp, period=self.period)
        if result is None or result.time_scale == 1.0:      # ended, or the drives left suffice
            return False
        self.results.append(result)
        self.trajectories.append(result.trajectory)
        ctrl.set_trajectory(result.trajectory)
        return True


def run_many(plant, reference, strategies: Sequence[str], settings: ControllerSettings | None = None,
             **kwargs) -> dict[str, RunResult]:
    """The same run for several strategies (``crosshead compare``): name -> result."""
    base = ControllerSettings.for_mechanism(mechanism_of(plant.model)) if settings is None else settings
    return {name: run(plant, reference, base.replace(strategy=name), **kwargs) for name in strategies}
