"""The suite as the bringup composes it: its nodes, the scenarios' run settings, and the
parameters each node gets for a run (the same names as the launch file's parameters YAML).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from crosshead_ros import qos

from .launcher import NodeSpec

NAMESPACE = "/crosshead"

#: Start order: the recorder first (it must see everything), the sim last (it starts the loop).
NODES = (
    NodeSpec("recorder_node", "crosshead_bringup", "recorder_node", "crosshead_bringup.recorder_node"),
    NodeSpec("calibration_node", "crosshead_calibration", "calibration_node",
             "crosshead_calibration.calibration_node"),
    NodeSpec("planner_node", "crosshead_planner", "planner_node", "crosshead_planner.planner_node"),
    NodeSpec("controller_node", "crosshead_controller", "controller_node", "crosshead_controller.controller_node"),
    NodeSpec("sim_node", "crosshead_sim", "sim_node", "crosshead_sim.sim_node"),
)


#: The managed (lifecycle) nodes: the bringup configures them, activates the controller and
#: then the drive node, and deactivates them at the end (autostart false).
MANAGED_NODES = ("controller_node", "sim_node")
#: The nodes a lockstep step passes through; a run gives them a CPU of their own.
LOOP_NODES = ("sim_node", "controller_node")
#: Loop modes of a run: lockstep on sim time, or free-run at real time.
MODES = ("lockstep", "free_run")
#: Free-run: sim time at which the trajectory starts [s]. Sim time runs from the drive
#: node's configure on; the loop must be active before the reference moves, and the nodes
#: take a second or so from configure to active.
FREE_RUN_START_TIME = 2.0


@dataclass(frozen=True)
class ScenarioSettings:
    """How a scenario runs: the planner preset, the control period and the default strategy.

    Attributes:
        name: scenario name (DESIGN §9).
        planner_scenario: the planner's preset that gives the path and time law.
        period: control period Ts [s].
        strategy: default control strategy.
        controller: extra controller parameters.
        calibration_apply: let the calibration node apply its estimate during the run.
        planner: extra planner parameters (e.g. laps).
        start_time: absolute sim time the trajectory starts at [s].
    """

    name: str
    planner_scenario: str
    period: float = 0.002
    strategy: str = "idc"
    controller: dict[str, Any] = field(default_factory=dict)
    calibration_apply: bool = False
    planner: dict[str, Any] = field(default_factory=dict)
    start_time: float = 0.2
    description: str = ""

    @property
    def mechanism(self) -> str:
        """The mechanism the scenario's path is made for (the planner preset's)."""
        from crosshead_planner.scenarios import get_scenario
        return get_scenario(self.planner_scenario).mechanism


SCENARIOS: dict[str, ScenarioSettings] = {s.name: s for s in (
    ScenarioSettings("stadium", "stadium", description="two laps of the stadium, torques near 3 N m"),
    ScenarioSettings("stadium_fast", "stadium_fast",
                     description="the stadium at the drive limit: time scaling, saturation, constraints"),
    ScenarioSettings("paper", "stadium", period=0.01, strategy="gpc",
                     controller={"gains.gpc.horizon": 10.0, "gains.gpc.prediction_multiple": 1.0,
                                 "gains.gpc.penalty": 1e-10, "gains.gpc.paper_units": 1.0,
                                 "gains.gpc.feedforward": 0.0},
                     description="the GPC setting of the source paper: Ts 10 ms, N 10, lambda 1e-10"),
    ScenarioSettings("calibration", "calibration", calibration_apply=True,
                     description="a tour of the poses that tell the most about the geometry; online calibration"),
    # two laps: one solve more than a single lap allows before the estimate converges
    ScenarioSettings("calibration_legacy", "calibration_legacy", calibration_apply=True, planner={"laps": 2},
                     description="the first calibration motion, for comparison; online calibration"),
    ScenarioSettings("circle", "circle"),
    ScenarioSettings("square", "square"),
    ScenarioSettings("figure_eight", "figure_eight"),
    ScenarioSettings("hold", "hold"),
    ScenarioSettings("delta_square", "delta_square", strategy="pd_computed_torque",
                     description="Delta 3-PRS: a square of side 0.08 m at z = 0.10 m"),
    ScenarioSettings("delta_helix", "delta_helix", strategy="pd_computed_torque",
                     description="Delta 3-PRS: two turns of radius 0.04 m rising from z = 0.08 to 0.13 m"),
)}


def scenario_names(mechanism: str | None = None) -> list[str]:
    """The scenarios of a mechanism (None: all), sorted."""
    return sorted(name for name, s in SCENARIOS.items() if mechanism is None or s.mechanism == mechanism)


def resolve_scenario(scenario: str | None, mechanism: str | None) -> str:
    """The scenario a run or comparison uses: the one named, else the mechanism's default.

    Raises:
        ValueError: an unknown scenario, or one made for another mechanism than ``mechanism``
            (the message lists that mechanism's scenarios).
    """
    name = scenario or default_scenario(mechanism or "crosshead")
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(sorted(SCENARIOS))}")
    own = SCENARIOS[name].mechanism
    if mechanism is not None and own != mechanism:
        raise ValueError(f"scenario {name} is a {own} scenario; {mechanism} runs "
                         f"{', '.join(scenario_names(mechanism))}")
    return name


def default_scenario(mechanism: str) -> str:
    """The scenario ``crosshead run --mechanism NAME`` runs when none is named."""
    from crosshead_planner.scenarios import default_scenario as planner_default
    return planner_default(mechanism)


def start_time(settings: ScenarioSettings, mode: str = "lockstep") -> float:
    """Sim time at which the scenario's trajectory starts in a run of this mode [s]."""
    return FREE_RUN_START_TIME if mode == "free_run" else settings.start_time


def node_parameters(settings: ScenarioSettings, *, strategy: str, seed: int, duration: float,
                    bag_dir: str, plant_file: str = "", robot_file: str = "",
                    calibration_output: str = "", calibration: bool = True,
                    mode: str = "lockstep", backend: str = "simulated") -> dict[str, dict[str, Any]]:
    """Parameters per node name for one run (``use_sim_time`` everywhere).

    Every node that knows the robot gets the scenario's ``mechanism`` (a robot or plant file
    of another mechanism is then refused by the node that reads it).

    Args:
        calibration: start the calibration node.
        backend: the drive node's backend by registry name.
        mode: "lockstep", or "free_run": the drive node follows the wall clock, nothing
            holds the loop (no lockstep horizons), the trajectory starts at
            FREE_RUN_START_TIME.

    The sim waits for the lockstep horizons of the recorder (so that it never runs so far
    ahead that a writer history overflows before the bag has the message) and, when it
    applies its estimate during the run, of the calibration node (so that the estimate lands
    at the same step in every run): the run is the same on any machine, however loaded.
    """
    common = {"use_sim_time": True}
    model = {"mechanism": settings.mechanism, **({"robot_file": robot_file} if robot_file else {})}
    controller = {**common, **model, "strategy": strategy, "period": settings.period, "autostart": False}
    controller.update(settings.controller if strategy == settings.strategy else {})
    # /clock at 50 Hz of sim time: every node on sim time handles each one (at every step,
    # they cost the loop a third of its speed)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    sim = {**common, "autostart": False, "mode": mode, "backend": backend, "period": settings.period, "seed": seed,
           "clock_period": 0.02,
           "plant_file": plant_file, "mechanism": settings.mechanism, "duration": duration,
           # crosshead run activates the sim once every node is connected
           "wait_for_subscribers": 0, "start_delay": 0.0}
    params = {
        # a chunk closed every second at least: a killed recorder loses at most that much
        # and never more than 1 s of sim time behind the loop (the writers keep 4 s)
        "recorder_node": {**common, "output": bag_dir, "flush_period": 1.0, "lockstep_lag": 1.0,
                          "discovery_period": 0.1},
        # the final solve, with every sample, once the run's last state has been taken
        "calibration_node": {**common, **model, "apply": settings.calibration_apply, "final_time": duration,
                             **({"output_file": calibration_output} if calibration_output else {})},
        "planner_node": {**common, **model, "scenario": settings.planner_scenario,
                         "start_time": start_time(settings, mode), "period": settings.period, **settings.planner},
        "controller_node": controller,
        "sim_node": sim,
    }
    if not calibration:
        del params["calibration_node"]
    if mode == "free_run":          # nothing holds a free-running loop
        sim["real_time_factor"] = 1.0
        controller["state_queue_depth"] = qos.FREE_RUN_DEPTH
        return params
    sim["horizon_nodes"] = ["recorder_node"]
    if calibration and settings.calibration_apply:
        sim["horizon_nodes"].append("calibration_node")
    return params
