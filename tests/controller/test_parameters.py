"""The node's parameter table and its shipped params file (no ROS graph needed)."""
from pathlib import Path

import pytest

import yaml

from crosshead_controller.parameters import geometry_from_values, parameter_specs, settings_from_values
from crosshead_model.geometry import GEOMETRY_FIELDS, load_robot

CONFIG = Path(__file__).resolve().parents[2] / "controller_node" / "config" / "controller.yaml"
MODEL = load_robot()


def test_every_parameter_has_a_description_and_every_gain_a_range():
    specs = parameter_specs(MODEL.geometry)
    names = [s.name for s in specs]
    assert len(names) == len(set(names))
    assert all(s.description for s in specs)
    for f in GEOMETRY_FIELDS:
        assert f"geometry.{f}" in names
    gains = [s for s in specs if s.name.startswith("gains.")]
    assert {"gains.idc.kp", "gains.smc.lambda", "gains.pid_joint.ki", "gains.pd_computed_torque.kd"} <= \
        {s.name for s in gains}
    assert all("range" in s.description for s in gains)


def test_defaults_make_valid_settings_and_the_robot_geometry():
    values = {s.name: s.default for s in parameter_specs(MODEL.geometry)}
    settings = settings_from_values(values)
    settings.validate(MODEL)
    assert settings.torque_limit is None           # 0 means the robot file's limit
    assert (geometry_from_values(MODEL, values).to_vector() == MODEL.geometry.to_vector()).all()


def test_the_shipped_params_file_matches_the_table():
    data = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
    specs = {s.name: s for s in parameter_specs(MODEL.geometry)}
    assert set(data) <= set(specs)
    values = {name: s.default for name, s in specs.items()} | data
    settings_from_values(values).validate(MODEL)


def test_geometry_values_are_validated():
    values = {s.name: s.default for s in parameter_specs(MODEL.geometry)}
    values["geometry.inner_length"] = [0.35, 0.35, 0.35]
    with pytest.raises(ValueError, match="inner_length must have 4 entries, got 3"):
        geometry_from_values(MODEL, values)
