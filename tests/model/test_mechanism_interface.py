"""The contract every registered mechanism keeps, checked the same way on each: what the suite's
nodes rely on when they ask a mechanism instead of knowing the robot. A new mechanism is
tested by this file as soon as it is registered."""
import numpy as np
import pytest
import yaml

from crosshead_model.errors import GeometryError, UnreachablePoseError
from crosshead_model.mechanism import (
    DRIVE_KINDS,
    get_mechanism,
    load_plant_file,
    load_robot_file,
    mechanism_names,
    mechanism_of,
    plant_mechanism,
)

MECHANISMS = mechanism_names()


def _poses(mech, model, count=6, seed=3):
    """Reachable poses around home, inside the soft limits."""
    rng = np.random.default_rng(seed)
    lower, upper = (np.asarray(v) for v in mech.soft_limits)
    home = mech.home_pose(model)
    span = 0.3 * (upper - lower)
    out = []
    while len(out) < count:
        q = home + rng.uniform(-0.5, 0.5, mech.num_task) * span
        try:
            mech.inverse_kinematics(model, q)
        except UnreachablePoseError:
            continue
        out.append(q)
    return out


@pytest.fixture(params=MECHANISMS)
def mech(request):
    return get_mechanism(request.param)


def test_both_robots_are_registered_and_describe_themselves(mech):
    assert set(MECHANISMS) >= {"crosshead", "delta_3prs"}
    model = mech.default_robot()
    assert mechanism_of(model) is mech
    assert mech.drive_kind in DRIVE_KINDS and mech.num_drives >= mech.num_task == len(mech.task_scale)
    assert mech.redundancy == mech.num_drives - mech.num_task
    assert len(set(mech.drive_names)) == mech.num_drives and len(set(mech.task_names)) == mech.num_task
    assert mech.num_parameters == mech.geometry_vector(model).size
    assert set(mech.geometry_docs) == set(mech.geometry_fields)
    assert len(mech.soft_limits[0]) == len(mech.soft_limits[1]) == mech.num_task
    assert np.all(np.asarray(mech.soft_limits[0]) < mech.home_pose(model))
    assert np.all(mech.home_pose(model) < np.asarray(mech.soft_limits[1]))


def test_the_geometry_vector_and_parameters_round_trip(mech):
    model = mech.default_robot()
    v = mech.geometry_vector(model)
    moved = mech.with_geometry_vector(model, v + 1e-4)
    np.testing.assert_array_equal(mech.geometry_vector(moved), v + 1e-4)
    params = mech.geometry_parameters(moved)
    assert sorted(params) == sorted(f"geometry.{f}" for f in mech.geometry_fields)
    back = mech.with_geometry_parameters(model, params)
    np.testing.assert_array_equal(mech.geometry_vector(back), v + 1e-4)
    with pytest.raises(GeometryError, match=f"must have {mech.num_drives} entries"):
        mech.with_geometry_parameters(model, {f"geometry.{mech.geometry_fields[0]}": [0.1] * (mech.num_drives + 1)})
    with pytest.raises(GeometryError, match="unknown geometry parameter"):
        mech.with_geometry_parameters(model, {"geometry.nonsense": [0.0] * mech.num_drives})
    datum = mech.datum_indices()
    assert datum.size == len(mech.datum) and np.all((datum >= 0) & (datum < mech.num_parameters))


def test_robot_and_plant_files_name_their_mechanism(mech, tmp_path):
    model = mech.default_robot()
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(model.to_dict(), sort_keys=False))
    assert mechanism_of(load_robot_file(path)) is mech
    np.testing.assert_array_equal(mech.geometry_vector(load_robot_file(path, mechanism=mech.name)),
                                  mech.geometry_vector(model))
    other = next(name for name in MECHANISMS if name != mech.name)
    with pytest.raises(GeometryError, match=f"describes mechanism '{mech.name}', not '{other}'"):
        load_robot_file(path, mechanism=other)
    plant = load_plant_file(None, mechanism=mech.name, seed=4)
    assert mechanism_of(plant.model) is mech and plant.seed == 4
    plant_path = tmp_path / "plant.yaml"
    plant_path.write_text(yaml.safe_dump({"nominal": str(path), "seed": 2}))
    assert plant_mechanism(plant_path) is mech            # from its nominal robot file
    assert load_plant_file(plant_path).seed == 2


def test_forward_kinematics_inverts_inverse_kinematics_and_finds_the_pose_cold(mech):
    model = mech.default_robot()
    for q in _poses(mech, model):
        readings = mech.inverse_kinematics(model, q)
        assert readings.shape == (mech.num_drives,)
        warm = mech.forward_kinematics(model, readings, q + 1e-4)
        cold = mech.forward_kinematics(model, readings)
        for fk in (warm, cold):
            assert fk.converged
            np.testing.assert_allclose(fk.pose, q, atol=1e-10)
            assert fk.residual_norm < 1e-9
        np.testing.assert_allclose(mech.leg_residuals(model, readings, q), 0.0, atol=1e-12)


