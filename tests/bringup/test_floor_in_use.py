"""The kinematic floor of the encoders the controller uses: every encoder until it declares an
encoder fault, the ones still in use from then on; the floor of every encoder is kept as
``kinematic_floor_healthy_mm``."""
from types import SimpleNamespace

import numpy as np
import pytest

from crosshead_bringup.bag_data import Series, SuiteBag, encoder_faults
from crosshead_bringup.harness import run
from crosshead_bringup.metrics import encoder_faults_of, encoder_mask, fk_in_use, fk_poses, metrics
from crosshead_bringup.report import bag_run
from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_model.geometry import load_robot
from crosshead_model.mechanism import mechanism_of
from crosshead_model.plant import load_plant

NOMINAL = load_robot()


def _poses(count: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, count)
    return np.column_stack([0.02 * np.sin(2 * np.pi * s), 0.015 * np.cos(2 * np.pi * s), 0.05 * s])


def _readings(poses: np.ndarray) -> np.ndarray:
    mech = mechanism_of(NOMINAL)
    return np.array([mech.inverse_kinematics(NOMINAL, q) for q in poses])


def test_the_mask_leaves_an_encoder_out_from_the_step_of_its_declaration():
    t = np.arange(10) * 0.002
    mask = encoder_mask(t, 4, [(0.01, 2)])
    assert mask[:5].all() and mask[5:, [0, 1, 3]].all() and not mask[5:, 2].any()
    assert encoder_mask(t, 4).all()
    with pytest.raises(ValueError, match="drive index 4"):
        encoder_mask(t, 4, [(0.0, 4)])
    faults = [SimpleNamespace(kind="torque_loss", drive=1, time=0.5),
              SimpleNamespace(kind="encoder_freeze", drive=3, time=0.7),
              SimpleNamespace(kind="encoder_dropout", drive=0, time=0.8),
              SimpleNamespace(kind="unisolable", drive=-1, time=0.9)]
    # a dropout leaves its encoder in use: the controller takes the readings when they return
    assert encoder_faults_of(faults) == [(0.7, 3)]


def test_fk_of_the_encoders_in_use_does_without_a_jumped_encoder():
    poses = _poses(200)
    phi = _readings(poses)
    phi[120:, 1] += 1e-2                 # encoder 2 jumps at row 120, declared at row 125
    in_use = encoder_mask(np.arange(200) * 0.002, 4, [(125 * 0.002, 1)])
    every = fk_poses(NOMINAL, phi)
    used = fk_in_use(NOMINAL, phi, in_use, every)
    np.testing.assert_array_equal(used[:125], every[:125])
    np.testing.assert_allclose(used[125:], poses[125:], atol=1e-9)
    assert np.max(np.abs(every[125:, :2] - poses[125:, :2])) > 1e-3
    # a missing reading: the pose from the others, as the controller does without it (the
    # FK of every encoder has none there); the one left out may read or not; another one
    # missing leaves too few for the pose
    phi[10, 3] = phi[150, 1] = phi[160, 3] = np.nan
    used = fk_in_use(NOMINAL, phi, in_use)
    np.testing.assert_allclose(used[10], poses[10], atol=1e-9)
    assert np.isnan(fk_poses(NOMINAL, phi)[10]).all()
    np.testing.assert_allclose(used[150], poses[150], atol=1e-9)
    assert np.isnan(fk_in_use(NOMINAL, phi, in_use)[160]).all()


def _suite_bag(t, poses, phi, diagnostics):
    empty = Series(np.zeros(0), np.zeros((0, 0)))
    return SuiteBag(path=None, ground_truth=Series(t, poses), joint_positions=Series(t, phi),
                    joint_velocities=empty, applied_torques=empty, commands=Series(t, np.zeros((t.size, 4))),
                    estimated_pose=empty, calibration=empty, diagnostics=diagnostics)


