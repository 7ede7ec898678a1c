"""Kinematics checked against geometry itself: IK/FK inverse pairs, finite differences,
symmetry of the layout, and the design's conditioning claim."""
import numpy as np
import pytest

from crosshead_model import (
    UnreachablePoseError,
    drive_angles,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    jacobian_dot,
    load_robot,
    velocity_from_drive_rates,
)
from crosshead_model.plant import generate_plant

GEOM = load_robot().geometry
RNG = np.random.default_rng(42)
POSES = RNG.uniform([-0.1, -0.1, -0.5], [0.1, 0.1, 0.5], size=(40, 3))


def test_home_elbows_match_the_design():
    ik = inverse_kinematics(GEOM, [0, 0, 0])
    expected = [[-0.05, -0.346], [0.346, -0.05], [0.05, 0.346], [-0.346, 0.05]]
    np.testing.assert_allclose(ik.elbows, expected, atol=1e-3)
    # arms have their lengths: |A C| = outer, |C B| = inner
    np.testing.assert_allclose(np.linalg.norm(ik.elbows - GEOM.base, axis=1), GEOM.outer_length, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ik.platform_points - ik.elbows, axis=1), GEOM.inner_length, rtol=1e-12)


@pytest.mark.parametrize("pose", POSES[:20].tolist())
def test_ik_then_fk_returns_the_pose(pose):
    phi = drive_angles(GEOM, pose)
    cold = forward_kinematics(GEOM, phi)
    assert cold.converged
    np.testing.assert_allclose(cold.pose, pose, atol=1e-11)
    assert cold.residual_norm < 1e-12
    warm = forward_kinematics(GEOM, phi, guess=np.asarray(pose) + [2e-3, -1e-3, 1e-2])
    np.testing.assert_allclose(warm.pose, pose, atol=1e-11)
    assert warm.iterations <= 6


def test_cold_start_finds_the_assembly_mode_from_far_away():
    pose = np.array([0.09, -0.08, 0.45])
    phi = drive_angles(GEOM, pose)
    # a warm start from the opposite corner must still end in the robot's assembly mode
    fk = forward_kinematics(GEOM, phi, guess=[-0.1, 0.1, -0.5])
    np.testing.assert_allclose(fk.pose, pose, atol=1e-10)
    ik = inverse_kinematics(GEOM, fk.pose)
    d = ik.platform_points - GEOM.base
    e = ik.elbows - GEOM.base
    np.testing.assert_array_equal(np.sign(d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]), GEOM.elbow)


def test_fk_residual_measures_inconsistent_readings():
    pose = POSES[3]
    phi = drive_angles(GEOM, pose)
    small = forward_kinematics(GEOM, phi + [1e-4, 0, 0, 0]).residual_norm
    large = forward_kinematics(GEOM, phi + [1e-3, 0, 0, 0]).residual_norm
    assert small > 1e-7
    assert large / small == pytest.approx(10.0, rel=0.05)   # first order in the inconsistency


def test_encoder_offset_is_added_to_the_arm_angle():
    g = GEOM.with_parameters({"geometry.encoder_offset": [0.01, -0.02, 0.0, 0.03]})
    ik = inverse_kinematics(g, POSES[0])
    np.testing.assert_allclose(ik.drive_angles - ik.arm_angles, [0.01, -0.02, 0.0, 0.03], atol=1e-15)
    np.testing.assert_allclose(forward_kinematics(g, ik.drive_angles).pose, POSES[0], atol=1e-11)


@pytest.mark.parametrize("pose", POSES[:10].tolist())
def test_jacobian_matches_finite_differences_of_ik(pose):
    h = 1e-6
    fd = np.column_stack([(drive_angles(GEOM, pose + h * e) - drive_angles(GEOM, pose - h * e)) / (2 * h)
                          for e in np.eye(3)])
    np.testing.assert_allclose(jacobian(GEOM, pose), fd, atol=1e-7)


@pytest.mark.parametrize("pose", POSES[10:20].tolist())
def test_jacobian_dot_matches_finite_differences_of_j(pose):
    qd = RNG.normal(size=3) * [0.4, 0.4, 3.0]
    h = 1e-6
    fd = (jacobian(GEOM, pose + h * qd) - jacobian(GEOM, pose - h * qd)) / (2 * h)
    np.testing.assert_allclose(jacobian_dot(GEOM, pose, qd), fd, atol=1e-6)


def test_velocity_from_drive_rates_inverts_j():
    q, qd = POSES[5], np.array([0.2, -0.1, 1.5])
    jac = jacobian(GEOM, q)
    np.testing.assert_allclose(velocity_from_drive_rates(jac, jac @ qd), qd, atol=1e-13)


def test_unreachable_pose_names_the_leg_and_reason():
    with pytest.raises(UnreachablePoseError, match="leg 1 would be stretched") as info:
        inverse_kinematics(GEOM, [0.5, 0.0, 0.0])
    assert info.value.leg == 0
    with pytest.raises(UnreachablePoseError, match="folded"):
        inverse_kinematics(GEOM, [-0.3, -0.35, 0.0])   # B1 right on top of A1


def test_drive_angles_stay_continuous_across_pi():
    # leg 3 sits near -pi at home; rotating the platform must not wrap its angle
    psis = np.linspace(-0.5, 0.5, 201)
    phis = np.array([drive_angles(GEOM, [0.0, 0.0, p]) for p in psis])
    assert np.max(np.abs(np.diff(phis, axis=0))) < 0.05
    assert phis[:, 2].min() < -np.pi < phis[:, 2].max()


def test_layout_is_four_fold_symmetric():
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    for pose in POSES[:10]:
        turned = np.array([*(rot @ pose[:2]), pose[2]])
        phi, phi_t = drive_angles(GEOM, pose), drive_angles(GEOM, turned)
        # leg i of the pose becomes leg i+1 of the turned pose, its angle + pi/2 (mod 2 pi)
        diff = phi_t[[1, 2, 3, 0]] - phi - np.pi / 2
        np.testing.assert_allclose(np.angle(np.exp(1j * diff)), 0.0, atol=1e-12)


def test_fk_of_a_plant_with_errors_leaves_a_residual():
    plant = generate_plant(seed=3)
    pose = POSES[7]
    true_readings = inverse_kinematics(plant.model.geometry, pose).drive_angles
    fk = forward_kinematics(GEOM, true_readings)   # the nominal model sees inconsistent readings
    assert fk.converged
    assert 1e-6 < fk.residual_norm < 1e-3
    assert np.linalg.norm(fk.pose[:2] - pose[:2]) < 5e-3
