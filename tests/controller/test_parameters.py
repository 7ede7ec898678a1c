"""The node's parameter table, its shipped params file and its checks (no ROS graph needed).

The rules of the settings' parameters are ``crosshead_controller.settings``'; the
properties here: every value is refused with a ``SettingsError`` that names the parameter,
or it makes finite settings; a value refused as a parameter is refused with the very
message the same value gets through the API (``ControllerSettings.validate``); every
parameter's ROS range is its rule's range (so rclpy never refuses a value before the
node's checks can name it).
"""
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crosshead_controller.controller import ControllerSettings
from crosshead_controller.errors import SettingsError
from crosshead_controller.parameters import (
    check_changes,
    is_setting,
    model_from_values,
    parameter_specs,
    setting_value,
    settings_from_values,
)
from crosshead_model.geometry import GEOMETRY_FIELDS, load_robot

CONFIG = Path(__file__).resolve().parents[2] / "controller_node" / "config" / "controller.yaml"
MODEL = load_robot()
SPECS = {s.name: s for s in parameter_specs(MODEL)}
DEFAULTS = {name: s.default for name, s in SPECS.items()}
PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SETTINGS_PARAMETERS = sorted(name for name in SPECS if is_setting(name))


def test_every_parameter_has_a_description_and_every_gain_a_range():
    specs = parameter_specs(MODEL)
    names = [s.name for s in specs]
    assert len(names) == len(set(names))
    assert all(s.description for s in specs)
    for f in GEOMETRY_FIELDS:
        assert f"geometry.{f}" in names
    gains = [s for s in specs if s.name.startswith("gains.")]
    assert {"gains.idc.kp", "gains.smc.lambda", "gains.pid_joint.ki", "gains.pd_computed_torque.kd",
            "gains.gpc.horizon", "gains.gpc.qp_active_set"} <= {s.name for s in gains}
    assert all("range" in s.description for s in gains)
    # settings a mapping may give but that are no ROS parameters
    assert "gains.gpc.friction" not in names and "gains.gpc.always_solve_qp" not in names


def test_defaults_make_valid_settings_and_the_robot_geometry():
    values = {s.name: s.default for s in parameter_specs(MODEL)}
    settings_ = settings_from_values(values)
    settings_.validate(MODEL)
    assert settings_.torque_limit is None           # 0 means the robot file's limit
    assert settings_ == ControllerSettings(gains=settings_.gains)      # the API's defaults
    assert (model_from_values(MODEL, values).geometry.to_vector() == MODEL.geometry.to_vector()).all()


def test_the_shipped_params_file_matches_the_table():
    data = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
    specs = {s.name: s for s in parameter_specs(MODEL)}
    assert set(data) <= set(specs)
    values = {name: s.default for name, s in specs.items()} | data
    settings_from_values(values).validate(MODEL)


def test_geometry_values_are_validated():
    values = {s.name: s.default for s in parameter_specs(MODEL)}
    values["geometry.inner_length"] = [0.35, 0.35, 0.35]
    with pytest.raises(ValueError, match="inner_length must have 4 entries, got 3"):
        model_from_values(MODEL, values)


# -- one rule, one message ------------------------------------------------------------------------
def _api_settings(name, value):
    """The ControllerSettings that carry ``value`` in the field parameter ``name`` stands for."""
    value = setting_value(name, value)
    if name.startswith("gains."):
        _, strategy, gain = name.split(".")
        return ControllerSettings().with_gains(strategy, **{gain: value})
    if isinstance(value, list):
        value = tuple(value)
    return ControllerSettings(**{name: value})


def _refusals(spec):
    """Values of the right ROS type that the rules refuse: non-finite, beyond the range, a
    list of the wrong length or with a bad entry, an unknown name."""
    d = spec.default
    if isinstance(d, str):
        return ["nonsense", ""]
    if isinstance(d, list):
        return [d[:-1], d + [0.0], [math.nan] + d[1:], [math.inf] + d[1:], [1e308] + d[1:], [-1e308] + d[1:]]
    out = [math.nan, math.inf, -math.inf, spec.low - 1.0, spec.high * 10.0 + 1.0]
    if "0 or 1" in spec.description:
        out.append(0.5)
    if "an integer" in spec.description:
        out.append(spec.low + 0.5)
    return out


@pytest.mark.parametrize("name", SETTINGS_PARAMETERS)
def test_a_parameter_is_refused_with_the_message_of_the_api(name):
    for value in _refusals(SPECS[name]):
        with pytest.raises(SettingsError) as as_parameter:
            check_changes(SPECS, {name: value})
        with pytest.raises(SettingsError) as as_api:
            _api_settings(name, value).validate(MODEL)
        assert str(as_parameter.value) == str(as_api.value), (name, value)
        assert (f"'{name}'" in str(as_parameter.value) or f"{name} must be one of" in str(as_parameter.value)), \
            str(as_parameter.value)


