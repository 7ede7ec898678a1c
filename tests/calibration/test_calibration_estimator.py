"""Evidence for issue 7: the estimator recovers the plant's geometry from encoders alone.

Samples: the plant's quantized encoder readings at 500 Hz along the planner's `calibration`
scenario (conftest.scenario_poses), near-duplicates skipped as the node does
(DistinctSampleFilter, 0.5 mrad). Held-out FK poses are random poses of the same box, off
the path. Scores after the gauge alignment of DESIGN §4 (crosshead_calibration.scoring).
"""

import numpy as np
import pytest

from crosshead_calibration.estimator import (
    CalibrationError,
    CalibrationEstimator,
    ConvergenceMonitor,
    EstimatorSettings,
)
from crosshead_calibration.sampling import DistinctSampleFilter, encoder_samples
from crosshead_calibration.scoring import fk_pose_errors, held_out_poses, parameter_report
from crosshead_model.plant import generate_plant, load_plant

MIN_STEP = 5e-4
HELD_OUT_POSES = held_out_poses()


def distinct(plant, poses):
    """Readings (n, 4) and poses (n, 3) of the samples the node would keep."""
    readings = encoder_samples(plant, poses)
    keep = DistinctSampleFilter(MIN_STEP).select(readings)
    return readings[keep], poses[keep]


def calibrate(plant, poses, *, readings=None, settings=None, measured=None):
    est = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution,
                               settings=settings, external=measured is not None)
    if readings is None:
        readings, poses = distinct(plant, poses)
    est.add_samples(readings, measured)
    result = est.solve()
    report = parameter_report(result.parameters, plant.model.geometry.to_vector(), plant.nominal.geometry,
                              plant.model.encoder_resolution)
    return est, result, report


@pytest.fixture(scope="module")
def default_run(scenario_poses):
    plant = load_plant()
    return (plant, *calibrate(plant, scenario_poses))


def test_default_plant_is_identified_to_a_few_encoder_counts(default_run):
    plant, est, result, report = default_run
    print(f"\ndefault plant, {result.fit_samples} fit samples: {report}, cond {result.condition_number:.3g}, "
          f"O1 {result.observability:.3g}, rank {result.rank}")
    assert result.sufficient_excitation and result.rank == 21
    assert report["param_rms_um_before"] > 150.0
    assert report["param_rms_um_after"] < 0.25 * report["param_rms_um_before"]
    assert report["accuracy_ratio"] <= 10.0
    # The residual left is the quantization alone (about 1 in units of count / sqrt(12)).
    assert 0.8 < result.residual_scale < 1.2


def test_estimate_is_consistent_with_its_reported_uncertainty(default_run):
    plant, est, result, report = default_run
    free = result.std > 0
    z = (result.parameters - plant.model.geometry.to_vector())[free] / result.std[free]
    assert np.max(np.abs(z)) < 4.0
    assert 0.3 < np.sqrt(np.mean(z ** 2)) < 2.0      # neither overconfident nor vacuous


def test_forward_kinematics_on_held_out_poses_improves(default_run):
    plant, est, result, report = default_run
    before = fk_pose_errors(plant.nominal.geometry, plant, HELD_OUT_POSES)
    after = fk_pose_errors(result.geometry(plant.nominal.geometry.elbow), plant, HELD_OUT_POSES)
    print(f"\nFK held-out position error: before rms {before.position_rms * 1e6:.1f} um "
          f"max {before.position_max * 1e6:.1f} um; after rms {after.position_rms * 1e6:.1f} um "
          f"max {after.position_max * 1e6:.1f} um")
    assert after.position_rms < 0.35 * before.position_rms
    nominal_err, estimate_err = est.holdout_error(plant.nominal.geometry.to_vector(), result.parameters)
    assert estimate_err < 0.05 * nominal_err


