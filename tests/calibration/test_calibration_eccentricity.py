"""Encoder eccentricity terms: the model's derivatives, the estimate with and without them,
and the session's estimate layout and YAML with them.

Samples for the estimator: the plants' quantized encoder readings at 500 Hz along one lap of
the planner's ``calibration`` tour (its poses excite the arm angles enough to tell
the terms from the geometry), near-duplicates skipped as the node does.
"""

import numpy as np
import pytest
import yaml

from crosshead_calibration import identification as ident
from crosshead_calibration import settings as cfg
from crosshead_calibration.estimator import CalibrationEstimator, EstimatorSettings
from crosshead_calibration.sampling import DistinctSampleFilter, encoder_samples, excitation_poses
from crosshead_calibration.scoring import eccentricity_report, gauge_transform, parameter_report
from crosshead_calibration.session import CalibrationSession, InlineRunner, _Queued
from crosshead_model.geometry import load_robot
from crosshead_model.mechanism import get_mechanism
from crosshead_model.plant import generate_plant, load_plant

MIN_STEP = 5e-4


@pytest.fixture(scope="module")
def plant():
    return generate_plant(seed=41, eccentricity=2e-4)


@pytest.fixture(scope="module")
def poses():
    return np.random.default_rng(4).uniform(-1.0, 1.0, (40, 3)) * [0.1, 0.1, 0.5]


def with_terms(plant):
    """The plant's 36-vector: its geometry and its eccentricity as the 8 terms."""
    terms = ident.eccentricity_terms(plant.eccentricity, plant.eccentricity_phase)
    return np.concatenate([plant.model.geometry.to_vector(), terms])


# -- the model ---------------------------------------------------------------------------------------
def test_the_readings_with_the_terms_are_the_plants_eccentric_encoders(plant, poses):
    p = with_terms(plant)
    unquantized = generate_plant(seed=41, eccentricity=2e-4, quantize=False)
    ev = ident.evaluate_legs(p, plant.model.geometry.elbow, poses)
    np.testing.assert_allclose(ident.wrap(ev.drive_angles - encoder_samples(unquantized, poses)), 0.0, atol=1e-12)


def test_the_derivatives_with_the_terms_match_finite_differences(plant, poses):
    p = with_terms(plant)
    p[ident.ECCENTRICITY_INDICES] *= 50.0          # large terms (10 mrad), so that their gain shows
    elbow = plant.model.geometry.elbow
    ev = ident.evaluate_legs(p, elbow, poses)
    full = ident.scatter_rows(ev.parameter_jacobian)
    assert full.shape == (len(poses), 4, 36)
    names = ident.parameter_names(eccentricity=True)
    h = 1e-7
    for j in range(36):
        dp = np.zeros_like(p)
        dp[j] = h
        fd = (ident.evaluate_legs(p + dp, elbow, poses).drive_angles
              - ident.evaluate_legs(p - dp, elbow, poses).drive_angles) / (2 * h)
        np.testing.assert_allclose(full[:, :, j], fd, atol=1e-6, err_msg=names[j])
    for a in range(3):
        dq = np.zeros(3)
        dq[a] = h
        fd = (ident.evaluate_legs(p, elbow, poses + dq).drive_angles
              - ident.evaluate_legs(p, elbow, poses - dq).drive_angles) / (2 * h)
        np.testing.assert_allclose(ev.pose_jacobian[..., a], fd, atol=1e-6)


def test_zero_terms_give_exactly_the_model_without_them(plant, poses):
    g = plant.model.geometry
    p28 = g.to_vector()
    p36 = np.concatenate([p28, np.zeros(8)])
    a, b = ident.evaluate_legs(p28, g.elbow, poses), ident.evaluate_legs(p36, g.elbow, poses)
    np.testing.assert_array_equal(a.drive_angles, b.drive_angles)
    np.testing.assert_array_equal(a.pose_jacobian, b.pose_jacobian)
    np.testing.assert_array_equal(ident.scatter_rows(a.parameter_jacobian),
                                  ident.scatter_rows(b.parameter_jacobian)[..., :28])
    phi = encoder_samples(plant, excitation_poses(50))
    ra = ident.reduced_system(p28, g.elbow, phi, np.zeros((50, 3)), encoder_sigma=1e-5)
    rb = ident.reduced_system(p36, g.elbow, phi, np.zeros((50, 3)), encoder_sigma=1e-5)
    np.testing.assert_array_equal(ra.residual, rb.residual)
    np.testing.assert_array_equal(ra.jacobian, rb.jacobian[..., :28])
    assert rb.jacobian.shape == (50, 1, 36)


