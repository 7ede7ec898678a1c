"""Missing readings (DESIGN §10): a NaN position or rate is "no reading from that drive".

Three encoders still fix the three DOF: the estimator solves their equations exactly, the
controller goes on; with fewer it has no pose and sends zero torque until readings return.
The closed loop runs the planner's stadium through the harness with one encoder silent for
1.5 s and compares the tracking with the error of forward kinematics from the three
remaining encoders (the floor no controller using the nominal model can beat then).
"""
import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_bringup.metrics import metrics
from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.estimator import MissingReadingsError, StateEstimator
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles, jacobian
from crosshead_model.plant import load_plant

MODEL = load_robot()
WINDOW = (1.0, 2.5)


def _without(values, drives):
    out = np.array(values, dtype=float)
    out[list(drives)] = np.nan
    return out


@pytest.mark.parametrize("drive", range(4))
def test_three_encoders_give_the_exact_pose_and_three_rates_the_velocity(drive):
    pose = np.array([0.04, -0.03, 0.2])
    vel = np.array([0.12, 0.05, -0.4])
    phi = drive_angles(MODEL.geometry, pose)
    rates = jacobian(MODEL.geometry, pose) @ vel
    est = StateEstimator(MODEL)
    est.update(0.0, drive_angles(MODEL.geometry, pose - [1e-4, 0.0, 1e-3]))      # warm start nearby
    e = est.update(0.002, _without(phi, [drive]), _without(rates, [drive]))
    np.testing.assert_allclose(e.pose, pose, atol=1e-10)
    np.testing.assert_allclose(e.velocity, vel, atol=1e-9)
    assert e.velocity_from_rates and not e.cold_start
    assert e.missing.tolist() == [i == drive for i in range(4)]
    # the missing drive is seen at the model's angle of the estimate: the true one here
    np.testing.assert_allclose(e.drive_angles, phi, atol=1e-9)
    assert e.residual_norm < 1e-9


def test_a_cold_start_with_a_missing_encoder_finds_the_pose():
    pose = np.array([-0.05, 0.02, -0.1])
    e = StateEstimator(MODEL).update(0.0, _without(drive_angles(MODEL.geometry, pose), [2]))
    assert e.cold_start
    np.testing.assert_allclose(e.pose, pose, atol=1e-10)


def test_two_missing_encoders_leave_no_pose():
    phi = drive_angles(MODEL.geometry, (0.0, 0.0, 0.0))
    with pytest.raises(MissingReadingsError, match="only 2 of 4 encoders report .drive_1, drive_3 missing"):
        StateEstimator(MODEL).update(0.0, _without(phi, [0, 2]))


def test_two_missing_rates_fall_back_to_differenced_poses():
    pose, vel = np.array([0.02, 0.01, 0.1]), np.array([0.1, -0.05, 0.5])
    j = jacobian(MODEL.geometry, pose)
    est = StateEstimator(MODEL, filter_time_constant=0.0)
    for k in range(3):
        q = pose + vel * k * 1e-3
        e = est.update(k * 1e-3, drive_angles(MODEL.geometry, q), _without(j @ vel, [1, 3]))
    assert not e.velocity_from_rates
    np.testing.assert_allclose(e.velocity, vel, rtol=1e-3, atol=1e-4)


def test_controller_gives_zero_torque_without_a_pose_and_resumes():
    ctrl = Controller(MODEL, ControllerSettings(strategy="idc"))
    phi0 = drive_angles(MODEL.geometry, (0.0, 0.0, 0.0))
    phi1 = drive_angles(MODEL.geometry, (0.002, 0.0, 0.0))
    assert ctrl.step(0.0, phi0).status == "ok"
    pushed = ctrl.step(0.002, phi1)
    assert np.max(np.abs(pushed.torques)) > 0.1
    out = ctrl.step(0.004, _without(phi1, [1, 2]), np.full(4, np.nan))
    assert out.status == "no_pose" and np.all(out.torques == 0.0)
    assert "only 2 of 4 encoders" in out.message and "zero torque" in out.message
    one = ctrl.step(0.006, _without(phi1, [3]))
    assert one.status == "ok" and "no reading from drive_4" in one.message
    back = ctrl.step(0.008, phi1)
    assert back.status == "ok" and np.all(np.isfinite(back.torques))
    # the strategy restarted from the zero torque it last sent: no jump back to the old command
    assert np.max(np.abs(back.torques)) <= np.max(np.abs(pushed.torques)) + 1e-9
    assert ctrl.counters["no_pose"] == 1 and ctrl.counters["missing_readings"] == 2


class Dropout(Controller):
    """A controller whose drive ``drive`` reports nothing (NaN position and rate) in WINDOW."""

    def __init__(self, *args, drive: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.drive = drive

    def step(self, stamp, positions, velocities=None, efforts=None):
        if WINDOW[0] <= stamp < WINDOW[1]:
            positions = _without(positions, [self.drive])
            velocities = None if velocities is None else _without(velocities, [self.drive])
        return super().step(stamp, positions, velocities, efforts)


@pytest.fixture(scope="module")
def plant():
    return load_plant()


@pytest.mark.parametrize("drive", [1, 2])      # the two drives whose loss costs the most accuracy
def test_stadium_is_tracked_with_one_encoder_silent(plant, drive):
    ctrl = Dropout(plant.nominal, ControllerSettings(strategy="idc"), drive=drive)
    result = run(plant, "stadium", ControllerSettings(strategy="idc"), controller=ctrl)
    assert result.error is None
    assert np.all(np.isfinite(result.torques))
    window = result.window(*WINDOW)
    assert set(result.status) == {"ok"}
    assert ctrl.counters["missing_readings"] == int(window.sum())
    # the floor while the encoder is silent: FK with the nominal model from the other three
    est = StateEstimator(plant.nominal)
    floor = 0.0
    for k in np.flatnonzero(window):
        pose = est.update(result.t[k], _without(result.positions[k], [drive])).pose
        floor = max(floor, float(np.linalg.norm(pose[:2] - result.pose[k, :2])))
    error = np.linalg.norm(result.pose[:, :2] - result.planned[:, :2], axis=1)
    # measured: 0.568 mm (drive 2) and 0.616 mm (drive 3) against floors of 0.569 and 0.613 mm
    assert floor > 0.45e-3                                   # three encoders do see more model error
    assert error[window].max() < floor + 0.05e-3
    # before and after the dropout the usual bound holds (0.40 mm against a floor of 0.40 mm)
    m = metrics(result)["tracking"]
    assert error[~window].max() < m["kinematic_floor_mm"] * 1e-3 + 0.2e-3
    assert metrics(result)["torque"]["peak_Nm"] < 6.0