def test_accuracy_ratio_falls_with_the_number_of_samples(scenario_poses):
    plant = load_plant()
    readings, poses = distinct(plant, scenario_poses)
    ratios = []
    for n in (50, 200, 800, len(readings)):
        pick = np.linspace(0, len(readings) - 1, n).astype(int)      # spread over the whole motion
        ratios.append(calibrate(plant, poses[pick], readings=readings[pick])[2]["accuracy_ratio"])
    print(f"\nN at 50/200/800/{len(readings)} samples: {[round(r, 2) for r in ratios]}")
    assert ratios[0] > ratios[1] > ratios[2]
    assert ratios[3] <= 10.0


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_other_seeds_reach_the_same_quality(seed, scenario_poses):
    plant = generate_plant(seed=seed)
    _, result, report = calibrate(plant, scenario_poses)
    print(f"\nseed {seed}: {report}")
    assert result.sufficient_excitation
    assert report["accuracy_ratio"] <= 10.0
    assert report["param_rms_um_after"] < 0.25 * report["param_rms_um_before"]


@pytest.mark.parametrize("eccentricity, max_ratio, fk_gain", [(1e-4, 10.0, 0.6), (5e-4, 25.0, 0.9)])
def test_unmodelled_eccentricity_still_gives_a_useful_estimate(scenario_poses, eccentricity, max_ratio, fk_gain):
    plant = generate_plant(seed=1, eccentricity=eccentricity)
    est, result, report = calibrate(plant, scenario_poses)
    before = fk_pose_errors(plant.nominal.geometry, plant, HELD_OUT_POSES)
    after = fk_pose_errors(result.geometry(plant.nominal.geometry.elbow), plant, HELD_OUT_POSES)
    floor = fk_pose_errors(plant.model.geometry, plant, HELD_OUT_POSES)
    print(f"\neccentricity {eccentricity * 1e3:.1f} mrad: {report}, residual scale {result.residual_scale:.2f}, "
          f"FK rms {before.position_rms * 1e6:.1f} -> {after.position_rms * 1e6:.1f} um "
          f"(true geometry with the eccentric encoders: {floor.position_rms * 1e6:.1f} um)")
    # The model without its eccentricity terms (the default) cannot represent it; most of it is
    # absorbed into the geometry (a bias the residuals hardly show), so the bound is looser
    # than without it, but it still helps.
    assert report["param_rms_um_after"] < 0.6 * report["param_rms_um_before"]
    assert report["accuracy_ratio"] <= max_ratio
    assert after.position_rms < fk_gain * before.position_rms


def test_plant_without_errors_gives_nominal_within_uncertainty(scenario_poses):
    plant = generate_plant(seed=5, geometry_sigma=0.0, offset_sigma=0.0)
    _, result, _ = calibrate(plant, scenario_poses)
    free = result.std > 0
    deviation = (result.parameters - plant.nominal.geometry.to_vector())[free]
    assert np.all(np.abs(deviation) < 4.0 * result.std[free])
    assert np.array_equal(result.parameters[~free], plant.nominal.geometry.to_vector()[~free])


def test_glitching_encoder_is_rejected_and_counted(scenario_poses):
    plant = load_plant()
    readings, poses = distinct(plant, scenario_poses)
    rng = np.random.default_rng(7)
    bad = rng.choice(len(readings), 60, replace=False)
    readings[bad, rng.integers(0, 4, 60)] += rng.choice([-1, 1], 60) * rng.uniform(100, 2000, 60) \
        * plant.model.encoder_resolution
    _, result, report = calibrate(plant, poses, readings=readings)
    _, plain, plain_report = calibrate(plant, poses, readings=readings,
                                       settings=EstimatorSettings(huber_threshold=1e6, reject_threshold=1e7))
    print(f"\n60 glitches: outliers counted {result.outliers}, N {report['accuracy_ratio']:.2f} "
          f"(least squares without the robust loss: N {plain_report['accuracy_ratio']:.2f})")
    assert result.outliers >= 40          # most glitches fall in the fit set (4 of 5 samples)
    assert result.outliers <= 60
    assert report["accuracy_ratio"] <= 10.0
    assert plain_report["accuracy_ratio"] > 2 * report["accuracy_ratio"]


