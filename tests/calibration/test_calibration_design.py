"""The excitation design (crosshead_calibration.design) and the tour it gives.

Checked: the D-optimal shares meet the equivalence theorem's condition (no candidate pose's
variance r^T M^-1 r above the number of parameters, which holds only at the optimum) and
carry more information than uniform shares; the planner's ``calibration`` tour
tells more about the geometry in 20 s than the ``calibration_legacy`` scenario in the same time
(smallest singular value and log det of the identification rows along both plans).
"""
import numpy as np
import pytest

from crosshead_calibration import design
from crosshead_model.crosshead_mechanism import CROSSHEAD
from crosshead_model.geometry import load_robot
from crosshead_planner.scenarios import CALIBRATION_TOUR, plan_scenario

MODEL = load_robot()
SIGMA = MODEL.encoder_resolution / np.sqrt(12.0)


@pytest.fixture(scope="module")
def coarse():
    poses = design.candidate_poses(MODEL, CROSSHEAD, steps=(7, 7, 5))
    return poses, design.pose_rows(MODEL, poses, SIGMA)


def test_candidates_lie_inside_the_margins_and_the_limits(coarse):
    poses, rows = coarse
    assert len(poses) > 200 and rows.shape == (len(poses), 21)
    lower, upper = (0.95 * np.asarray(b) for b in CROSSHEAD.soft_limits)
    assert np.all(poses >= lower - 1e-12) and np.all(poses <= upper + 1e-12)
    for q in poses[::17]:
        figures = CROSSHEAD.margin_figures(MODEL, q)
        assert all(figures[k].value >= v for k, v in CROSSHEAD.margin_thresholds.items())


def test_d_optimal_shares_meet_the_equivalence_condition(coarse):
    _, rows = coarse
    w = design.d_optimal_weights(rows, iterations=3000)
    info = (rows * w[:, None]).T @ rows
    variance = np.einsum("ij,jk,ik->i", rows, np.linalg.inv(info), rows)
    p = rows.shape[1]
    # Kiefer-Wolfowitz: max_i r_i^T M^-1 r_i >= p for every design, = p only at the D-optimum
    assert variance.max() <= 1.05 * p
    uniform = design.information_figures(rows, np.full(len(rows), 1.0 / len(rows)))
    optimal = design.information_figures(rows, w)
    assert optimal.log_det > uniform.log_det + 10.0
    assert optimal.smallest_singular_value > uniform.smallest_singular_value


def _rows_over(name, seconds=20.0, every=0.02):
    trajectory = plan_scenario(name, period=0.002, start_time=0.0).trajectory
    times = np.arange(0.0, seconds, every)
    poses = np.asarray(trajectory.sample_many(times)[0])
    return design.pose_rows(MODEL, poses, SIGMA)


def test_the_designed_tour_tells_more_in_20_s_than_the_legacy_scenario():
    designed = design.information_figures(_rows_over("calibration"))
    legacy = design.information_figures(_rows_over("calibration_legacy"))
    assert designed.smallest_singular_value > 2.0 * legacy.smallest_singular_value
    assert designed.log_det > legacy.log_det + 20.0


def test_the_stored_tour_is_the_design_of_the_fine_grid():
    """The planner keeps the poses as constants (it does not import the calibration
    package): they are the design's 30 heaviest poses, in its order."""
    poses = design.candidate_poses(MODEL, CROSSHEAD)
    w = design.d_optimal_weights(design.pose_rows(MODEL, poses, SIGMA))
    np.testing.assert_allclose(design.tour(poses, w, len(CALIBRATION_TOUR)), CALIBRATION_TOUR, atol=1e-3)
