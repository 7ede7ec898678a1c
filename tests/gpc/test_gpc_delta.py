"""GPC on the linear Delta 3-PRS (three prismatic drives, task x, y, z, no redundancy), which
predicts through the mechanism interface, and that path on the Crosshead against its
compiled kernels.

- physics: the prediction model's one-step and five-step predictions against the Delta plant
  simulator (RK4 of the equations of motion), both with the plant's true robot; G against
  the simulator's sensitivity to the efforts;
- closed loop: the controller with gpc tracks the planner's delta_helix on the default
  Delta plant down to the floor its geometric errors set (the nominal model puts the pose a
  fifth of a millimetre off), within the 50 N force limit; on the perfect plant within a few
  hundredths of a millimetre;
- without redundancy the resolution is identity and redundancy=antibacklash changes nothing;
  the QP keeps a tighter force limit and increment limits;
- the mechanism-interface prediction on the Crosshead gives the compiled kernels' G, f and
  closed-loop torques.
"""
import numpy as np
import pytest

from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.gpc import GpcStrategy
from crosshead_controller.gpc_model import MechanismDynamics, MechanismPredictionModel, PredictionModel
from crosshead_controller.settings import make_strategy
from crosshead_controller.strategy import ControlInput
from crosshead_model.crosshead_mechanism import CROSSHEAD
from crosshead_model.delta_3prs import DELTA_3PRS, perfect_plant
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_model.trajectory import Trajectory
from crosshead_planner.scenarios import plan_scenario

PERIOD = 0.002
FORCE_LIMIT = 50.0
PLANT = DELTA_3PRS.load_plant()
TRUE = PLANT.model
NOMINAL = PLANT.nominal
Q0 = np.array([0.02, -0.015, 0.11])
#: every slider moves at more than 0.1 m/s here, far outside the 0.01 m/s smoothing width of
#: the Coulomb term (inside it the friction is strongly curved and no linearisation holds
#: over a step)
QD0 = np.array([0.1, 0.05, 0.2])


def _hold_forces(model, pose):
    return DELTA_3PRS.inverse_dynamics(model, pose, np.zeros(3), np.zeros(3))


def _simulate(efforts, period=PERIOD):
    """True poses (K, 3) and velocities (K, 3) after each of K held efforts (K, 3) from (Q0, QD0)."""
    sim = DELTA_3PRS.create_plant_simulator(PLANT, period=period, initial_pose=Q0, initial_velocity=QD0)
    poses, vels = [], []
    for u in efforts:
        sim.step(u)
        poses.append(sim.pose)
        vels.append(sim.velocity)
    return np.array(poses), np.array(vels)


# -- physics: the prediction against the plant simulator ------------------------------------
def test_the_sliders_move_outside_the_friction_smoothing_width():
    assert np.all(np.abs(DELTA_3PRS.jacobian(TRUE, Q0) @ QD0) > 0.1)


def _one_step(mode, h):
    u0 = _hold_forces(TRUE, Q0) + np.array([3.0, -2.0, 1.5])
    pm = MechanismPredictionModel(DELTA_3PRS, TRUE, 1, h, mode)
    assert pm.update(Q0, QD0, u0) == 0
    x = pm.b_d @ u0 + pm.d_d          # the predicted state deviation after one step
    poses, vels = _simulate([u0], h)
    return np.abs(pm.G @ u0 + pm.f - poses[0]).max(), np.abs(QD0 + x[3:] - vels[0]).max(), poses[0]


def test_one_step_prediction_matches_the_plant_simulator():
    pose_err, vel_err, pose = _one_step("linearised", PERIOD)
    # the platform moves ~0.5 mm and changes speed by ~5 mm/s in the step; measured errors
    # 4e-11 m and 8e-8 m/s (the linearisation's second-order remainder)
    assert np.linalg.norm(pose - Q0) > 4e-4
    assert pose_err < 1e-9
    assert vel_err < 1e-6
    # a first-order model about the state leaves a pose error of order h^4: 16x per doubling
    ratio = _one_step("linearised", 2 * PERIOD)[0] / pose_err
    assert 8.0 < ratio < 32.0