def test_low_excitation_is_reported_and_not_confident():
    plant = load_plant()
    rng = np.random.default_rng(3)
    poses = np.array([0.03, -0.02, 0.1]) + rng.uniform(-1.0, 1.0, (800, 3)) * [5e-4, 5e-4, 5e-3]
    est, result, _ = calibrate(plant, poses)
    assert not result.sufficient_excitation
    assert "insufficient excitation" in result.message
    assert result.rank < 21
    # Unidentified directions keep the prior: no length is claimed better than ~the tolerance.
    lengths = np.arange(24)[result.std[:24] > 0]
    assert np.max(result.std[lengths]) >= 0.5 * est.settings.prior_sigma
    monitor = ConvergenceMonitor(min_samples=100)
    assert not any(monitor.update(result, 1e-5) for _ in range(5))


def test_external_measurement_mode_combines_pose_and_encoders(scenario_poses):
    plant = load_plant()
    readings, poses = distinct(plant, scenario_poses[::3])
    rng = np.random.default_rng(11)
    sigma = np.array([1e-5, 1e-5, 1e-4])
    measured = poses + rng.normal(size=poses.shape) * sigma
    _, result, report = calibrate(plant, poses, readings=readings, measured=measured,
                                  settings=EstimatorSettings(pose_sigma=tuple(sigma)))
    _, self_only, self_report = calibrate(plant, poses, readings=readings)
    print(f"\nexternal (10 um, 0.1 mrad): {report}; self-calibration alike: {self_report}")
    assert result.sufficient_excitation
    assert report["param_abs_rms_um_after"] < 0.5 * self_report["param_abs_rms_um_after"]


def test_information_beyond_max_samples_is_folded_not_dropped(scenario_poses):
    plant = load_plant()
    readings, poses = distinct(plant, scenario_poses)
    est = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution,
                               settings=EstimatorSettings(max_samples=400))
    for chunk in np.array_split(readings, 8):
        est.add_samples(chunk)
        result = est.solve()
    assert result.fit_samples == est.fit_count > 3000
    report = parameter_report(result.parameters, plant.model.geometry.to_vector(), plant.nominal.geometry,
                              plant.model.encoder_resolution)
    pick = np.linspace(0, len(readings) - 1, 500).astype(int)
    small = calibrate(plant, poses[pick], readings=readings[pick])[2]
    assert report["accuracy_ratio"] < small["accuracy_ratio"]
    assert report["accuracy_ratio"] <= 10.0
    # the folded samples' misfit counts in the residual scale as their equations do (left
    # out, the scale would come out about sqrt(400 / 3900) = 0.3 of itself)
    raw = CalibrationEstimator(plant.nominal.geometry, encoder_resolution=plant.model.encoder_resolution)
    raw.add_samples(readings)
    assert result.residual_scale == pytest.approx(raw.solve().residual_scale, rel=0.03)


def test_convergence_needs_stable_estimates(default_run):
    plant, est, result, _ = default_run
    monitor = ConvergenceMonitor(min_samples=1000, required=2)
    assert not monitor.update(result, 7e-6)
    assert not monitor.update(result, 7e-6)
    assert monitor.update(result, 7e-6)
    moved = type(result)(**{**result.__dict__, "parameters": result.parameters + 5 * result.std})
    assert not monitor.update(moved, 7e-6)


@pytest.mark.parametrize("field, value, match", [
    ("prior_sigma", -1.0, "prior_sigma"),
    ("reject_threshold", 1.0, "reject_threshold"),
    ("holdout_every", 1, "holdout_every"),
    ("pose_sigma", (1.0, 0.0, 1.0), "pose_sigma"),
])
def test_invalid_settings_are_refused_with_the_field_named(field, value, match):
    with pytest.raises(CalibrationError, match=match):
        CalibrationEstimator(load_plant().nominal.geometry, encoder_resolution=1e-5,
                             settings=EstimatorSettings(**{field: value}))


def test_bad_sample_shapes_are_refused_and_nan_samples_counted():
    est = CalibrationEstimator(load_plant().nominal.geometry, encoder_resolution=1e-5)
    with pytest.raises(CalibrationError, match=r"shape \(n, 4\)"):
        est.add_samples(np.zeros((3, 3)))
    assert est.add_samples(np.full((2, 4), np.nan)) == 0
    assert est.rejected_input == 2
