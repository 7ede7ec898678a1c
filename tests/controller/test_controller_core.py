"""Controller core without ROS: estimator, reference follower, settings, step rules."""
import numpy as np
import pytest
from controller_helpers import circle_trajectory

from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.errors import SettingsError
from crosshead_controller.estimator import StateEstimator
from crosshead_controller.reference import ReferenceFollower, sample_one
from crosshead_controller.settings import make_strategy
from crosshead_controller.strategy import ControlInput, strategy_names
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles, jacobian
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_model.trajectory import Trajectory

MODEL = load_robot()


# -- estimator ----------------------------------------------------------------------------------
def test_estimator_cold_starts_then_warm_starts_and_finds_the_pose():
    est = StateEstimator(MODEL)
    pose = np.array([0.06, -0.04, 0.3])
    e = est.update(0.0, drive_angles(MODEL.geometry, pose))
    assert e.cold_start
    np.testing.assert_allclose(e.pose, pose, atol=1e-10)
    pose2 = pose + [1e-4, 2e-4, -1e-3]
    e2 = est.update(0.002, drive_angles(MODEL.geometry, pose2))
    assert not e2.cold_start and est.cold_starts == 1
    np.testing.assert_allclose(e2.pose, pose2, atol=1e-10)
    assert e2.residual_norm < 1e-9


def test_velocity_from_rates_and_from_differences():
    pose, vel = np.array([0.02, 0.01, 0.1]), np.array([0.1, -0.05, 0.5])
    j = jacobian(MODEL.geometry, pose)
    est = StateEstimator(MODEL)
    e = est.update(0.0, drive_angles(MODEL.geometry, pose), j @ vel)
    assert e.velocity_from_rates
    np.testing.assert_allclose(e.velocity, vel, atol=1e-12)
    diff = StateEstimator(MODEL, velocity_source="differenced", filter_time_constant=0.0)
    dt = 1e-3
    for k in range(3):
        q = pose + vel * k * dt
        e = diff.update(k * dt, drive_angles(MODEL.geometry, q), j @ vel)
    assert not e.velocity_from_rates
    np.testing.assert_allclose(e.velocity, vel, rtol=1e-3, atol=1e-4)
    # NaN rates fall back to differences even in "rates" mode
    mixed = StateEstimator(MODEL)
    for k in range(30):
        e = mixed.update(k * dt, drive_angles(MODEL.geometry, pose + vel * k * dt), np.full(4, np.nan))
    assert not e.velocity_from_rates and np.linalg.norm(e.velocity - vel) < 0.01 * np.linalg.norm(vel)


def test_fk_residual_flags_an_inconsistent_encoder():
    est = StateEstimator(MODEL)
    phi = drive_angles(MODEL.geometry, (0.0, 0.0, 0.0))
    healthy = est.update(0.0, phi).residual_norm
    phi[2] += 0.01              # one encoder 10 mrad off
    broken = est.update(0.002, phi).residual_norm
    assert healthy < 1e-9 and broken > 1e-4


# -- reference ------------------------------------------------------------------------------------
def test_sample_one_equals_trajectory_sample():
    traj = circle_trajectory(cruise=0.3)
    for t in np.linspace(-0.1, traj.end_time + 0.1, 97):
        ref = sample_one(traj, float(t))
        exp = traj.sample(float(t))
        for a, b in zip(ref, exp):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_follower_holds_then_follows_latest_started_and_holds_the_end():
    f = ReferenceFollower()
    f.hold((0.01, 0.0, 0.0))
    first = Trajectory(1.0, 0.1, np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]]), np.zeros((2, 3)), np.zeros((2, 3)))
    second = Trajectory(2.0, 0.1, np.array([[0.0, 0.05, 0.0], [0.0, 0.06, 0.0]]), np.zeros((2, 3)),
                        np.zeros((2, 3)))
    f.add(second)
    f.add(first)
    np.testing.assert_allclose(f.sample(0.5).pose, [0.01, 0.0, 0.0])        # before any start: hold
    np.testing.assert_allclose(f.sample(1.05).pose, first.sample(1.05)[0])   # first is active
    np.testing.assert_allclose(f.sample(1.5).pose, [0.02, 0.0, 0.0])          # its end is held
    assert np.all(f.sample(1.5).velocity == 0)
    np.testing.assert_allclose(f.sample(2.0).pose, [0.0, 0.05, 0.0])          # second takes over
    p, v, a = f.preview(1.9, 3, 0.05)
    np.testing.assert_allclose(p[0], [0.02, 0.0, 0.0])
    np.testing.assert_allclose(p[1], [0.0, 0.05, 0.0])