def test_jacobian_and_its_rate_match_finite_differences_of_inverse_kinematics(mech):
    model = mech.default_robot()
    data = mech.create_data(model)
    rng = np.random.default_rng(5)
    h = 1e-6
    for q in _poses(mech, model):
        qd = rng.normal(0.0, 0.05, mech.num_task)
        assert mech.kinematics_into(model, data, q, qd)
        fd = np.column_stack([(mech.inverse_kinematics(model, q + h * e) - mech.inverse_kinematics(model, q - h * e))
                              / (2 * h) for e in np.eye(mech.num_task)])
        np.testing.assert_allclose(data.jacobian, fd, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(data.drive_rates, data.jacobian @ qd, rtol=1e-12, atol=1e-15)
        # phi_ddot along q(t) = q + qd t: J_dot qd = d2/dt2 IK(q + qd t)
        second = (mech.inverse_kinematics(model, q + 1e-4 * qd) - 2 * mech.inverse_kinematics(model, q)
                  + mech.inverse_kinematics(model, q - 1e-4 * qd)) / 1e-8
        np.testing.assert_allclose(data.jdot_qdot, second, rtol=1e-4, atol=1e-6)


def test_forward_and_inverse_dynamics_are_inverse_and_the_mass_matrix_is_spd(mech):
    model = mech.default_robot()
    rng = np.random.default_rng(6)
    for q in _poses(mech, model, count=4):
        qd = rng.normal(0.0, 0.05, mech.num_task)
        qdd = rng.normal(0.0, 0.5, mech.num_task)
        u = mech.inverse_dynamics(model, q, qd, qdd)
        np.testing.assert_allclose(mech.forward_dynamics(model, q, qd, u), qdd, rtol=1e-9, atol=1e-9)
        terms = mech.dynamics_terms(model, q, qd)
        np.testing.assert_allclose(terms.mass, terms.mass.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(terms.mass) > 0)


def test_the_energy_changes_at_the_power_of_the_drive_efforts(mech):
    # dE/dt = (u - f) . phi_dot along the motion the dynamics give (no springs, no other force)
    model = mech.default_robot()
    rng = np.random.default_rng(7)
    for q in _poses(mech, model, count=4):
        qd = rng.normal(0.0, 0.05, mech.num_task)
        u = rng.normal(0.0, 1.0, mech.num_drives)
        qdd = mech.forward_dynamics(model, q, qd, u)
        h = 1e-6
        rate = (mech.energy(model, q + h * qd + 0.5 * h * h * qdd, qd + h * qdd)
                - mech.energy(model, q - h * qd + 0.5 * h * h * qdd, qd - h * qdd)) / (2 * h)
        rates = mech.jacobian(model, q) @ qd
        power = (u - mech.friction(model, rates)) @ rates
        assert rate == pytest.approx(power, rel=1e-5, abs=1e-9)


def test_the_plant_simulator_keeps_the_interface_and_is_reproducible(mech):
    plant = mech.load_plant(None, seed=3)
    home = mech.home_pose(plant.model)
    hold = mech.inverse_dynamics(plant.model, home, np.zeros(mech.num_task), np.zeros(mech.num_task))
    runs = []
    for _ in range(2):
        sim = mech.create_plant_simulator(plant, period=0.002)
        for _ in range(50):
            clipped = sim.step(hold + 0.1)
        assert clipped.shape == (mech.num_drives,) and not clipped.any()
        readings = sim.read()
        assert readings.positions.shape == readings.velocities.shape == readings.efforts.shape == (mech.num_drives,)
        assert sim.pose.shape == sim.velocity.shape == (mech.num_task,)
        assert sim.time == pytest.approx(0.1)
        runs.append(readings.positions)
    np.testing.assert_array_equal(runs[0], runs[1])
    with pytest.raises(ValueError, match="finite"):
        sim.step(np.full(mech.num_drives, np.nan))


def test_margins_markers_and_the_pose_frame(mech):
    model = mech.default_robot()
    home = mech.home_pose(model)
    margin, what = mech.workspace_margin(model, home)
    assert margin > 0 and what
    figures = mech.margin_figures(model, home)
    assert set(figures) == set(mech.margin_thresholds)
    for name, fig in figures.items():
        assert fig.value > mech.margin_thresholds[name], name   # home is well inside
    lines = mech.markers(model, home)
    assert lines and all(line.ndim == 2 and line.shape[1] == 3 for line in lines)
    q = home + 0.01
    position, yaw = mech.frame_pose(q)
    np.testing.assert_allclose(mech.task_from_frame(position, yaw), q, atol=1e-15)