@pytest.mark.parametrize("name", [n for n in SETTINGS_PARAMETERS if isinstance(SPECS[n].default, float)])
def test_the_ros_range_of_a_setting_is_its_rule(name):
    # rclpy refuses values beyond a descriptor's range before the node can say why: the node's
    # check must accept the range's ends and refuse what lies just beyond them
    spec = SPECS[name]
    check_changes(SPECS, {name: float(spec.low)})
    check_changes(SPECS, {name: float(spec.high)})
    for beyond in (spec.low - 1e-9 * max(1.0, abs(spec.low)), spec.high + 1e-9 * max(1.0, abs(spec.high))):
        with pytest.raises(SettingsError, match=f"'{name}'"):
            check_changes(SPECS, {name: beyond})


def test_a_rule_across_fields_names_each_field_through_either_path():
    values = {**DEFAULTS, "redundancy": "antibacklash", "torque_limit": 2.0, "antibacklash_min": 3.0}
    check_changes(SPECS, values, running=False)              # each value alone is fine
    with pytest.raises(SettingsError) as as_parameters:
        settings_from_values(values).validate(MODEL)
    with pytest.raises(SettingsError) as as_api:
        ControllerSettings(redundancy="antibacklash", torque_limit=2.0, antibacklash_min=3.0).validate(MODEL)
    assert str(as_parameters.value) == str(as_api.value) == (
        "antibacklash_min (3 N m) exceeds the torque limit (2 N m, torque_limit): under redundancy antibacklash "
        "it must be below it")
    with pytest.raises(SettingsError, match=r"workspace_lower must be below workspace_upper on every axis, got "
                                            r"\[0.2, -0.12, -0.6\] and \[0.12, 0.12, 0.6\]"):
        settings_from_values({**DEFAULTS, "workspace_lower": [0.2, -0.12, -0.6]}).validate(MODEL)


# -- every value, alone and in batches ------------------------------------------------------------
NASTY = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 5e-324])
NUMBERS = st.one_of(NASTY, st.floats(allow_nan=True, allow_infinity=True), st.floats(-10.0, 10.0, allow_nan=False))
ANY_VALUE = st.one_of(
    NUMBERS, st.integers(-10**12, 10**12), st.booleans(), st.text(max_size=8),
    st.sampled_from(["idc", "gpc", "min_norm", "antibacklash", "rates", "differenced", ""]),
    st.lists(NUMBERS, max_size=5), st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=4),
    st.lists(st.integers(-3, 3), max_size=4))


@st.composite
def changes(draw):
    names = draw(st.lists(st.sampled_from(sorted(SPECS)), min_size=1, max_size=4, unique=True))
    out = {}
    for name in names:
        default = SPECS[name].default
        # half the time a value of the right kind, near the default
        if draw(st.booleans()) and isinstance(default, float) and not isinstance(default, bool):
            out[name] = draw(st.floats(-2.0 * abs(default) - 1.0, 2.0 * abs(default) + 1.0))
        elif isinstance(default, list) and draw(st.booleans()):
            out[name] = [v + draw(st.floats(-1e-3, 1e-3)) for v in default]
        else:
            out[name] = draw(ANY_VALUE)
    return out


@given(change=changes())
@PROPERTY
def test_parameter_values_are_refused_with_settings_errors_or_make_finite_settings(change):
    try:
        check_changes(SPECS, change)
        values = {**DEFAULTS, **change}
        settings_ = settings_from_values(values)
        settings_.validate(MODEL)
        geometry = model_from_values(MODEL, values).geometry
    except SettingsError:
        return
    for name in ("period", "antibacklash_min", "preload", "bumpless_time", "velocity_filter_time"):
        assert math.isfinite(getattr(settings_, name))
    assert settings_.torque_limit is None or math.isfinite(settings_.torque_limit)
    assert np.asarray(settings_.antibacklash_sign).shape == (4,)
    assert np.asarray(settings_.workspace_lower).shape == (3,) and np.all(np.isfinite(settings_.workspace_upper))
    assert np.all(np.isfinite(geometry.to_vector())) and geometry.to_vector().shape == (28,)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_every_parameter_refuses_a_wrong_type_and_an_out_of_range_value_by_name(name):
    spec = SPECS[name]
    default = spec.default
    bad = {bool: ["true", 1, [1.0]], int: [1.5, "10", True], float: ["0.1", 1, True, [0.1]],
           str: [1.0, True, ["idc"]], list: ["1.0", 1.0, [1] * len(default) if isinstance(default, list) else None,
                                             [True] * len(default) if isinstance(default, list) else None]
           }[type(default)]
    if isinstance(default, float):
        bad += [math.nan, math.inf, -math.inf]
        if spec.low is not None:
            bad += [spec.low - 1.0, spec.high * 10.0 + 1.0]
    if isinstance(default, int) and not isinstance(default, bool) and spec.low is not None:
        bad += [int(spec.low) - 1, int(spec.high) + 1]
    if isinstance(default, list):
        bad += [default[:-1], default + [0.0], [math.nan] + default[1:], [1e308] + default[1:]
                if spec.high is not None else [math.inf] + default[1:]]
    for value in bad:
        with pytest.raises(SettingsError, match=f"'{name}'"):
            check_changes(SPECS, {name: value}, running=False)
    if spec.read_only:
        with pytest.raises(SettingsError, match=f"parameter '{name}' is read-only"):
            check_changes(SPECS, {name: default})