def test_reference_outside_the_soft_limits_is_clamped_and_counted():
    f = ReferenceFollower(lower=(-0.1, -0.1, -0.5), upper=(0.1, 0.1, 0.5))
    f.add(Trajectory.hold((0.2, 0.0, -0.7), start_time=0.0))
    ref = f.sample(0.0)
    np.testing.assert_allclose(ref.pose, [0.1, 0.0, -0.5])
    assert ref.clamped.tolist() == [True, False, True] and f.clamped_count == 1
    with pytest.raises(ValueError, match="lower < upper"):
        ReferenceFollower(lower=(0.1, 0, 0), upper=(0.0, 1, 1))


# -- settings -------------------------------------------------------------------------------------
@pytest.mark.parametrize("changes,match", [
    (dict(strategy="fastest"), "unknown strategy 'fastest': strategy must be one of gpc, idc, "),
    (dict(redundancy="max"), "redundancy must be one of"),
    (dict(period=0.0), r"'period' must be in \[0.0001, 1\], got 0"),
    (dict(torque_limit=-1.0), r"'torque_limit' must be in \(0, 10000\], got -1"),
    (dict(antibacklash_sign=(1, 1, 1)), "'antibacklash_sign' must have 4 entries, got 3"),
    (dict(velocity_source="psychic"), "velocity_source must be one of"),
    (dict(workspace_lower=(0.2, -0.1, -0.5)), "workspace_lower must be below workspace_upper"),
    (dict(redundancy="antibacklash", antibacklash_min=20.0), "exceeds the torque limit"),
    (dict(gains={"idc": {"kq": 1.0}}), "unknown gain gains.idc.kq"),
    (dict(gains={"idc": {"kp": [1.0, 2.0]}}), "'gains.idc.kp' must have 3 entries, got 2"),
    (dict(gains={"pid_joint": {"kp": -5.0}}), r"'gains.pid_joint.kp' must be in \[0, 1e\+06\], got -5"),
])
def test_invalid_settings_are_refused_with_a_reason(changes, match):
    with pytest.raises(SettingsError, match=match):
        ControllerSettings(**changes).validate(MODEL)


def test_registry_lists_every_strategy_and_the_gpc_slot():
    assert {"pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque", "idc", "smc",
            "gpc"} <= set(strategy_names())
    with pytest.raises(ValueError, match="valid: .*idc"):
        make_strategy("nope", MODEL)


# -- step rules -----------------------------------------------------------------------------------
@pytest.fixture
def controller():
    return Controller(MODEL, ControllerSettings(strategy="idc"))


def test_same_stamp_repeats_the_command_without_stepping(controller):
    phi = drive_angles(MODEL.geometry, (0.0, 0.0, 0.0))
    controller.step(0.0, phi)
    a = controller.step(0.002, drive_angles(MODEL.geometry, (0.001, 0.0, 0.0)))
    again = controller.step(0.002, drive_angles(MODEL.geometry, (0.001, 0.0, 0.0)))
    assert again.status == "repeated"
    np.testing.assert_array_equal(a.torques, again.torques)
    assert controller.counters["steps"] == 2


def test_older_stamp_is_stale_and_gets_zero_torque(controller):
    controller.step(0.0, drive_angles(MODEL.geometry, (0.0, 0.0, 0.0)))
    controller.step(0.004, drive_angles(MODEL.geometry, (0.001, 0.0, 0.0)))
    out = controller.step(0.002, drive_angles(MODEL.geometry, (0.001, 0.0, 0.0)))
    assert out.status == "stale" and np.all(out.torques == 0) and "older" in out.message
    assert controller.counters["stale"] == 1


@pytest.mark.parametrize("positions", [[0.0, 1.0, 2.0], [np.inf, 0.0, 0.0, 0.0], "abcd"])
def test_invalid_positions_are_refused(controller, positions):
    out = controller.step(0.0, positions)
    assert out.status == "invalid" and np.all(out.torques == 0)
    assert controller.counters["invalid"] == 1


def test_unsolvable_readings_give_zero_torque_not_an_exception(controller):
    out = controller.step(0.0, [3.0, -2.0, 0.5, 1.0])
    assert out.status == "fk_failed" and np.all(out.torques == 0)


