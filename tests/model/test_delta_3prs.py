"""The linear Delta 3-PRS checked against physics: the DAE with multipliers against the
task-coordinate form, derivatives against finite differences, FK against IK, energy balance,
the 120-degree symmetry, the static force, integration error, and the robot and plant files."""
import dataclasses
import math
import time

import numpy as np
import pytest
import yaml

from crosshead_model.delta_3prs import (
    DATUM,
    DELTA_3PRS,
    InconsistentReadingsError,
    default_robot,
    forward_dynamics_dae,
    forward_kinematics,
    generate_plant,
    inverse_kinematics,
    kinetic_energy,
    load_plant,
    perfect_plant,
    robot_from_dict,
    solve_dae,
    workspace_margin,
)
from crosshead_model.errors import ForwardKinematicsError, GeometryError, UnreachablePoseError
from crosshead_model.mechanism import get_mechanism, load_robot_file
from crosshead_model.plant_simulator import PlantError

MECH = DELTA_3PRS
MODEL = default_robot()
G = 9.81
#: a robot whose geometry is not symmetric (the default plant's), so no test passes by symmetry
PLANT = load_plant()
TRUE = PLANT.model
NO_FRICTION = dataclasses.replace(MODEL, viscous=0.0, coulomb=0.0)


def _random_state(rng, model=MODEL):
    """A reachable pose inside the box, a velocity of ~0.3 m/s and efforts of ~20 N."""
    lo, hi = model.workspace_lower, model.workspace_upper
    q = rng.uniform(lo + 0.005, hi - 0.005)
    return q, rng.normal(size=3) * 0.3, rng.normal(size=3) * 20.0


def _rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _static_force(model, pose):
    """Drive forces that hold the platform at rest at a pose: J^T u = -g."""
    t = MECH.dynamics_terms(model, pose, np.zeros(3))
    return np.linalg.solve(t.jacobian.T, -t.gravity)


# -- the registry and the interface --------------------------------------------------------------
def test_registry_finds_the_delta_and_its_files():
    assert get_mechanism("delta_3prs") is MECH
    assert (MECH.num_drives, MECH.num_task, MECH.redundancy, MECH.num_parameters) == (3, 3, 0, 18)
    assert MECH.drive_units == ("m", "m/s", "N") and MECH.holds_with_brakes
    assert load_robot_file(mechanism="delta_3prs") == MODEL
    np.testing.assert_array_equal(MECH.home_pose(MODEL), [0.0, 0.0, 0.10])
    # the default geometry is the brief's: R = 0.20 m, r = 0.05 m, l = 0.25 m at 90/210/330 deg
    alpha = np.deg2rad([90.0, 210.0, 330.0])
    np.testing.assert_allclose(MODEL.column_x + 1j * MODEL.column_y, 0.20 * np.exp(1j * alpha), atol=1e-16)
    np.testing.assert_allclose(MODEL.platform_x + 1j * MODEL.platform_y, 0.05 * np.exp(1j * alpha), atol=1e-16)
    np.testing.assert_allclose(inverse_kinematics(MODEL, [0.0, 0.0, 0.0]), [0.2, 0.2, 0.2], rtol=1e-15)


# -- the DAE with multipliers against the task-coordinate form ------------------------------------
@pytest.mark.parametrize("seed", range(8))
def test_dae_and_task_coordinates_agree(seed):
    rng = np.random.default_rng(seed)
    q, qd, u = _random_state(rng, TRUE)
    ode = MECH.forward_dynamics(TRUE, q, qd, u)
    dae = forward_dynamics_dae(TRUE, q, qd, u)
    assert np.linalg.norm(ode - dae) / np.linalg.norm(dae) < 1e-9
    # the sliders' accelerations of the DAE are J q_ddot + J_dot q_dot of the task form
    _, sd, sdd, _ = solve_dae(TRUE, q, qd, u)
    t = MECH.dynamics_terms(TRUE, q, qd)
    np.testing.assert_allclose(t.jacobian @ ode + t.jdot_qdot, sdd[:3], rtol=1e-9, atol=1e-9 * np.abs(sdd).max())
    # and the lumped masses carry the kinetic energy of the task-space mass matrix
    ms = np.concatenate([TRUE.lumped_slider_mass, np.full(3, TRUE.lumped_platform_mass)])
    assert kinetic_energy(TRUE, q, qd) == pytest.approx(0.5 * np.sum(ms * sd * sd), rel=1e-12)