def test_friction_held_or_left_out_costs_what_it_should():
    linearised = _one_step("linearised", PERIOD)[0]
    frozen = _one_step("frozen", PERIOD)[0]
    none = _one_step("none", PERIOD)[0]
    # measured: 4e-11, 1e-8 (the viscous term's change over the step), 5e-6 m (no friction)
    assert frozen < 1e-7
    assert none > 1e-6
    assert linearised < frozen < none


def test_five_step_prediction_and_G_match_the_plant_simulator():
    n = 5
    rng = np.random.default_rng(1)
    efforts = _hold_forces(TRUE, Q0) + rng.normal(size=(n, 3)) * 3.0
    pm = MechanismPredictionModel(DELTA_3PRS, TRUE, n, PERIOD, "linearised")
    assert pm.update(Q0, QD0, efforts[0]) == 0
    assert pm.G.shape == (3 * n, 3 * n) and pm.f.shape == (3 * n,)
    predicted = (pm.G @ efforts.reshape(-1) + pm.f).reshape(n, 3)
    poses, _ = _simulate(efforts)
    assert np.abs(predicted - poses).max() < 3e-7           # measured 7e-8 m after 10 ms
    # G is the sensitivity of the simulated poses to each effort (central differences)
    du = 0.5
    columns = []
    for j in range(3 * n):
        push = np.zeros(3 * n)
        push[j] = du
        up, _ = _simulate((efforts.reshape(-1) + push).reshape(n, 3))
        down, _ = _simulate((efforts.reshape(-1) - push).reshape(n, 3))
        columns.append((up - down).reshape(-1) / (2 * du))
    sensitivity = np.column_stack(columns)
    assert np.abs(sensitivity - pm.G).max() < 1e-2 * np.abs(pm.G).max()   # measured 1.3e-3
    # a force never acts before it is applied: the block upper triangle is zero
    assert np.all(np.abs(sensitivity[:3, 3:]) < 1e-12) and np.all(pm.G[:3, 3:] == 0.0)


def test_the_feedforward_is_the_mechanisms_inverse_dynamics():
    rng = np.random.default_rng(2)
    for mech in (DELTA_3PRS, CROSSHEAD):
        model = mech.default_robot()
        poses = mech.home_pose(model) + rng.normal(size=(8, 3)) * 0.02
        vels = rng.normal(size=(8, 3)) * 0.2
        accs = rng.normal(size=(8, 3)) * 2.0
        ours = MechanismDynamics(mech, model).inverse_dynamics(poses, vels, accs)
        np.testing.assert_allclose(ours, mech.inverse_dynamics_batch(model, poses, vels, accs), rtol=1e-10,
                                   atol=1e-10)


# -- the closed loop on the Delta plant -----------------------------------------------------------
_RUNS = {}


def closed_loop(plant=PLANT, *, steps=None, gains=None, **fields):
    """Controller (gpc on the nominal robot) and the Delta plant in lockstep along the planned
    delta_helix; returns (true poses, planned reference, efforts, controller, trajectory)."""
    key = (id(plant), steps, tuple(sorted((gains or {}).items())), tuple(sorted(fields.items())))
    if key in _RUNS:
        return _RUNS[key]
    traj = plan_scenario("delta_helix", period=PERIOD).trajectory
    settings = ControllerSettings.for_mechanism(DELTA_3PRS, strategy="gpc", period=PERIOD, **fields)
    ctrl = Controller(plant.nominal, settings.with_gains("gpc", **(gains or {})))
    ctrl.set_trajectory(traj)
    sim = DELTA_3PRS.create_plant_simulator(plant, period=PERIOD, initial_pose=traj.positions[0])
    steps = int(round((traj.end_time + 0.2) / PERIOD)) if steps is None else steps
    t = np.arange(steps) * PERIOD
    poses, efforts = np.empty((steps, 3)), np.empty((steps, 3))
    for k in range(steps):
        readings = sim.read()
        out = ctrl.step(t[k], readings.positions, readings.velocities)
        assert out.status == "ok", out.message
        poses[k], efforts[k] = sim.pose, out.torques
        sim.step(out.torques)
    reference = traj.sample_many(np.clip(t, traj.start_time, traj.end_time))[0]
    _RUNS[key] = (poses, reference, efforts, ctrl, traj)
    return _RUNS[key]


