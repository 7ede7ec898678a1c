"""Geometry and robot files: defaults, YAML round trip, validation, ROS parameter forms."""
import numpy as np
import pytest
import yaml

from crosshead_model import GEOMETRY_FIELDS, Geometry, GeometryError, datum_indices, load_robot, save_robot


def test_default_robot_is_design_section_4():
    m = load_robot()
    g = m.geometry
    np.testing.assert_array_equal(g.base, [[-0.35, -0.35], [0.35, -0.35], [0.35, 0.35], [-0.35, 0.35]])
    np.testing.assert_array_equal(g.outer_length, [0.3] * 4)
    np.testing.assert_array_equal(g.inner_length, [0.35] * 4)
    np.testing.assert_array_equal(g.platform_points, [[-0.1, 0], [0, -0.1], [0.1, 0], [0, 0.1]])
    assert m.inertia.platform_mass == 1.2 and m.inertia.platform_inertia == 4e-3
    np.testing.assert_array_equal(m.drives.torque_limit, [15.0] * 4)
    assert m.counts_per_rev == 2 ** 18
    np.testing.assert_array_equal(m.gravity, [0.0, 0.0])


def test_yaml_round_trip_is_exact(tmp_path):
    m = load_robot()
    g = Geometry.from_vector(m.geometry.to_vector() + np.linspace(-1e-4, 1e-4, 28))
    m2 = m.with_geometry(g)
    path = tmp_path / "robot.yaml"
    save_robot(m2, path, extra={"calibration": {"note": "test"}})
    back = load_robot(path)
    np.testing.assert_array_equal(back.geometry.to_vector(), g.to_vector())
    assert back.to_dict() == m2.to_dict()


def test_vector_order_and_parameters_round_trip():
    g = load_robot().geometry
    v = g.to_vector()
    assert v.shape == (28,)
    for k, name in enumerate(GEOMETRY_FIELDS):
        np.testing.assert_array_equal(v[4 * k:4 * k + 4], getattr(g, name))
    np.testing.assert_array_equal(Geometry.from_vector(v).to_vector(), v)
    params = g.to_parameters()
    assert sorted(params) == sorted(f"geometry.{f}" for f in GEOMETRY_FIELDS)
    np.testing.assert_array_equal(Geometry.from_parameters(params).to_vector(), v)
    moved = g.with_parameters({"geometry.outer_length": [0.31, 0.3, 0.3, 0.3]})
    assert moved.outer_length[0] == 0.31 and moved.inner_length[0] == 0.35


def test_datum_has_seven_quantities():
    idx = datum_indices()
    assert len(set(idx.tolist())) == 7
    v = np.arange(28.0)
    assert set(v[idx]) == {0.0, 4.0, 1.0, 5.0, 16.0, 20.0, 22.0}


def _write(tmp_path, mutate):
    data = load_robot().to_dict()
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["geometry"].__setitem__("base_x", [0.1, 0.2, 0.3]), "geometry.base_x must have 4 entries, got 3"),
    (lambda d: d["geometry"].__setitem__("outer_length", [0.3, 0.0, 0.3, 0.3]),
     "geometry.outer_length must be positive"),
    (lambda d: d["geometry"].__setitem__("inner_length", [0.3, -1, 0.3, 0.3]),
     "geometry.inner_length must be positive"),
    (lambda d: d["geometry"].__setitem__("colour", "red"), "unknown key geometry.colour"),
    (lambda d: d.__setitem__("extras", 1), "unknown key robot.extras"),
    (lambda d: d["geometry"].__setitem__("elbow", [1, 0, 1, 1]), "geometry.elbow must be \\+1 or -1"),
    (lambda d: d["geometry"].pop("platform_y"), "missing key geometry.platform_y"),
    (lambda d: d["inertia"].__setitem__("platform_mass", -1.0), "inertia.platform_mass must be positive"),
    (lambda d: d["drives"].__setitem__("viscous", [0.1, -0.1, 0.1, 0.1]), "drives.viscous must be non-negative"),
    (lambda d: d["geometry"].__setitem__("base_y", [0, "x", 0, 0]), "geometry.base_y must be numbers"),
])
def test_invalid_robot_file_names_the_field(tmp_path, mutate, message):
    with pytest.raises(GeometryError, match=message):
        load_robot(_write(tmp_path, mutate))


def test_unreadable_file_is_a_clear_error(tmp_path):
    with pytest.raises(GeometryError, match="cannot read robot file"):
        load_robot(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("geometry: [unclosed")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_robot(bad)


def test_unknown_geometry_parameter_is_refused():
    with pytest.raises(GeometryError, match="unknown geometry parameter geometry.arm"):
        load_robot().geometry.with_parameters({"geometry.arm": [1, 1, 1, 1]})
