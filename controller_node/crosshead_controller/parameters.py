"""The controller node's parameters: one table, and their translation into settings.

Plain Python (no rclpy): the node declares every entry of :func:`parameter_specs` as a ROS
parameter with its description and range, and turns a full set of values into
``ControllerSettings`` and a geometry with :func:`settings_from_values` on every change.
The rules are those of ``crosshead_controller.settings``, the one place that owns them: the
defaults, descriptions and ranges of the settings' parameters come from its tables, a single
value is checked by its ``check_value`` and a whole change by ``ControllerSettings.validate``,
so a parameter is refused with the same message as the same value given through the API.
The only checks of this module's own are the ROS ones: the value's type, and for the
node-only and ``geometry.*`` parameters their ranges.

Names:
- ``strategy``, ``redundancy``, ``period``, ``torque_limit`` (0: the robot file's),
  ``antibacklash_sign``, ``antibacklash_min``, ``preload``, ``bumpless_time``,
  ``velocity_source``, ``velocity_filter_time``, ``workspace_lower``, ``workspace_upper``,
  ``fault_detection``;
- ``gains.<strategy>.<gain>`` for every strategy that declares ``GAINS`` (e.g.
  ``gains.idc.kp`` = [kx, ky, kpsi]);
- ``geometry.<field>`` (DESIGN §3), the fields of the robot's mechanism, initialised from
  ``robot_file``, every entry within +-``GEOMETRY_LIMIT``;
- node-only: ``robot_file``, ``mechanism``, ``publish_effort_commands``, ``state_timeout``,
  ``diagnostics_period``, ``compute_window``, ``warn_period``, ``max_trajectory_points``,
  ``max_state_gap``, ``geometry_apply_time``.

Every function here raises ``SettingsError`` (a ``ValueError``) for a bad value, with the
parameter's name, what was expected and what came.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from crosshead_model.errors import CrossheadError
from crosshead_model.mechanism import Mechanism, mechanism_of
from crosshead_model.parameter_spec import ParameterSpec
from crosshead_ros.conversions import MAX_TRAJECTORY_POINTS

from .errors import SettingsError
from .settings import FIELD_SPECS, ControllerSettings, check_value, field_spec, gain_defaults
from .strategy import strategy_gains, strategy_names

#: Largest |entry| of a geometry.* parameter [m or rad]: far beyond any robot of this kind,
#: small enough that the kinematics cannot overflow.
GEOMETRY_LIMIT = 10.0


def _field(name: str, mechanism: Mechanism) -> ParameterSpec:
    """The parameter of a ``ControllerSettings`` field: default, description and range of
    ``settings.field_spec`` (lists carry no ROS range: ``check_value`` checks their entries;
    a flag is a double, 0 or 1, as the strategies' flags are)."""
    spec = field_spec(name, mechanism)
    if isinstance(spec.default, tuple):
        return ParameterSpec(name, [float(v) for v in spec.default], spec.description)
    if isinstance(spec.default, str):
        return ParameterSpec(name, spec.default, spec.description)
    return ParameterSpec(name, float(spec.default), spec.description, spec.low, spec.high)


def _base_specs(mechanism: Mechanism) -> list[ParameterSpec]:
    fields = [_field(name, mechanism) for name in (
        "redundancy", "period", "torque_limit", "antibacklash_sign", "antibacklash_min", "preload",
        "bumpless_time", "velocity_source", "velocity_filter_time", "workspace_lower", "workspace_upper",
        "fault_detection")]
    return [
        ParameterSpec("strategy", ControllerSettings().strategy,
                      f"control strategy, one of {', '.join(strategy_names())}"),
        *fields,
        ROBOT_FILE, MECHANISM,
        ParameterSpec("publish_effort_commands", False,
                      "also publish effort_controller/commands (Float64MultiArray; free-run with ros2_control)",
                      read_only=True),
        ParameterSpec("state_timeout", 0.1,
                      "wall time without joint_states after which the node says so and sends zero torque on "
                      "effort_controller/commands [s]", 1e-3, 3600.0),
        ParameterSpec("state_queue_depth", 10,
                      "joint_states kept until the controller takes them; a free-run loop keeps 2, the newest, so "
                      "that a lag never turns into a queue of old states", 1, 10000, read_only=True),
        ParameterSpec("diagnostics_period", 1.0, "/diagnostics period, wall time [s]", 0.05, 3600.0),
        ParameterSpec("compute_window", 1000, "steps the compute-time percentiles cover", 10, 1000000,
                      read_only=True),
        ParameterSpec("warn_period", 2.0, "least wall time between two warnings of one kind [s]", 0.0, 3600.0),
        ParameterSpec("max_trajectory_points", MAX_TRAJECTORY_POINTS,
                      "most points a trajectory message may have; a longer one is refused unread", 1, 10_000_000),
        ParameterSpec("max_state_gap", 1.0,
                      "a joint state stamped more than this after the last answered one is refused [s sim time]",
                      1e-3, 1e9),
        ParameterSpec("geometry_apply_time", 0.0,
                      "sim time at which geometry.* set in the same atomic call are swapped in (the first "
                      "state stamped at or after it) [s]; 0 = at the next step", 0.0, 1e9),
    ]


def gain_specs(mechanism: Mechanism | None = None) -> list[ParameterSpec]:
    """``gains.<strategy>.<gain>`` for every gain a registered strategy declares as a parameter
    (a double, or a list of doubles; integers and flags are doubles too), with the defaults
    for a robot of ``mechanism``."""
    out = []
    for name in strategy_names():
        defaults = gain_defaults(name, mechanism)
        for gain, spec in strategy_gains(name).items():
            if not spec.parameter:
                continue
            value = defaults[gain]
            default = [float(v) for v in value] if isinstance(value, (tuple, list)) else float(value)
            rng = f"; range [{spec.low:g}, {spec.high:g}]"
            size = f" ({spec.size} entries)" if spec.size > 1 else ""
            kind = {"integer": "; an integer", "flag": "; 0 or 1"}.get(spec.kind, "")
            out.append(ParameterSpec(f"gains.{name}.{gain}", default, spec.description + size + rng + kind,
                                     spec.low, spec.high))
    return out


def geometry_specs(model) -> list[ParameterSpec]:
    """The ``geometry.*`` double arrays of the model's mechanism (DESIGN §3), defaults from ``model``."""
    mech = mechanism_of(model)
    drives = f", drives 1..{mech.num_drives}"
    return [ParameterSpec(name, value, mech.geometry_docs.get(name.removeprefix("geometry."), name) + drives,
                          -GEOMETRY_LIMIT, GEOMETRY_LIMIT)
            for name, value in mech.geometry_parameters(model).items()]


def parameter_specs(model) -> list[ParameterSpec]:
    """All parameters of the controller node for a robot ``model``."""
    mech = mechanism_of(model)
    return _base_specs(mech) + gain_specs(mech) + geometry_specs(model)


ROBOT_FILE = ParameterSpec("robot_file", "", "robot YAML the controller believes in (it names its mechanism); "
                           "empty = the default robot of ``mechanism``", read_only=True)
MECHANISM = ParameterSpec("mechanism", "", "the robot's mechanism (crosshead, delta_3prs); empty = the robot "
                          "file's, or the Crosshead", read_only=True)


def is_setting(name: str) -> bool:
    """Whether parameter ``name`` is a field of ``ControllerSettings`` (its rules are
    ``settings.check_value``'s) rather than a node-only or geometry parameter."""
    return name == "strategy" or name in FIELD_SPECS or name.startswith("gains.")


def setting_value(name: str, value: Any) -> Any:
    """The settings value a parameter value stands for (``torque_limit`` 0: None, the robot
    file's limit; a list stays a list)."""
    if name == "torque_limit" and value == 0.0:
        return None
    return list(value) if isinstance(value, (list, tuple)) else value


def _ros_type_ok(spec: ParameterSpec, value: Any) -> bool:
    """The value has the ROS type of the spec's default (an int is no double, a bool no int,
    a list holds doubles); what the numbers may be is for the rules that follow."""
    d = spec.default
    if isinstance(d, bool):
        return isinstance(value, bool)
    if isinstance(d, (int, float)):
        return isinstance(value, int if isinstance(d, int) else float) and not isinstance(value, bool)
    if isinstance(d, str):
        return isinstance(value, str)
    return (not isinstance(value, (str, bytes)) and hasattr(value, "__len__")
            and all(isinstance(v, float) for v in value))


def check_changes(specs: Mapping[str, ParameterSpec], changes: Mapping[str, Any], *, running: bool = True,
                  mechanism: Mechanism | None = None) -> None:
    """Check each changed value on its own: a declared name, writable while ``running``, the
    ROS type of its spec; then for a settings parameter the field's rule
    (``settings.check_value``: the API's very message), for any other its spec's range and
    length (``ParameterSpec.check``).

    Raises:
        SettingsError: the first bad one, named.
    """
    for name, value in changes.items():
        spec = specs.get(name)
        if spec is None:
            raise SettingsError(f"parameter '{name}' is not declared by controller_node")
        if running and spec.read_only:
            raise SettingsError(f"parameter '{name}' is read-only: it is fixed once the node runs")
        if is_setting(name):
            if not _ros_type_ok(spec, value):
                raise SettingsError(spec.check(value) or f"parameter '{name}': expected {spec.expected()}")
            check_value(name, setting_value(name, value), mechanism)
            continue
        reason = spec.check(value)
        if reason is not None:
            raise SettingsError(reason)


def settings_from_values(values: Mapping[str, Any]) -> ControllerSettings:
    """ControllerSettings from a complete set of parameter values (not validated yet).

    Raises:
        SettingsError: a value is missing or of a kind that cannot be converted.
    """
    try:
        gains: dict[str, dict[str, Any]] = {}
        for key, value in values.items():
            if key.startswith("gains."):
                _, strategy, gain = key.split(".", 2)
                gains.setdefault(strategy, {})[gain] = setting_value(key, value)
        limit = setting_value("torque_limit", float(values["torque_limit"]))
        return ControllerSettings(
            strategy=str(values["strategy"]), redundancy=str(values["redundancy"]), period=float(values["period"]),
            torque_limit=limit,
            antibacklash_sign=tuple(float(v) for v in values["antibacklash_sign"]),
            antibacklash_min=float(values["antibacklash_min"]), preload=float(values["preload"]),
            bumpless_time=float(values["bumpless_time"]), velocity_source=str(values["velocity_source"]),
            velocity_filter_time=float(values["velocity_filter_time"]),
            workspace_lower=tuple(float(v) for v in values["workspace_lower"]),
            workspace_upper=tuple(float(v) for v in values["workspace_upper"]),
            fault_detection=bool(values["fault_detection"]),
            gains=gains,
        )
    except KeyError as exc:
        raise SettingsError(f"parameter {exc.args[0]!r} is missing") from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise SettingsError(f"parameters cannot make controller settings: {exc}") from None


def model_from_values(model, values: Mapping[str, Any]):
    """The model with the geometry the ``geometry.*`` values describe, checked: finite
    entries, one per drive, in every field (and the geometry's own rules) and the home pose
    reachable, so that forward kinematics can work with it.

    Raises:
        SettingsError: the message names the field or the leg.
    """
    mech = mechanism_of(model)
    try:
        new = mech.with_geometry_parameters(model, {k: list(v) for k, v in values.items() if k.startswith("geometry.")})
    except (CrossheadError, TypeError, ValueError) as exc:
        raise SettingsError(str(exc)) from None
    try:
        with np.errstate(all="ignore"):
            mech.inverse_kinematics(new, mech.home_pose(new))
    except (CrossheadError, ValueError) as exc:
        raise SettingsError(f"with this geometry the home pose is unreachable: {exc}") from None
    return new
