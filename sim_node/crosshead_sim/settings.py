"""Settings of the sim node: one table of parameters, and the checks across them.

Plain Python (no rclpy): the node declares each entry of :data:`PARAMETERS` as a ROS
parameter with its description and range, and runs :func:`validate` on every change (at
start-up and at run time), so the rules live in one place and are testable without ROS.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from crosshead_model.parameter_spec import ParameterSpec

MODES = ("lockstep", "free_run")


class SettingsError(ValueError):
    """A parameter value is invalid; ``field`` names the parameter."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("autostart", True, "configure and activate the drives at start (a managed node: false "
                  "leaves it unconfigured for a bringup that drives the transitions)", read_only=True),
    ParameterSpec("period", 0.002, "control period Ts [s]; states are stamped k * Ts", 1e-4, 1.0, True),
    ParameterSpec("substeps", 0, "RK4 substeps per period; 0 = automatic from the friction stiffness",
                  0, 10000, True),
    ParameterSpec("mode", "lockstep", "lockstep (wait for each stamped command) or free_run (wall clock)",
                  read_only=True),
    ParameterSpec("real_time_factor", 1.0, "free_run: sim seconds per wall second", 0.01, 100.0),
    ParameterSpec("command_timeout", 0.5, "lockstep: re-publish the state after this wall time without "
                  "its command [s]", 0.001, 3600.0),
    ParameterSpec("stop_timeout", 10.0, "lockstep: give up after this wall time without the command of a "
                  "state [s]; must be >= command_timeout", 0.001, 86400.0),
    ParameterSpec("start_timeout", 0.0, "lockstep: give up when no command at all came within this wall "
                  "time [s]; 0 = wait for a controller forever", 0.0, 86400.0),
    ParameterSpec("watchdog_timeout", 0.05, "free_run: a command older than this sim time gives zero "
                  "torque [s]", 1e-4, 3600.0),
    ParameterSpec("plant_file", "", "plant YAML (true robot and sensors; it names its mechanism); empty = the "
                  "default plant of mechanism", read_only=True),
    ParameterSpec("mechanism", "", "the robot's mechanism (crosshead, delta_3prs); empty = the plant file's, or "
                  "the Crosshead", read_only=True),
    ParameterSpec("seed", -1, "overrides the plant file's seed when >= 0", -1, 2**31 - 1, True),
    ParameterSpec("initial_pose", [0.0, 0.0, 0.0], "start pose [x m, y m, psi rad]; also the pose the "
                  "reset service returns to (a change applies at the next reset); on another mechanism "
                  "its task coordinates, by default its home pose"),
    ParameterSpec("backend", "simulated", "drive backend by registry name (see crosshead_sim.backend)",
                  read_only=True),
    ParameterSpec("duration", 0.0, "stop after this sim time and exit 0 [s]; 0 = run until stopped",
                  0.0, 1e7),
    ParameterSpec("clock_period", 0.0, "least sim time between two /clock messages [s]; 0 = every step. "
                  "Each node on sim time handles every /clock message, so a suite of many nodes runs "
                  "faster with a coarser clock (crosshead run: 0.02)", 0.0, 1.0, True),
    ParameterSpec("publish_markers", True, "publish robot_markers (arms, joints, platform)"),
    ParameterSpec("marker_rate", 30.0, "robot_markers rate in sim time [Hz]", 0.1, 1000.0),
    ParameterSpec("diagnostics_period", 1.0, "/diagnostics period in wall time [s]", 0.05, 3600.0),
    ParameterSpec("wait_for_subscribers", 0, "publish the first state only once joint_states has this many "
                  "subscribers (controller, calibration, recorder: none of them misses the start)", 0, 1000, True),
    ParameterSpec("horizon_timeout", 30.0, "lockstep: longest wall time a node of horizon_nodes may hold a "
                  "state; then it is no longer waited for [s]", 0.01, 86400.0),
    ParameterSpec("start_delay", 0.5, "with wait_for_subscribers: wall time to wait after they are there, so "
                  "a recorder's subscriptions to the other topics come up too [s]", 0.0, 600.0, True),
)

SPECS: dict[str, ParameterSpec] = {spec.name: spec for spec in PARAMETERS}


def parameters(mechanism=None) -> tuple[ParameterSpec, ...]:
    """The table for a robot of ``mechanism`` (None: the Crosshead's ``PARAMETERS``): the
    initial pose defaults to its home pose, in its task coordinates."""
    if mechanism is None:
        return PARAMETERS
    coords = ", ".join(f"{c.name} {c.unit}" for c in mechanism.task)
    home = [float(v) for v in mechanism.home_pose(mechanism.default_robot())]
    pose = dataclasses.replace(SPECS["initial_pose"], default=home, description=(
        f"start pose [{coords}]; also the pose the reset service returns to (a change applies at the next reset)"))
    return tuple(pose if spec.name == "initial_pose" else spec for spec in PARAMETERS)


def defaults() -> dict[str, Any]:
    """Parameter name -> default value (lists copied)."""
    return {s.name: (list(s.default) if isinstance(s.default, list) else s.default) for s in PARAMETERS}


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def validate(values: Mapping[str, Any], mechanism=None) -> None:
    """Check a complete set of parameter values (for a robot of ``mechanism``; None: the Crosshead).

    Ranges are checked here too (not only by the ROS descriptors), so that plain-Python
    users get the same rules.

    Raises:
        SettingsError: the first invalid value, naming the parameter, what was expected and
            what came.
    """
    for spec in PARAMETERS:
        if spec.name not in values:
            raise SettingsError(spec.name, "missing")
        value = values[spec.name]
        if spec.low is not None:
            if not _finite(value):
                raise SettingsError(spec.name, f"expected a finite number, got {value!r}")
            if not spec.low <= value <= spec.high:
                raise SettingsError(spec.name, f"expected {spec.low} .. {spec.high}, got {value}")
    if values["mode"] not in MODES:
        raise SettingsError("mode", f"expected one of {', '.join(MODES)}, got {values['mode']!r}")
    period_ns = round(values["period"] * 1e9)
    if abs(period_ns * 1e-9 - values["period"]) > 1e-15 + 1e-12 * values["period"]:
        raise SettingsError("period", f"expected a whole number of nanoseconds, got {values['period']!r}")
    pose = list(values["initial_pose"])
    size, coords = 3, "x m, y m, psi rad"
    if mechanism is not None:
        size, coords = mechanism.num_task, ", ".join(f"{c.name} {c.unit}" for c in mechanism.task)
    if len(pose) != size or not all(_finite(v) for v in pose):
        raise SettingsError("initial_pose", f"expected {size} finite numbers [{coords}], got {pose}")
    if values["stop_timeout"] < values["command_timeout"]:
        raise SettingsError("stop_timeout", f"must be >= command_timeout ({values['command_timeout']} s), "
                            f"got {values['stop_timeout']} s")
    if not isinstance(values["backend"], str) or not values["backend"]:
        raise SettingsError("backend", f"expected a backend name, got {values['backend']!r}")


def period_ns(values: Mapping[str, Any]) -> int:
    """The control period in whole nanoseconds."""
    return int(round(values["period"] * 1e9))
