"""The switch of the pose to three encoders is bumpless.

When an encoder is left out (or its reading goes missing, or comes back), the FK of the other
encoders differs from the last estimate by the model's geometry error seen through them. The
estimator carries that offset and lets it decay to zero over ``switch_time`` along a quintic
(position, velocity and acceleration continuous), with its rate in the velocity; after
``switch_time`` the estimate is the new set's FK. In closed loop the law then sees no step:
after an encoder jump on encoder 1 or 4 at 1.0 s on the stadium, the estimate stays within
0.05 mm of the reference (measured with idc and GPC: 0.017 .. 0.036 mm; a switch in one step:
0.10 .. 0.18 mm), and the tracking error stays within 0.02 mm of the floor of the encoders in
use up to 2.0 s.
"""
import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_bringup.metrics import metrics
from crosshead_controller.controller import ENCODER_SWITCH_TIME, Controller, ControllerSettings
from crosshead_controller.estimator import StateEstimator
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles, jacobian
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario

MODEL = load_robot()
FAULT_TIME = 1.0


@pytest.fixture(scope="module")
def stadium():
    return plan_scenario("stadium", period=0.002, start_time=0.2).trajectory


def _readings(pose):
    """Readings whose four-encoder FK differs from the three-encoder one (encoder 2 off by
    2e-4 rad: the model's geometry error seen through one encoder)."""
    phi = drive_angles(MODEL.geometry, pose)
    phi[1] += 2e-4
    return phi


@pytest.mark.parametrize("velocity_source", ["rates", "differenced"])
def test_the_pose_blends_from_four_encoders_to_three_and_ends_on_their_fk(velocity_source):
    h, switch = 0.002, 0.05
    pose, vel = np.array([0.03, -0.02, 0.1]), np.array([0.05, 0.02, 0.1])
    est = StateEstimator(MODEL, velocity_source=velocity_source, switch_time=switch)
    plain = StateEstimator(MODEL, velocity_source=velocity_source)          # the missing path at once
    poses, vels, fks = [], [], []
    for k in range(60):
        q = pose + vel * k * h
        phi = _readings(q)
        rates = jacobian(MODEL.geometry, q) @ vel
        if k >= 10:
            phi[3], rates[3] = np.nan, np.nan
        e = est.update(k * h, phi, rates)
        poses.append(e.pose)
        vels.append(e.velocity)
        fks.append(plain.update(k * h, phi, rates).pose)
    poses, vels, fks = np.array(poses), np.array(vels), np.array(fks)
    step = np.linalg.norm(fks[10, :2] - fks[9, :2] - vel[:2] * h)
    assert step > 1e-5                                   # the two sets' FK differ (~20 um here)
    # no step at the switch: the estimate moves by the motion, within a small share of the step
    assert np.linalg.norm(poses[10, :2] - poses[9, :2] - vel[:2] * h) <= 0.05 * step
    offset = np.linalg.norm((poses - fks)[:, :2], axis=1)
    assert np.all(np.diff(offset[10:]) <= 1e-12)        # it decays without overshoot ...
    done = int(round(switch / h)) + 11
    np.testing.assert_array_equal(poses[done:], fks[done:])     # ... to the three encoders' FK
    # the velocity carries the offset's rate: it is the derivative of the estimate
    diff = (poses[11:done + 1] - poses[10:done]) / h
    mid = 0.5 * (vels[11:done + 1] + vels[10:done])
    tol = 0.05 * step / h if velocity_source == "rates" else 0.3 * step / h
    assert np.max(np.abs(diff - mid)) <= tol


def test_without_a_switch_time_the_missing_path_is_the_fk_at_once():
    pose = np.array([0.03, -0.02, 0.1])
    est = StateEstimator(MODEL)
    est.update(0.0, _readings(pose))
    phi = _readings(pose)
    phi[3] = np.nan
    np.testing.assert_allclose(est.update(0.002, phi).pose, StateEstimator(MODEL).update(0.0, phi).pose, atol=1e-12)


@pytest.mark.parametrize("strategy", ["idc", "gpc"])
@pytest.mark.parametrize("drive", [1, 4])
def test_the_law_sees_no_step_when_an_encoder_is_left_out(stadium, strategy, drive):
    assert ENCODER_SWITCH_TIME > 0
    plant = load_plant(faults=[{"kind": "encoder_jump", "drive": drive, "time": FAULT_TIME, "value": 1e-3}])
    settings = ControllerSettings(strategy=strategy)
    ctrl = Controller(plant.nominal, settings)
    result = run(plant, stadium, settings, controller=ctrl, duration=2.0)
    assert [(f.kind, f.drive) for f in ctrl.faults] == [("encoder_jump", drive - 1)]
    after = (result.t >= FAULT_TIME - 1e-9) & (result.t < FAULT_TIME + 0.3)
    seen = np.linalg.norm(result.estimated_pose[after, :2] - result.planned[after, :2], axis=1)
    assert seen.max() <= 0.05e-3
    tracking = metrics(result)["tracking"]
    assert tracking["e_xy_max_mm"] - tracking["kinematic_floor_mm"] <= 0.02