def test_a_bag_report_takes_the_encoders_in_use_from_the_controllers_statuses():
    t = np.arange(200) * 0.002
    poses = _poses(200)
    phi = _readings(poses)
    phi[120:, 3] += 1e-2
    # the status says "left out" while its kind is being told, then with the time detected
    diagnostics = [(0.1, "controller_node: drive_4", {"encoder": "in use", "drive": "in use"}),
                   (0.25, "controller_node: drive_4", {"encoder": "left out", "drive": "in use"}),
                   (0.26, "controller_node: drive_4", {"encoder": "left out", "drive": "in use",
                                                       "kind": "encoder_jump", "time_detected": "0.240000"}),
                   (0.26, "controller_node: drive_2", {"encoder": "in use", "drive": "commanded zero",
                                                       "kind": "torque_loss", "time_detected": "0.1"}),
                   (0.3, "sim_node: sim", {"encoder": "left out"})]
    assert encoder_faults(diagnostics, ("drive_1", "drive_2", "drive_3", "drive_4")) == [(0.24, 3)]
    assert encoder_faults(diagnostics[:2], ("drive_1", "drive_2", "drive_3", "drive_4")) == [(0.25, 3)]
    result = bag_run(_suite_bag(t, poses, phi, diagnostics), NOMINAL)
    assert result.encoders_in_use[:120].all() and not result.encoders_in_use[120:, 3].any()
    tr = metrics(result, NOMINAL)["tracking"]
    # the readings are the model's own: the encoders in use fix the pose exactly
    assert tr["kinematic_floor_healthy_mm"] > 1.0
    assert tr["kinematic_floor_mm"] < 1e-6 and tr["kinematic_floor_psi_mrad"] < 1e-6
    late = bag_run(_suite_bag(t, poses, phi, diagnostics[:1]), NOMINAL)
    assert late.encoders_in_use.all()
    tr = metrics(late, NOMINAL)["tracking"]
    assert tr["kinematic_floor_mm"] == tr["kinematic_floor_healthy_mm"] > 1.0


@pytest.fixture(scope="module")
def jump_run():
    """Stadium with idc, a 10 mrad jump of encoder 3 at 1.0 s: the monitor leaves it out."""
    plant = load_plant(seed=1, faults=[{"kind": "encoder_jump", "drive": 3, "time": 1.0, "value": 1e-2}])
    settings = ControllerSettings(strategy="idc")
    controller = Controller(plant.nominal, settings)
    return run(plant, "stadium", settings, controller=controller, duration=2.0), controller


def test_an_encoder_jump_leaves_the_floor_in_use_far_below_the_healthy_one(jump_run):
    result, controller = jump_run
    faults = encoder_faults_of(controller.faults)
    assert [drive for _, drive in faults] == [2] and 1.0 <= faults[0][0] < 1.01
    tr = metrics(result, encoder_faults=faults)["tracking"]
    print(f"\nencoder_jump 10 mrad: floor in use {tr['kinematic_floor_mm']:.4f} mm, "
          f"every encoder {tr['kinematic_floor_healthy_mm']:.4f} mm, e_xy max {tr['e_xy_max_mm']:.4f} mm")
    assert tr["kinematic_floor_healthy_mm"] > 1.0
    assert tr["kinematic_floor_mm"] < 0.5 * tr["kinematic_floor_healthy_mm"]
    assert tr["kinematic_floor_psi_mrad"] < 0.5 * tr["kinematic_floor_healthy_psi_mrad"]
    # the controller tracks to the floor of what it uses
    assert tr["e_xy_max_mm"] < tr["kinematic_floor_mm"] + 0.05
    # the same from a mask, and from the faults the harness result carries; with every
    # encoder in use the floor of every encoder
    mask = encoder_mask(result.t, 4, faults)
    assert metrics(result, encoders_in_use=mask)["tracking"] == tr
    assert metrics(result)["tracking"] == tr
    plain = metrics(result, encoders_in_use=np.ones_like(mask))["tracking"]
    assert plain["kinematic_floor_mm"] == plain["kinematic_floor_healthy_mm"] == tr["kinematic_floor_healthy_mm"]


def test_without_a_fault_both_floors_are_the_same_numbers():
    plant = load_plant(seed=1)
    settings = ControllerSettings(strategy="idc")
    controller = Controller(plant.nominal, settings)
    result = run(plant, "stadium", settings, controller=controller, duration=1.0)
    assert controller.faults == []
    tr = metrics(result, encoder_faults=encoder_faults_of(controller.faults))["tracking"]
    assert tr == metrics(result)["tracking"]
    assert tr["kinematic_floor_mm"] == tr["kinematic_floor_healthy_mm"] > 0.1
    assert tr["kinematic_floor_psi_mrad"] == tr["kinematic_floor_healthy_psi_mrad"]