def test_mass_matrix_is_symmetric_positive_definite_and_c_is_quadratic_in_the_velocity():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, _ = _random_state(rng)
        t = MECH.dynamics_terms(MODEL, q, qd)
        np.testing.assert_allclose(t.mass, t.mass.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(t.mass) > 0.0)
        np.testing.assert_allclose(MECH.dynamics_terms(MODEL, q, 2.0 * qd).bias, 4.0 * t.bias, rtol=1e-12)


# -- derivatives against finite differences of IK -----------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_jacobian_matches_finite_differences_of_ik(seed):
    rng = np.random.default_rng(10 + seed)
    q, _, _ = _random_state(rng, TRUE)
    step = 1e-6
    fd = np.column_stack([(inverse_kinematics(TRUE, q + step * e) - inverse_kinematics(TRUE, q - step * e))
                          / (2 * step) for e in np.eye(3)])
    np.testing.assert_allclose(MECH.jacobian(TRUE, q), fd, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("seed", range(4))
def test_jdot_qdot_matches_the_second_difference_of_ik(seed):
    # along q(t) = q + t v (no acceleration), h_ddot = J_dot q_dot
    rng = np.random.default_rng(20 + seed)
    q, v, _ = _random_state(rng, TRUE)
    eps = 1e-4
    second = (inverse_kinematics(TRUE, q + eps * v) - 2.0 * inverse_kinematics(TRUE, q)
              + inverse_kinematics(TRUE, q - eps * v)) / eps ** 2
    jdqd = MECH.dynamics_terms(TRUE, q, v).jdot_qdot
    np.testing.assert_allclose(jdqd, second, rtol=1e-5, atol=1e-6 * np.abs(second).max())
    # and the interface's central difference of J agrees
    np.testing.assert_allclose(MECH.jacobian_dot(TRUE, q, v) @ v, jdqd, rtol=1e-6, atol=1e-8)


def test_kinematics_into_fills_the_buffers_and_refuses_an_unreachable_pose():
    data = MECH.create_data(TRUE)
    q, v = np.array([0.02, -0.01, 0.08]), np.array([0.1, 0.2, -0.1])
    assert MECH.kinematics_into(TRUE, data, q, v)
    np.testing.assert_array_equal(data.drive_positions, inverse_kinematics(TRUE, q))
    np.testing.assert_allclose(data.drive_rates, data.jacobian @ v, rtol=1e-15)
    rates = data.drive_rates.copy()
    assert MECH.kinematics_into(TRUE, data, q + 0.01)          # without a velocity: rates untouched
    np.testing.assert_array_equal(data.drive_rates, rates)
    assert not MECH.kinematics_into(TRUE, data, [0.0, 0.3, 0.1], v)


# -- forward kinematics ---------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_fk_inverts_ik_warm_and_cold(seed):
    rng = np.random.default_rng(30 + seed)
    q, _, _ = _random_state(rng, TRUE)
    readings = inverse_kinematics(TRUE, q)
    cold = forward_kinematics(TRUE, readings)
    warm = forward_kinematics(TRUE, readings, guess=q + 0.003)
    for fk in (cold, warm):
        assert fk.converged
        assert np.max(np.abs(fk.pose - q)) < 1e-12
        assert fk.residual_norm < 1e-12
    assert warm.iterations <= cold.iterations + 2
    out, resid = np.empty(3), np.empty(3)
    assert MECH.forward_kinematics_warm(TRUE, readings, q + 1e-4, out, resid)
    assert np.max(np.abs(out - q)) < 1e-12


def test_fk_of_inconsistent_readings_reports_the_misfit():
    # slider 3 0.45 m above the others: its sphere does not meet the other two
    with pytest.raises(InconsistentReadingsError, match="misses the bar lengths") as err:
        forward_kinematics(MODEL, [0.3, 0.3, 0.75])
    assert isinstance(err.value, ForwardKinematicsError)
    assert not err.value.fit.converged and err.value.fit.residual_norm > 0.01
    np.testing.assert_allclose(MECH.leg_residuals(MODEL, [0.3, 0.3, 0.75], err.value.fit.pose),
                               err.value.fit.residual, atol=1e-12)
    # a pose closes the loops, but with bar 1 pointing up from its slider: not this robot's posture
    with pytest.raises(ForwardKinematicsError, match="below the sliders"):
        forward_kinematics(MODEL, [0.1, 0.3, 0.35])


def test_leg_residuals_measure_a_reading_error():
    q = np.array([0.01, 0.02, 0.09])
    readings = inverse_kinematics(TRUE, q)
    np.testing.assert_allclose(MECH.leg_residuals(TRUE, readings, q), 0.0, atol=1e-15)
    bumped = readings + [0.0, 1e-3, 0.0]
    resid = MECH.leg_residuals(TRUE, bumped, q)
    assert resid[0] == 0.0 and resid[2] == 0.0 and resid[1] > 5e-4
    assert MECH.leg_residuals(TRUE, [np.nan, bumped[1], bumped[2]], q)[0] == 0.0


# -- inverse kinematics refusals and the workspace margin ------------------------------------------
def test_ik_names_the_leg_that_cannot_reach_or_leaves_its_stroke():
    with pytest.raises(UnreachablePoseError, match="bar 2 would need a horizontal reach") as err:
        inverse_kinematics(MODEL, [0.1, 0.1, 0.1])
    assert err.value.leg == 1
    with pytest.raises(UnreachablePoseError, match="slider 1 would be at h = 0.4[0-9]* m, outside its stroke"):
        inverse_kinematics(MODEL, [0.0, 0.0, 0.25])
    _, ok = MECH.inverse_kinematics_batch(MODEL, [[0.1, 0.1, 0.1], [0.0, 0.0, 0.25], [0.0, 0.0, 0.1]])
    np.testing.assert_array_equal(ok, [False, False, True])


def test_workspace_margin_names_the_nearest_limit():
    margin, why = workspace_margin(MODEL, MODEL.home_pose)
    assert margin == pytest.approx(0.05) and "z" in why
    margin, why = workspace_margin(MODEL, [0.0, 0.0, 0.2])         # beyond the box top
    assert margin == pytest.approx(-0.05) and "z" in why
    margin, why = MECH.workspace_margin(MODEL, [0.0, 0.0, -0.15])   # sliders at h = 0.05 m
    assert margin == pytest.approx(-0.15) and "z" in why
    # a pose far off to the side: bar 1 runs flatter than min_bar_height before the box matters
    dx = math.sqrt(0.25 ** 2 - 0.02 ** 2)
    margin, why = workspace_margin(dataclasses.replace(MODEL, workspace_lower=[-1.0, -1.0, -1.0],
                                                       workspace_upper=[1.0, 1.0, 1.0]), [0.0, 0.15 - dx, 0.1])
    assert margin == pytest.approx(0.02 - MODEL.min_bar_height) and "bar 1" in why
    figures = MECH.margin_figures(MODEL, MODEL.home_pose)
    assert set(figures) == set(MECH.margin_thresholds)
    assert figures["bar_margin"].value == pytest.approx(0.8)      # h - z = 0.2 of l = 0.25


# -- energy balance ------------------------------------------------------------------------------
def _free_motion(model, steps, force_bias):
    """2 s from a moving state under a constant force near the static one (the platform
    oscillates about home instead of falling out of the workspace)."""
    sim = MECH.create_plant_simulator(perfect_plant(model), initial_velocity=[0.05, -0.03, 0.01])
    u = _static_force(model, model.home_pose) + force_bias
    e0 = MECH.energy(model, sim.pose, sim.velocity)
    worst = 0.0
    for _ in range(steps):
        sim.step(u)
        balance = MECH.energy(model, sim.pose, sim.velocity) - e0 - (sim.torque_work - sim.friction_loss)
        worst = max(worst, abs(balance))
    return sim, e0, worst


def test_energy_balance_without_friction():
    sim, e0, worst = _free_motion(NO_FRICTION, 1000, [0.02, -0.01, 0.0])
    assert sim.friction_loss == 0.0 and abs(sim.torque_work) > 1e-3      # the forces did work
    assert np.abs(sim.pose - NO_FRICTION.home_pose).max() > 1e-3          # and it moved
    assert worst < 1e-6 * abs(e0)


def test_energy_balance_with_friction():
    sim, e0, worst = _free_motion(MODEL, 1000, [0.02, -0.01, 0.0])
    assert sim.friction_loss > 1e-3
    assert worst < 1e-6 * abs(e0)


# -- symmetry and statics ------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(3))
def test_rotating_the_pose_by_120_degrees_permutes_the_drives(seed):
    rng = np.random.default_rng(40 + seed)
    q, v, u = _random_state(rng)
    rot = _rotation(2.0 * math.pi / 3.0)
    # column i + 1 is column i turned by 120 degrees, so drive i + 1 at R q reads what drive i reads at q
    np.testing.assert_allclose(inverse_kinematics(MODEL, rot @ q), np.roll(inverse_kinematics(MODEL, q), 1),
                               atol=1e-15)
    a, b = MECH.dynamics_terms(MODEL, q, v), MECH.dynamics_terms(MODEL, rot @ q, rot @ v)
    np.testing.assert_allclose(b.mass, rot @ a.mass @ rot.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.gravity, rot @ a.gravity, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.bias, rot @ a.bias, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(MECH.forward_dynamics(MODEL, rot @ q, rot @ v, np.roll(u, 1)),
                               rot @ MECH.forward_dynamics(MODEL, q, v, u), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("z", [0.0, 0.1, 0.15])
def test_each_slider_holds_its_share_of_the_weight_at_the_centre(z):
    u = MECH.inverse_dynamics(MODEL, [0.0, 0.0, z], np.zeros(3), np.zeros(3))
    m1, m2, mp = 0.5, 0.2, 0.4
    np.testing.assert_allclose(u, 8.175, atol=1e-3)
    np.testing.assert_allclose(u, (m1 + m2 / 2) * G + (mp + 3 * m2 / 2) * G / 3, rtol=1e-12)


# -- the simulator ------------------------------------------------------------------------------
def _tracking_run(substeps):
    """2 s of a drive-space PD with gravity feed-forward tracking a circle; the true pose."""
    sim = MECH.create_plant_simulator(PLANT, substeps=substeps)
    nominal = PLANT.nominal
    home = nominal.home_pose
    pos, vel, eff = np.empty(3), np.empty(3), np.empty(3)
    ff = _static_force(nominal, home)
    for n in range(1000):
        t = n * sim.period
        ref = home + [0.03 * math.sin(2 * t), 0.03 * (1 - math.cos(2 * t)), 0.02 * math.sin(3 * t)]
        sim.read_into(pos, vel, eff)
        sim.step(ff - 3000.0 * (pos - inverse_kinematics(nominal, ref)) - 80.0 * vel)
    return sim.pose, sim.substeps


def test_integration_error_against_a_ten_times_finer_step():
    coarse, substeps = _tracking_run(None)
    fine, _ = _tracking_run(10 * substeps)
    assert np.abs(coarse - PLANT.model.home_pose).max() > 0.01          # it moved
    assert np.abs(coarse - fine).max() < 1e-6


def test_readings_are_whole_counts_of_the_true_heights_plus_offsets():
    sim = MECH.create_plant_simulator(PLANT, initial_pose=[0.01, 0.02, 0.05], initial_velocity=[0.1, 0.0, 0.0])
    sim.step(_static_force(TRUE, sim.pose))
    r = sim.read()
    counts = r.positions / TRUE.encoder_resolution
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    np.testing.assert_allclose(r.positions, sim.slider_heights() + TRUE.encoder_offset, atol=0.5e-6 + 1e-15)
    np.testing.assert_allclose(r.velocities, MECH.jacobian(TRUE, sim.pose) @ sim.velocity, rtol=1e-12)
    fk = forward_kinematics(TRUE, r.positions)
    assert np.abs(fk.pose - sim.pose).max() < 3e-6


def test_forces_are_saturated_nan_refused_and_leaving_the_stroke_is_an_error():
    sim = MECH.create_plant_simulator(PLANT)
    clipped = sim.step([80.0, 10.0, -60.0])
    np.testing.assert_array_equal(clipped, [True, False, True])
    np.testing.assert_array_equal(sim.read().efforts, [50.0, 10.0, -50.0])
    pose = sim.pose
    with pytest.raises(ValueError, match="finite"):
        sim.step([np.nan, 0.0, 0.0])
    np.testing.assert_array_equal(sim.pose, pose)
    sim.reset(MODEL.home_pose, [0.0, 0.0, -3.0])       # heading for the bottom of the strokes
    with pytest.raises(PlantError, match="left the workspace"):
        for _ in range(200):
            sim.step(np.zeros(3))
    assert np.all(np.isfinite(sim.pose)) and workspace_margin(TRUE, sim.pose)[0] > -0.2
    with pytest.raises(UnreachablePoseError):
        sim.reset([0.0, 0.0, 0.3])


def test_a_step_costs_well_under_a_millisecond():
    sim = MECH.create_plant_simulator(PLANT)
    u = _static_force(TRUE, sim.pose)
    sim.step(u)
    costs = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(200):
            sim.step(u)
        costs.append((time.perf_counter() - start) / 200)
    assert min(costs) < 2e-4


def test_brakes_hold_the_pose_under_gravity():
    sim = MECH.create_plant_simulator(PLANT, initial_pose=[0.02, -0.01, 0.1])
    start = sim.pose
    sim.set_brakes(True)
    for _ in range(100):
        sim.step(np.zeros(3))
    np.testing.assert_array_equal(sim.pose, start)
    assert np.all(sim.velocity == 0.0) and sim.time == pytest.approx(0.2)
    sim.set_brakes(False)             # released with the drives still off, it falls
    for _ in range(25):
        sim.step(np.zeros(3))
    assert sim.pose[2] < start[2] - 1e-3


def test_brakes_engaged_while_moving_absorb_the_kinetic_energy():
    sim = MECH.create_plant_simulator(perfect_plant(NO_FRICTION), initial_velocity=[0.1, 0.0, 0.05])
    u = _static_force(NO_FRICTION, sim.pose)
    e0 = MECH.energy(NO_FRICTION, sim.pose, sim.velocity)
    for _ in range(10):
        sim.step(u)
    sim.set_brakes(True)
    assert sim.kinetic_energy() == 0.0 and sim.friction_loss > 1e-4
    sim.step(u)
    balance = MECH.energy(NO_FRICTION, sim.pose, sim.velocity) - e0 - (sim.torque_work - sim.friction_loss)
    assert abs(balance) < 1e-9


def test_step_law_with_the_static_force_keeps_the_platform_still():
    sim = MECH.create_plant_simulator(PLANT, initial_pose=[0.03, -0.02, 0.12])
    start = sim.pose
    law = lambda t, h, hd, pose, vel: _static_force(TRUE, pose)
    for _ in range(100):
        sim.step_law(law)
    assert np.abs(sim.pose - start).max() < 1e-12
    np.testing.assert_allclose(sim.read().efforts, _static_force(TRUE, start), rtol=1e-12)
    for _ in range(10):
        sim.step_law(lambda t, h, hd, pose, vel: 0.9 * _static_force(TRUE, pose))
    assert sim.pose[2] < start[2] - 1e-5


def test_step_law_shows_paper_002s_closed_form_error_dynamics():
    # computed force in drive space: h_ddot = -kd e_dot - kp e for e = h - h_ref, so each
    # e_i(t) = e0_i exp(-delta t) (cos(w t) + delta / w sin(w t)), kp = delta^2 + w^2, kd = 2 delta
    model = TRUE
    delta, omega = 8.0, 30.0
    kp, kd = delta ** 2 + omega ** 2, 2 * delta
    h_ref = inverse_kinematics(model, model.home_pose) - model.encoder_offset
    start = np.array([0.01, -0.005, 0.104])
    e0 = inverse_kinematics(model, start) - model.encoder_offset - h_ref

    def law(t, h, hd, pose, vel):
        terms = MECH.dynamics_terms(model, pose, vel)
        acc = np.linalg.solve(terms.jacobian, -kd * hd - kp * (h - h_ref) - terms.jdot_qdot)
        force = terms.mass @ acc + terms.bias - terms.gravity
        return np.linalg.solve(terms.jacobian.T, force) + MECH.friction(model, hd)

    sim = MECH.create_plant_simulator(perfect_plant(model), initial_pose=start)
    worst = 0.0
    for _ in range(250):
        sim.step_law(law)
        t = sim.time
        expected = e0 * math.exp(-delta * t) * (math.cos(omega * t) + delta / omega * math.sin(omega * t))
        worst = max(worst, np.abs(sim.slider_heights() - h_ref - expected).max())
    assert worst < 1e-6 * np.abs(e0).max()          # RK4's truncation error at 2 ms
    assert np.abs(sim.slider_heights() - h_ref).max() < 0.02 * np.abs(e0).max()


def test_differenced_velocity_is_the_difference_of_readings():
    sim = MECH.create_plant_simulator(generate_plant(seed=2, velocity_source="differenced"),
                                      initial_velocity=[0.05, 0.0, 0.02])
    before = sim.read().positions
    sim.step(_static_force(sim.plant.model, sim.pose))
    now = sim.read()
    np.testing.assert_allclose(now.velocities, (now.positions - before) / sim.period, rtol=1e-12)


def test_markers_draw_columns_bars_and_platform():
    lines = MECH.markers(MODEL, MODEL.home_pose)
    assert len(lines) == 7 and all(line.shape[1] == 3 for line in lines)
    np.testing.assert_allclose([np.linalg.norm(bar[1] - bar[0]) for bar in lines[3:6]], MODEL.bar_length)
    np.testing.assert_array_equal(lines[0][:, 2], MODEL.stroke)
    np.testing.assert_array_equal(lines[6][0], lines[6][-1])
    position, yaw = MECH.frame_pose([0.01, 0.02, 0.1])
    np.testing.assert_array_equal(MECH.task_from_frame(position, yaw), [0.01, 0.02, 0.1])
    assert yaw == 0.0


# -- robot and plant files ------------------------------------------------------------------------
def test_robot_yaml_round_trip_is_exact(tmp_path):
    for model in (MODEL, TRUE):
        path = tmp_path / "robot.yaml"
        path.write_text(yaml.safe_dump(model.to_dict(), sort_keys=False))
        back = load_robot_file(path, mechanism="delta_3prs")
        assert back == model
        np.testing.assert_array_equal(MECH.geometry_vector(back), MECH.geometry_vector(model))
    assert TRUE != MODEL
    v = MECH.geometry_vector(TRUE)
    np.testing.assert_array_equal(MECH.geometry_vector(MECH.with_geometry_vector(MODEL, v)), v)


@pytest.mark.parametrize(("section", "key", "value", "message"), [
    ("geometry", "bar_length", [0.25, -0.25, 0.25], "geometry.bar_length must be positive"),
    ("geometry", "column_x", [0.0, 0.1], "geometry.column_x must have 3 entries"),
    ("geometry", "wheel", [0.0, 0.0, 0.0], "geometry.wheel"),
    ("inertia", "slider_mass", "heavy", "inertia.slider_mass must be numbers"),
    ("drives", "stroke", [0.4, 0.0], "drives.stroke"),
    ("drives", "coulomb", -1.0, "drives.coulomb must be non-negative"),
    ("encoders", "resolution", 0.0, "encoders.resolution must be positive"),
    ("workspace", "z", [0.2, 0.1], "workspace.z"),
    (None, "home_pose", [0.0, 0.0, 0.3], "home_pose"),
    (None, "mechanism", "crosshead", "robot.mechanism must be 'delta_3prs'"),
])
def test_a_bad_robot_field_is_refused_by_name(section, key, value, message):
    data = MODEL.to_dict()
    (data if section is None else data[section])[key] = value
    with pytest.raises(GeometryError, match=message.replace(".", r"\.")):
        robot_from_dict(data)


def test_the_mechanism_key_is_required():
    data = MODEL.to_dict()
    del data["mechanism"]
    with pytest.raises(GeometryError, match="mechanism"):
        MECH.robot_from_dict(data)


def test_plants_are_reproducible_by_seed_keep_the_datum_and_deviate_by_the_sigmas():
    a, b, c = generate_plant(seed=5), generate_plant(seed=5), generate_plant(seed=6)
    assert a.model == b.model and a.model != c.model
    datum = MECH.datum_indices()
    assert len(datum) == len(DATUM) == 6
    nominal = MECH.geometry_vector(MODEL)
    devs = np.array([MECH.geometry_vector(generate_plant(seed=s).model) - nominal for s in range(60)])
    np.testing.assert_array_equal(devs[:, datum], 0.0)
    geo = np.delete(devs[:, :15], datum, axis=1)
    assert np.std(geo) == pytest.approx(3e-4, rel=0.15)
    assert np.std(devs[:, 15:]) == pytest.approx(1e-4, rel=0.2)
    assert np.abs(np.mean(devs)) < 3e-5


def test_the_default_plant_file(tmp_path):
    plant = MECH.load_plant()
    assert plant.seed == 1 and plant.quantize and plant.nominal == MODEL and plant.model != MODEL
    assert plant.model == generate_plant(seed=1).model
    assert MECH.load_plant(torque_resolution=0.01).torque_resolution == 0.01
    with pytest.raises(GeometryError, match="plant.encoders.eccentricity"):
        MECH.load_plant(encoders={"eccentricity": 0.1})
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(dataclasses.replace(MODEL, platform_mass=0.8).to_dict()))
    plant_file = tmp_path / "plant.yaml"
    plant_file.write_text(yaml.safe_dump({"nominal": "robot.yaml", "seed": 3, "faults": [{"drive": 2, "time": 0.5}]}))
    plant = load_plant(plant_file)
    assert plant.nominal.platform_mass == 0.8 and plant.faults[0].drive == 1
