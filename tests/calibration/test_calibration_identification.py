"""Identification model: checked against crosshead_model's kinematics and finite differences."""

import numpy as np
import pytest

from crosshead_calibration import identification as ident
from crosshead_calibration.sampling import encoder_samples, excitation_poses
from crosshead_model import kinematics
from crosshead_model.plant import generate_plant


@pytest.fixture(scope="module")
def plant():
    return generate_plant(seed=3)


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(0)
    return rng.uniform(-1.0, 1.0, (60, 3)) * [0.1, 0.1, 0.5]


def test_drive_angles_and_jacobian_match_the_model_library(plant, poses):
    g = plant.model.geometry
    ev = ident.evaluate_legs(g.to_vector(), g.elbow, poses)
    ref = np.array([kinematics.drive_angles(g, q) for q in poses])
    jac = np.array([kinematics.jacobian(g, q) for q in poses])
    assert ev.reachable.all()
    np.testing.assert_allclose(ident.wrap(ev.drive_angles - ref), 0.0, atol=1e-12)
    np.testing.assert_allclose(ev.pose_jacobian, jac, atol=1e-10)


def test_parameter_jacobian_matches_finite_differences(plant, poses):
    g = plant.model.geometry
    p = g.to_vector()
    full = ident.scatter_rows(ident.evaluate_legs(p, g.elbow, poses).parameter_jacobian)
    h = 1e-7
    for j in range(ident.NUM_PARAMETERS):
        dp = np.zeros_like(p)
        dp[j] = h
        fd = (ident.evaluate_legs(p + dp, g.elbow, poses).drive_angles
              - ident.evaluate_legs(p - dp, g.elbow, poses).drive_angles) / (2 * h)
        np.testing.assert_allclose(full[:, :, j], fd, atol=1e-6, err_msg=ident.parameter_names()[j])


def test_left_null_vector_annihilates_the_jacobian(plant, poses):
    g = plant.model.geometry
    jac = ident.evaluate_legs(g.to_vector(), g.elbow, poses).pose_jacobian
    n = ident.left_null_vector(jac)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    np.testing.assert_allclose(np.einsum("ni,nia->na", n, jac), 0.0, atol=1e-12)


def test_pose_elimination_recovers_poses_and_leaves_only_quantization(plant):
    g = plant.model.geometry
    q = excitation_poses(300)
    phi = encoder_samples(plant, q)
    sigma = plant.model.encoder_resolution / np.sqrt(12.0)
    rs = ident.reduced_system(g.to_vector(), g.elbow, phi, np.zeros_like(q), encoder_sigma=sigma)
    assert rs.valid.all()
    # One count of a drive moves the platform by tens of micrometres at most.
    assert np.max(np.abs(rs.poses[:, :2] - q[:, :2])) < 5e-5
    # Under the true geometry the redundant equation holds up to quantization: ~U(-1/2, 1/2) count.
    assert 0.7 < np.std(rs.residual) < 1.3
    nominal = plant.nominal.geometry
    wrong = ident.reduced_system(nominal.to_vector(), nominal.elbow, phi, rs.poses, encoder_sigma=sigma)
    assert np.std(wrong.residual[wrong.valid]) > 20.0


def test_reduced_jacobian_predicts_the_change_of_the_reduced_residual(plant):
    g = plant.model.geometry
    q = excitation_poses(100)
    phi = encoder_samples(plant, q)
    nominal = plant.nominal.geometry.to_vector()
    rs0 = ident.reduced_system(nominal, g.elbow, phi, q, encoder_sigma=1e-5)
    rng = np.random.default_rng(1)
    step = rng.normal(0.0, 1e-6, 28)
    rs1 = ident.reduced_system(nominal + step, g.elbow, phi, rs0.poses, encoder_sigma=1e-5)
    change = (rs1.residual - rs0.residual)[:, 0]
    predicted = rs0.jacobian[:, 0, :] @ step
    assert np.max(np.abs(change - predicted)) < 0.02 * np.max(np.abs(predicted))


def test_external_mode_gives_four_equations_per_sample(plant):
    g = plant.model.geometry
    q = excitation_poses(50)
    phi = encoder_samples(plant, q)
    rs = ident.reduced_system(g.to_vector(), g.elbow, phi, q, encoder_sigma=1e-5, measured_poses=q,
                              pose_weight=np.array([1e5, 1e5, 1e4]))
    assert rs.residual.shape == (50, 4) and rs.jacobian.shape == (50, 4, 28)
    assert rs.valid.all()