def test_forward_kinematics_with_the_terms_finds_the_true_poses(plant):
    q = excitation_poses(80)
    unquantized = generate_plant(seed=41, eccentricity=2e-4, quantize=False)
    phi = encoder_samples(unquantized, q)
    g = plant.model.geometry
    sol = ident.solve_poses(with_terms(plant), g.elbow, phi, np.zeros_like(q))
    assert sol.converged.all()
    np.testing.assert_allclose(sol.poses, q, atol=1e-10)
    without = ident.solve_poses(g.to_vector(), g.elbow, phi, np.zeros_like(q))
    assert np.max(np.abs(without.poses[:, :2] - q[:, :2])) > 1e-6       # 0.2 mrad is tens of um


def test_a_frame_rotation_turns_the_terms_and_leaves_the_readings(plant, poses):
    p = with_terms(plant)
    theta = np.array([1e-3, -2e-3, 0.05, 0.0, 0.0, 0.0, 0.0])
    moved = gauge_transform(p, theta)
    # the poses move along: rotated by alpha, shifted by t
    alpha = theta[2]
    rot = np.array([[np.cos(alpha), -np.sin(alpha)], [np.sin(alpha), np.cos(alpha)]])
    q2 = np.column_stack([poses[:, :2] @ rot.T + theta[:2], poses[:, 2] + alpha])
    elbow = plant.model.geometry.elbow
    np.testing.assert_allclose(ident.wrap(ident.evaluate_legs(moved, elbow, q2).drive_angles
                                          - ident.evaluate_legs(p, elbow, poses).drive_angles), 0.0, atol=1e-12)


# -- the estimate ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tour_poses():
    from crosshead_planner.scenarios import plan_scenario
    trajectory = plan_scenario("calibration", period=0.002, start_time=0.0, laps=1).trajectory
    times = np.arange(int(round(trajectory.duration / 0.002)) + 1) * 0.002
    return np.asarray(trajectory.sample_many(times)[0])


def calibrate(plant, readings, terms):
    est = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution,
                               eccentricity_terms=terms)
    est.add_samples(readings)
    result = est.solve()
    ratio = parameter_report(result.parameters, plant.model.geometry.to_vector(), plant.nominal.geometry,
                             plant.model.encoder_resolution)["accuracy_ratio"]
    return result, ratio


@pytest.fixture(scope="module")
def eccentric_runs(plant, tour_poses):
    readings = encoder_samples(plant, tour_poses)
    readings = readings[DistinctSampleFilter(MIN_STEP, drop_repeats=True).select(readings)]
    return calibrate(plant, readings, False), calibrate(plant, readings, True)


def test_the_terms_bring_the_accuracy_ratio_down_under_eccentricity(plant, eccentric_runs):
    (plain, n_plain), (eccentric, n_eccentric) = eccentric_runs
    print(f"\n0.2 mrad eccentricity: N {n_plain:.2f} without the terms, {n_eccentric:.2f} with them")
    assert plain.parameters.shape == (28,) and eccentric.parameters.shape == (36,)
    assert eccentric.free_count == 29 and eccentric.sufficient_excitation
    assert n_plain > 4.0
    assert n_eccentric < 3.5


def test_the_estimated_terms_match_the_plants_within_their_std(plant, eccentric_runs):
    _, (result, _) = eccentric_runs
    report = eccentricity_report(result.parameters, plant, result.std)
    print(f"\neccentricity terms: {report}")
    assert report["eccentricity_rms_urad_after"] < 0.5 * report["eccentricity_rms_urad_before"]
    assert report["eccentricity_max_std"] < 4.0
    assert np.all(result.std[28:] > 0) and np.all(result.std[28:] < 1e-4)