def _kinematic_floor(plant, reference):
    """Largest distance between a reference pose and where the plant is when the nominal model
    says it is there: what a controller that knows only the nominal robot cannot beat."""
    gap = []
    for q in reference[::10]:
        readings = DELTA_3PRS.inverse_kinematics(plant.nominal, q)
        gap.append(np.linalg.norm(DELTA_3PRS.forward_kinematics(plant.model, readings, q).pose - q))
    return max(gap)


def test_the_helix_is_tracked_to_the_kinematic_floor_within_the_force_limit():
    poses, reference, efforts, ctrl, traj = closed_loop()
    assert traj.end_time > 3.0                              # the whole helix, two turns
    error = np.linalg.norm(poses - reference, axis=1)
    floor = _kinematic_floor(PLANT, reference)
    # measured: e_max 0.212 mm against a floor of 0.210 mm, peak force 12.4 N
    assert 0.1e-3 < floor < 0.3e-3
    assert error.max() < floor + 0.05e-3
    assert error.max() < 0.3e-3
    assert np.all(np.abs(efforts) <= FORCE_LIMIT)
    assert np.abs(efforts).max() < 0.5 * FORCE_LIMIT
    diag = ctrl.strategy_diagnostics()
    assert diag["gpc.resolution"] == "identity" and diag["gpc.resolution_fallbacks"] == 0
    assert diag["gpc.model_invalid"] == diag["gpc.bad_input"] == diag["gpc.clipped_steps"] == 0
    assert diag["gpc.solver"] == "qr"


def test_the_perfect_plant_is_tracked_within_hundredths_of_a_millimetre():
    poses, reference, *_ = closed_loop(perfect_plant(NOMINAL))
    error = np.linalg.norm(poses - reference, axis=1)
    assert error.max() < 0.03e-3                            # measured 0.013 mm
    assert np.sqrt(np.mean(error ** 2)) < 0.01e-3           # measured 0.004 mm


def test_antibacklash_has_no_null_space_to_act_in():
    base = closed_loop(steps=400)
    asked = closed_loop(steps=400, redundancy="antibacklash")
    np.testing.assert_array_equal(asked[2], base[2])
    assert asked[3].strategy_diagnostics()["gpc.resolution"] == "identity"


@pytest.mark.parametrize("active_set", [False, True])
def test_a_tighter_force_limit_holds_through_the_qp(active_set):
    # the helix needs 12.4 N at its peak; 11 N still holds the weight (8.2 N per slider)
    poses, reference, efforts, ctrl, _ = closed_loop(steps=1200, torque_limit=11.0,
                                                     gains={"qp_active_set": float(active_set)})
    assert np.all(np.abs(efforts) <= 11.0 + 1e-9)
    diag = ctrl.strategy_diagnostics()
    assert diag["gpc.qp_solves"] > 0 and diag["gpc.qp_failures"] == 0 and diag["gpc.fallbacks"] == 0
    assert np.linalg.norm(poses - reference, axis=1).max() < 0.02     # measured 6.9 mm


def test_increment_limits_hold_per_prediction_step():
    poses, reference, efforts, ctrl, _ = closed_loop(steps=1200, gains={"increment_limit": 1.0})
    # the applied first move may change by at most the limit per control step too
    assert np.abs(np.diff(efforts, axis=0)).max() <= 1.0 + 1e-6
    # every drive's plan changes by at most the limit from one prediction step to the next
    plan = ctrl.strategy.plan
    assert plan.shape == (10, 3)
    assert np.abs(np.diff(plan, axis=0)).max() <= 1.0 + 1e-6
    diag = ctrl.strategy_diagnostics()
    assert diag["gpc.qp_solves"] > 0 and diag["gpc.qp_failures"] == 0
    # the limit slows the take-up of the weight at the start: measured 0.99 mm
    assert np.linalg.norm(poses - reference, axis=1).max() < 2e-3