def test_estop_until_reset_then_hold_where_it_is():
    plant = load_plant()
    ctrl = Controller(plant.nominal, ControllerSettings(strategy="idc"))
    ctrl.set_trajectory(circle_trajectory(cruise=0.5))
    sim = PlantSimulator(plant)
    for k in range(300):
        r = sim.read()
        out = ctrl.step(sim.time, r.positions, r.velocities)
        if k == 150:
            ctrl.estop()
        if k > 150:
            assert out.status == "estop" and np.all(out.torques == 0)
        sim.step(out.torques)
    ctrl.reset()
    held = sim.pose
    outs = []
    for _ in range(300):
        r = sim.read()
        out = ctrl.step(sim.time, r.positions, r.velocities)
        outs.append(out.torques)
        sim.step(out.torques)
    assert out.status == "ok"
    assert np.max(np.abs(outs[0])) < 1e-6       # restarts from zero torque
    # holds where it stopped (the running trajectory is dropped): no jump back to the path
    assert np.linalg.norm(sim.pose[:2] - held[:2]) < 0.01


def _input(pose, ref, period=0.002, velocity=(0.0, 0.0, 0.0)):
    j = jacobian(MODEL.geometry, pose)
    phi = drive_angles(MODEL.geometry, pose)
    ref_phi = drive_angles(MODEL.geometry, ref)
    vel = np.asarray(velocity, float)
    return ControlInput(0.0, period, np.asarray(pose, float), vel, phi, j @ vel, j,
                        np.asarray(ref, float), np.zeros(3), np.zeros(3), lambda n, h: None, ref_phi, np.zeros(4),
                        np.zeros(4), np.full(4, 15.0))


@pytest.mark.parametrize("name", ["pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque",
                                  "idc", "smc"])
def test_reset_makes_the_next_command_continue_from_the_last(name):
    strategy = make_strategy(name, MODEL, ControllerSettings(strategy=name).strategy_settings(MODEL, name))
    inp = _input((0.001, -0.002, 0.01), (0.0, 0.0, 0.0))
    last = np.array([1.0, -2.0, 0.5, 3.0])
    strategy.reset(inp, last)
    np.testing.assert_allclose(strategy.step(inp).torques, last, atol=1e-9)
    fresh = make_strategy(name, MODEL, ControllerSettings(strategy=name).strategy_settings(MODEL, name))
    assert np.max(np.abs(fresh.step(inp).torques - last)) > 0.3        # without reset it would differ


@pytest.mark.parametrize("name", ["pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque",
                                  "idc", "smc"])
def test_strategies_respect_the_drive_limit(name):
    strategy = make_strategy(name, MODEL, ControllerSettings(strategy=name, torque_limit=2.0)
                             .strategy_settings(MODEL.with_geometry(MODEL.geometry), name))
    inp = _input((0.03, -0.02, 0.1), (0.0, 0.0, 0.0), velocity=(1.0, -0.5, 2.0))
    result = strategy.step(inp)
    assert np.max(np.abs(result.torques)) <= 2.0 + 1e-12 and result.saturated.any()


def test_infeasible_antibacklash_and_clamped_references_are_reported():
    plant = load_plant()
    settings = ControllerSettings(strategy="idc", redundancy="antibacklash", antibacklash_sign=(1, -1, 1, 1),
                                  workspace_upper=(0.005, 0.12, 0.6))
    ctrl = Controller(plant.nominal, settings)
    ctrl.set_trajectory(Trajectory.hold((0.02, 0.0, 0.0), start_time=0.01))     # beyond x <= 5 mm
    sim = PlantSimulator(plant)
    messages = set()
    for _ in range(100):
        r = sim.read()
        out = ctrl.step(sim.time, r.positions, r.velocities)
        messages.add(out.message)
        sim.step(out.torques)
    assert ctrl.counters["resolution_infeasible"] > 0 and ctrl.counters["clamped"] > 0
    assert any("sign pattern [1, -1, 1, 1]" in m for m in messages)
    assert any("clamped" in m for m in messages)
    assert sim.pose[0] < 0.0055          # it went to the clamped reference, not beyond


def test_settings_and_geometry_requested_together_both_apply_at_the_next_step():
    plant = load_plant()
    ctrl = Controller(plant.nominal, ControllerSettings(strategy="idc"))
    phi = drive_angles(plant.model.geometry, (0.0, 0.0, 0.0))
    ctrl.step(0.0, phi)
    ctrl.configure(ControllerSettings(strategy="smc", velocity_source="differenced",
                                      workspace_upper=(0.1, 0.1, 0.5)))
    ctrl.set_geometry(plant.model.geometry)
    assert ctrl.strategy.name == "idc"                  # nothing changes between steps
    out = ctrl.step(0.002, phi)
    assert out.status == "ok"
    assert ctrl.strategy.name == "smc" and ctrl.strategy.model.geometry is plant.model.geometry
    assert ctrl.estimator.velocity_source == "differenced" and ctrl.follower.upper[0] == 0.1
    np.testing.assert_allclose(out.estimate.pose, 0.0, atol=2e-5)     # FK with the true geometry