def test_the_terms_prior_is_a_setting_and_validated():
    nominal = load_robot().geometry
    est = CalibrationEstimator(nominal, encoder_resolution=1e-5, eccentricity_terms=True,
                               settings=EstimatorSettings(eccentricity_sigma=3e-3))
    # scaled like the offsets (arc at the arm tip), times prior_sigma / eccentricity_sigma
    np.testing.assert_allclose(est.scale[28:], np.tile(nominal.outer_length, 2) * 3e-4 / 3e-3)
    assert est.num_parameters == 36 and len(est.free) == 29
    with pytest.raises(ValueError, match="eccentricity_sigma"):
        CalibrationEstimator(nominal, encoder_resolution=1e-5, eccentricity_terms=True,
                             settings=EstimatorSettings(eccentricity_sigma=0.0))


# -- the session and the node's parameters -------------------------------------------------------------------------
def test_the_session_with_terms_publishes_36_values_and_stds_and_applies_the_geometry_only(scenario_poses, tmp_path):
    readings = encoder_samples(load_plant(), scenario_poses[:3000])
    values = {**cfg.defaults(), "estimate_period": 2.0, "final_time": (len(readings) - 1) * 0.002,
              "eccentricity_terms": True}
    cfg.validate(values)
    session = CalibrationSession(values, load_robot(), runner=InlineRunner())
    assert session.num_parameters == 36
    names = session.parameter_names
    assert names[:28] == ident.parameter_names() and names[28:] == (
        [f"eccentricity_sin[{i}]" for i in range(1, 5)] + [f"eccentricity_cos[{i}]" for i in range(1, 5)])
    estimates = []
    for k, angles in enumerate(readings):
        estimates += session.joint_state(k * 2_000_000, angles).estimates
    assert session.final_done and estimates
    assert all(e.shape == (72,) for e in estimates)
    np.testing.assert_array_equal(estimates[-1][:36], session.result.parameters)
    np.testing.assert_array_equal(estimates[-1][36:], session.result.std)
    assert session.status().values["eccentricity_urad"].count(",") == 3
    # the targets get the seven geometry arrays of the 28
    session._queues["controller_node"].append(_Queued(session.result.parameters, 1.0, 0))
    call = session._send()[0]
    assert all(len(v) == 4 for v in call.parameters.values()) and len(call.parameters) == 7
    # the YAML: the robot's geometry is the 28, the terms a section of their own
    out = tmp_path / "calibrated.yaml"
    session.write_calibration(out, session.result, session.holdout)
    np.testing.assert_allclose(load_robot(out).geometry.to_vector(), session.result.parameters[:28])
    data = yaml.safe_load(out.read_text())
    assert len(data["calibration"]["parameter_order"]) == 36
    assert np.array(data["calibration"]["covariance"]).shape == (36, 36)
    section = data["calibration"]["encoder_eccentricity"]
    np.testing.assert_allclose(section["sin"] + section["cos"], session.result.parameters[28:])
    assert len(section["amplitude"]) == len(section["phase"]) == len(section["std_sin"]) == 4


def test_a_bad_value_of_eccentricity_terms_is_refused_with_a_reason():
    for bad in ("yes", 1, 1.0):
        with pytest.raises(cfg.SettingsError, match="parameter 'eccentricity_terms': expected a bool"):
            cfg.validate({**cfg.defaults(), "eccentricity_terms": bad})
    with pytest.raises(cfg.SettingsError, match="parameter 'eccentricity_sigma'"):
        cfg.validate({**cfg.defaults(), "eccentricity_sigma": 0.0})
    delta = get_mechanism("delta_3prs")
    with pytest.raises(cfg.SettingsError, match="parameter 'eccentricity_terms': expected false for mechanism"):
        CalibrationSession({**cfg.defaults(), "mode": "external", "eccentricity_terms": True}, delta.default_robot(),
                           runner=InlineRunner())
