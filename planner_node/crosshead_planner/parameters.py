"""The planner node's parameters: one table, and their translation into planner settings.

Plain Python (no rclpy): the node declares every entry of :func:`parameter_specs` with its
description and range and calls these functions on every change, so the rules are testable
without ROS. Each raises only planner errors (``InputError`` or ``LimitsError``, both
``PlannerError``), naming the parameter, what was expected and what came.

The table has two parts: :data:`PARAMETERS`, the same for every robot (among them
``robot_file`` and ``mechanism``, which choose the robot), and :func:`mechanism_specs`, which
the robot's mechanism fixes: the rate and acceleration limits of its third task coordinate
(``omega_max``, ``alpha_max``), one threshold per margin figure (named like the figure,
defaults from ``Mechanism.margin_thresholds``; the Crosshead's are ``leg_margin``,
``platform_margin``, ``inverse_condition``) and its ``geometry.*`` arrays.

A 0 for a limit, ``laps``, ``torque_fraction`` or ``knot_period`` means the scenario's value
(Ts for the knot period). ``geometry.*`` (DESIGN §3) default to the robot file; a new set
must reach the home pose. ``geometry_apply_time`` is accepted for the calibration node's
atomic calls and changes nothing here: a new geometry is used for the plans made after it.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import DEFAULT_MECHANISM, Mechanism, get_mechanism, mechanism_names, mechanism_of
from crosshead_model.parameter_spec import ParameterSpec

from .errors import InputError, PlannerError
from .feasibility import MarginSettings
from .messages import MAX_WAYPOINTS
from .planner import MAX_KNOTS, PlannerSettings
from .scenarios import DEFAULT_SCENARIO, Scenario, all_scenario_names, get_scenario
from .time_law import Limits

LIMIT_NAMES = ("v_max", "a_max", "j_max", "omega_max", "alpha_max")
#: Largest |entry| of a geometry.* parameter [m or rad]: far beyond any robot of this kind,
#: small enough that the kinematics cannot overflow.
GEOMETRY_LIMIT = 10.0
#: Smallest non-zero override of each limit [m/s, m/s^2, m/s^3, and the third coordinate's
#: unit per s and s^2]: slower laws last longer than any plan may (``max_knots``) and only
#: overflow the time law.
MIN_LIMIT = 1e-3
#: Range of a margin threshold.
MARGIN_RANGE = (0.0, 0.99)

PARAMETERS = (
    ParameterSpec("scenario", "", f"preset scenario: {', '.join(all_scenario_names())}; '' = the mechanism's "
                  f"default ({DEFAULT_SCENARIO} for the Crosshead)", read_only=True),
    ParameterSpec("path_file", "", "YAML path file; overrides scenario when set", read_only=True),
    ParameterSpec("start_time", 0.5, "absolute sim time of the trajectory start [s]", 0.0, 1e9, read_only=True),
    ParameterSpec("period", 0.002, "control period Ts [s]; drive efforts are checked at this period", 1e-4, 1.0),
    ParameterSpec("knot_period", 0.0, "time between knots [s], a multiple of period; 0 = period", 0.0, 1.0),
    ParameterSpec("laps", 0, "lap count; 0 = the scenario's", 0, 1000, read_only=True),
    ParameterSpec("torque_fraction", 0.0, "allowed share of the drive effort limit; 0 = the scenario's", 0.0, 1.0),
    ParameterSpec("v_max", 0.0, "path speed limit [m/s]; 0 = the scenario's", 0.0, 100.0),
    ParameterSpec("a_max", 0.0, "total acceleration limit [m/s^2]; 0 = the scenario's", 0.0, 1e4),
    ParameterSpec("j_max", 0.0, "jerk limit along the path [m/s^3]; 0 = the scenario's", 0.0, 1e7),
    ParameterSpec("blend_radius", 0.02, "arc radius at path_request corners [m]; 0 = stop there", 0.0, 1.0),
    ParameterSpec("request_hold", 0.5, "rest after a path_request's motion [s]", 0.0, 3600.0),
    ParameterSpec("max_waypoints", MAX_WAYPOINTS, "most poses a path_request may have; more are refused unread",
                  1, 100_000),
    ParameterSpec("max_knots", MAX_KNOTS, "most knots a plan may have; a longer plan is refused", 1, 10_000_000),
    ParameterSpec("geometry_apply_time", 0.0, "sim time the calibration node gives with a geometry [s]; the "
                  "planner uses a new geometry for the plans made after it, whatever this says", 0.0, 1e9),
    ParameterSpec("retime_on_fault", True, "when the controller reports a drive torque fault, re-time the rest of "
                  "the running trajectory for the drives left (a stop on the path when none fits)"),
    ParameterSpec("fault_lead", 0.04, "time from the state that showed a drive fault to the re-timed trajectory's "
                  "start [s] (it must reach the controller before)", 0.0, 1.0),
    ParameterSpec("fault_torque_fraction", 0.8, "share of the drive limits the re-timed rest may use", 0.05, 1.0),
    ParameterSpec("controller_name", "controller_node", "node name of the controller whose per-drive /diagnostics "
                  "statuses report drive faults", read_only=True),
    ParameterSpec("frame_id", "world", "frame of planned_path and the trajectory header", read_only=True),
    ParameterSpec("diagnostics_period", 1.0, "period of /diagnostics [s] (wall time)", 0.05, 3600.0,
                  read_only=True),
    ParameterSpec("robot_file", "", "nominal robot YAML of any mechanism (the file names it); '' = the default "
                  "robot of `mechanism`", read_only=True),
    ParameterSpec("mechanism", "", f"mechanism of the robot ({', '.join(mechanism_names())}); '' = the robot file's, "
                  "or the Crosshead without a file; must match the robot file's", read_only=True),
)


def limit_specs(mechanism: Mechanism) -> list[ParameterSpec]:
    """``omega_max`` and ``alpha_max``: the rate and acceleration limits of the third task
    coordinate, in its unit."""
    third = mechanism.task[2]
    return [
        ParameterSpec("omega_max", 0.0, f"{third.name} rate limit [{third.unit}/s]; 0 = the scenario's", 0.0, 1e3),
        ParameterSpec("alpha_max", 0.0, f"{third.name} acceleration limit [{third.unit}/s^2]; 0 = the scenario's",
                      0.0, 1e5),
    ]


def margin_specs(mechanism: Mechanism) -> list[ParameterSpec]:
    """One threshold per margin figure of the mechanism, named like the figure.

    Raises:
        ValueError: a figure named like a parameter of :data:`PARAMETERS` (a defect of the
            mechanism, not of a value).
    """
    taken = {spec.name for spec in PARAMETERS} | set(LIMIT_NAMES)
    specs = []
    for name, default in mechanism.margin_thresholds.items():
        if name in taken or name.startswith("geometry."):
            raise ValueError(f"margin figure {name!r} of the {mechanism.name} mechanism is named like a planner "
                             "parameter")
        specs.append(ParameterSpec(name, float(default), f"smallest {name.replace('_', ' ')} along a path "
                                   f"(0..1, 1 far from trouble; a {mechanism.name} workspace figure)",
                                   *MARGIN_RANGE))
    return specs


def geometry_specs(model: Any) -> list[ParameterSpec]:
    """The ``geometry.*`` double arrays of the model's mechanism, one entry per drive,
    defaults from ``model``, entries within +-``GEOMETRY_LIMIT``."""
    mech = mechanism_of(model)
    n = mech.num_drives
    specs = []
    for name, value in mech.geometry_parameters(model).items():
        what = mech.geometry_docs.get(name.removeprefix("geometry."), "[m or rad]")
        specs.append(ParameterSpec(name, value, f"nominal {name} per drive 1..{n}: {what}; runtime updates apply "
                                                "to plans made after the change", -GEOMETRY_LIMIT, GEOMETRY_LIMIT))
    return specs


def mechanism_specs(model: Any) -> list[ParameterSpec]:
    """The parameters the model's mechanism fixes: third-coordinate limits, margin
    thresholds, geometry."""
    mech = mechanism_of(model)
    return limit_specs(mech) + margin_specs(mech) + geometry_specs(model)


def parameter_specs(model: Any) -> list[ParameterSpec]:
    """Every parameter of the planner node for a robot model of any mechanism."""
    return list(PARAMETERS) + mechanism_specs(model)


def check_changes(specs: Mapping[str, ParameterSpec], changes: Mapping[str, Any], *, running: bool = True) -> None:
    """Check each changed value on its own: declared, writable while ``running``, the type,
    length and range of its spec.

    Raises:
        InputError: the first bad one, named.
    """
    for name, value in changes.items():
        spec = specs.get(name)
        if spec is None:
            raise InputError(f"parameter '{name}' is not declared by planner_node")
        if running and spec.read_only:
            raise InputError(f"parameter '{name}' is read-only: it is fixed once the node runs")
        reason = spec.check(value)
        if reason is not None:
            raise InputError(reason)


def settings_from_values(values: Mapping[str, Any], scenario: Scenario | None,
                         mechanism: Mechanism | None = None) -> PlannerSettings:
    """PlannerSettings from the parameter values (0 = the scenario's, as the table says).

    The margin thresholds are the values named like ``mechanism``'s figures (default: the
    scenario's mechanism, else the Crosshead).

    Raises:
        PlannerError: a value is missing or invalid; cross-field rules (the knot period a
            multiple of the period) included.
    """
    mech = mechanism or get_mechanism(scenario.mechanism if scenario else DEFAULT_MECHANISM)
    try:
        period = float(values["period"])
        knot = float(values["knot_period"]) or period
        fraction = float(values["torque_fraction"]) or (scenario.torque_fraction if scenario else 0.8)
        margins = MarginSettings({name: float(values[name]) for name in mech.margin_thresholds})
        return PlannerSettings(period=period, knot_period=knot, torque_fraction=fraction, margins=margins)
    except PlannerError:
        raise
    except KeyError as exc:
        raise InputError(f"parameter {exc.args[0]!r} is missing") from None
    except (TypeError, ValueError, OverflowError, ZeroDivisionError) as exc:
        raise InputError(f"parameters cannot make planner settings: {exc}") from None


def limits_from_values(values: Mapping[str, Any], scenario: Scenario | None) -> Limits:
    """The time-law limits: the scenario's with the non-zero overrides.

    Raises:
        PlannerError: a value is missing or not a positive finite number.
    """
    base = scenario.limits if scenario else get_scenario(DEFAULT_SCENARIO).limits
    for name in LIMIT_NAMES:
        value = values.get(name)
        if isinstance(value, (int, float)) and 0.0 < value < MIN_LIMIT:
            raise InputError(f"parameter '{name}': expected 0 (the scenario's) or at least {MIN_LIMIT:g}, "
                             f"got {value!r}")
    try:
        return base.with_overrides(**{k: float(values[k]) for k in LIMIT_NAMES})
    except PlannerError:
        raise
    except KeyError as exc:
        raise InputError(f"parameter {exc.args[0]!r} is missing") from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"limits: {exc}") from None


def model_from_values(base: Any, values: Mapping[str, Any]) -> Any:
    """``base`` with the geometry the ``geometry.*`` values describe (others are ignored),
    through its mechanism's ``with_geometry_parameters``.

    Raises:
        InputError: a field without one finite entry per drive, a geometry the mechanism
            refuses (e.g. non-positive arm lengths), or one with which the home pose is
            unreachable.
    """
    mech = mechanism_of(base)
    params = {k: v for k, v in values.items() if k.startswith("geometry.")}
    try:
        model = mech.with_geometry_parameters(base, {k: [float(x) for x in v] for k, v in params.items()})
    except (CrossheadError, TypeError, ValueError) as exc:
        raise InputError(str(exc)) from None
    try:
        with np.errstate(all="ignore"):
            mech.inverse_kinematics(model, mech.home_pose(model))
    except (CrossheadError, ValueError, ArithmeticError) as exc:
        reason = getattr(exc, "reason", str(exc))
        raise InputError(f"with this geometry the home pose is unreachable: {reason}") from None
    return model


def geometry_values(model: Any) -> dict[str, list[float]]:
    """The ``geometry.*`` values of a model, in the mechanism's ``geometry_fields`` order."""
    return mechanism_of(model).geometry_parameters(model)