def test_a_pose_of_the_wrong_size_holds_the_last_command():
    strategy = make_strategy("gpc", NOMINAL, {"bumpless_time": 0.0})
    assert strategy.num_drives == 3 and strategy.resolution == "identity"
    pose = DELTA_3PRS.home_pose(NOMINAL)
    jac = DELTA_3PRS.jacobian(NOMINAL, pose)
    traj = Trajectory.hold(pose, knot_period=PERIOD)
    good = ControlInput(time=0.0, period=PERIOD, pose=pose, velocity=np.zeros(3),
                        drive_angles=DELTA_3PRS.inverse_kinematics(NOMINAL, pose), drive_rates=np.zeros(3),
                        jacobian=jac, ref_pose=pose, ref_velocity=np.zeros(3), ref_acceleration=np.zeros(3),
                        preview=lambda n, h: traj.preview(0.0, n, h),
                        ref_drive_angles=DELTA_3PRS.inverse_kinematics(NOMINAL, pose), ref_drive_rates=np.zeros(3))
    held = strategy.step(good)
    # at rest on the reference the plan holds the weight: the hold forces
    np.testing.assert_allclose(held.torques, _hold_forces(NOMINAL, pose), atol=1e-3)
    bad = strategy.step(ControlInput(**{**good.__dict__, "pose": np.zeros(4)}))
    assert bad.counts["bad_input"] == 1
    np.testing.assert_array_equal(bad.torques, held.torques)


def test_the_compiled_kernels_are_the_crossheads_only():
    settings = ControllerSettings.for_mechanism(DELTA_3PRS, strategy="gpc").strategy_settings(NOMINAL)
    assert not GpcStrategy(NOMINAL, settings).compiled
    with pytest.raises(ValueError, match="Crosshead"):
        GpcStrategy(NOMINAL, settings, compiled=True)


# -- the interface path on the Crosshead against the compiled kernels -------------------------------
def test_the_interface_prediction_is_the_compiled_one_on_the_crosshead():
    model = CROSSHEAD.default_robot()
    q0, qd0, u0 = np.array([0.03, -0.02, 0.15]), np.array([0.2, -0.1, 0.5]), np.array([1.0, -0.5, 0.3, 0.8])
    for mode in ("frozen", "linearised", "none"):
        compiled = PredictionModel(model.packed, 6, 0.01, mode)
        generic = MechanismPredictionModel(CROSSHEAD, model, 6, 0.01, mode)
        assert compiled.update(q0, qd0, u0) == 0 and generic.update(q0, qd0, u0) == 0
        for name in ("a_c", "b_c", "drift"):
            ref = getattr(compiled, name)
            np.testing.assert_allclose(getattr(generic, name), ref, rtol=1e-7, atol=1e-7 * np.abs(ref).max())
        np.testing.assert_allclose(generic.G, compiled.G, rtol=1e-8, atol=1e-10 * np.abs(compiled.G).max())
        np.testing.assert_allclose(generic.f, compiled.f, rtol=0, atol=1e-12)


@pytest.mark.parametrize("redundancy, gains", [("min_norm", {}), ("antibacklash", {"always_solve_qp": True})])
def test_the_interface_path_gives_the_compiled_torques_in_closed_loop(redundancy, gains):
    plant = load_plant()
    traj = plan_scenario("stadium", model=plant.nominal, period=PERIOD).trajectory
    runs = []
    for compiled in (True, False):
        settings = ControllerSettings(strategy="gpc", redundancy=redundancy).with_gains("gpc", **gains)
        ctrl = Controller(plant.nominal, settings)
        ctrl.strategy = GpcStrategy(plant.nominal, settings.strategy_settings(plant.nominal), compiled=compiled)
        ctrl.set_trajectory(traj)
        sim = PlantSimulator(plant, period=PERIOD, initial_pose=traj.positions[0], initial_velocity=np.zeros(3))
        torques = np.empty((300, 4))
        for k in range(300):
            readings = sim.read()
            torques[k] = ctrl.step(traj.start_time - 0.1 + k * PERIOD, readings.positions,
                                   readings.velocities).torques
            sim.step(torques[k])
        runs.append(torques)
        assert ctrl.strategy_diagnostics()["gpc.resolution"] == redundancy
    assert np.abs(runs[0]).max() > 0.5                          # the platform is moving
    assert np.abs(runs[1] - runs[0]).max() < 1e-8               # measured 2e-11 N m
