"""Scoring: the gauge transform really is invisible to the encoders, and alignment undoes it."""

import numpy as np
import pytest

from crosshead_calibration import scoring
from crosshead_calibration.identification import evaluate_legs, wrap
from crosshead_calibration.sampling import excitation_poses
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles
from crosshead_model.plant import generate_plant

THETA = np.array([2e-3, -1e-3, 4e-3, 1e-3, 5e-4, -8e-4, -3e-3])


def _transform_pose(q, theta):
    tx, ty, alpha, sigma, cx, cy, beta = theta
    rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # noqa: E731
    xy = np.exp(sigma) * rot(alpha) @ (q[:2] + rot(q[2]) @ np.array([cx, cy])) + np.array([tx, ty])
    return np.array([xy[0], xy[1], q[2] + alpha + beta])


def test_gauge_transform_leaves_every_encoder_reading_unchanged():
    g = generate_plant(seed=2).model.geometry
    moved = scoring.gauge_transform(g.to_vector(), THETA)
    assert np.max(np.abs(moved - g.to_vector())) > 1e-3       # it does change the parameters
    for q in excitation_poses(40):
        before = evaluate_legs(g.to_vector(), g.elbow, q[None]).drive_angles[0]
        after = evaluate_legs(moved, g.elbow, _transform_pose(q, THETA)[None]).drive_angles[0]
        np.testing.assert_allclose(wrap(after - before), 0.0, atol=1e-12)
    np.testing.assert_allclose(before, drive_angles(g, q), atol=1e-12)


def test_alignment_recovers_a_pure_gauge_change():
    nominal = load_robot().geometry
    truth = generate_plant(seed=4).model.geometry.to_vector()
    estimate = scoring.gauge_transform(truth, THETA)
    al = scoring.align(estimate, truth, nominal)
    assert al.rms < 1e-9
    assert al.absolute_rms > 1e-4
    # a real error survives the alignment
    bumped = estimate.copy()
    bumped[12] += 1e-4                                          # inner_length[1]
    assert scoring.align(bumped, truth, nominal).rms > 1e-5


def test_accuracy_ratio_counts_one_count_times_the_outer_arm():
    res = 2 * np.pi / 2 ** 18
    assert scoring.accuracy_ratio(10 * res * 0.3, res, 0.3) == pytest.approx(10.0)


def test_fk_pose_errors_vanish_for_the_true_model_and_not_for_nominal():
    plant = generate_plant(seed=1, quantize=False)
    poses = excitation_poses(20)
    assert scoring.fk_pose_errors(plant.model.geometry, plant, poses).position_max < 1e-9
    assert scoring.fk_pose_errors(plant.nominal.geometry, plant, poses).position_rms > 5e-5


def test_report_section_has_the_design_keys_and_scores_truth_as_perfect():
    plant = generate_plant(seed=1)
    keys = {"converged", "param_rms_um_before", "param_rms_um_after", "fk_err_um_before", "fk_err_um_after",
            "accuracy_ratio"}
    truth = scoring.report_section(plant.model.geometry.to_vector(), plant, converged=True,
                                   poses=scoring.held_out_poses(30))
    assert keys <= set(truth)
    assert truth["param_rms_um_after"] < 1e-3 and truth["accuracy_ratio"] < 1e-3
    assert truth["fk_err_um_after"] < 10.0 < truth["fk_err_um_before"]     # quantization only
    nominal = scoring.report_section(plant.nominal.geometry.to_vector(), plant, converged=False,
                                     poses=scoring.held_out_poses(30))
    assert nominal["param_rms_um_after"] == pytest.approx(nominal["param_rms_um_before"])
