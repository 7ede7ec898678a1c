"""Closed-loop evidence (issue 4): controller and plant in one process through the harness.

The plant is the default plant file (0.3 mm geometric errors, 1 mrad encoder offsets,
quantized encoders); the controller knows only the nominal robot. References are the
planner's stadium / stadium_fast scenarios (DESIGN §9), or a smooth circle through home while
the planner has no scenarios. Runs are shared per module to keep the suite fast.
"""
import numpy as np
import pytest
from controller_helpers import circle_trajectory, planned_scenario

from crosshead_bringup.harness import run
from crosshead_bringup.metrics import fk_poses, internal_torques, metrics, tracking_errors
from crosshead_controller.controller import ControllerSettings
from crosshead_model.dynamics import inverse_dynamics_batch
from crosshead_model.plant import load_plant, perfect_plant
from crosshead_model.trajectory import Trajectory

STRATEGIES = ["pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque", "idc", "smc"]
MODEL_BASED = ["pd_computed_torque", "idc", "smc"]
LIMIT = 15.0


@pytest.fixture(scope="module")
def plant():
    return load_plant()


@pytest.fixture(scope="module")
def stadium():
    traj = planned_scenario("stadium")
    return traj if traj is not None else circle_trajectory()


@pytest.fixture(scope="module")
def stadium_fast():
    traj = planned_scenario("stadium_fast")
    return traj if traj is not None else circle_trajectory(rate=22.0)


@pytest.fixture(scope="module")
def stadium_runs(plant, stadium):
    return {name: run(plant, stadium, ControllerSettings(strategy=name)) for name in STRATEGIES}


# -- fighting (paper 001 Figs. 5 and 8) ---------------------------------------------------------
@pytest.fixture(scope="module")
def standstill(plant):
    fight = run(plant, None, ControllerSettings(strategy="pid_joint"), duration=16.0)
    projected = run(plant, None, ControllerSettings(strategy="pid_joint_projected"), duration=6.0)
    return fight, projected


def _internal(result):
    return internal_torques(result.nominal, fk_poses(result.nominal, result.positions), result.torques)


def test_pid_joint_winds_the_internal_torque_up_to_saturation(standstill):
    fight, _ = standstill
    assert fight.error is None
    internal = _internal(fight)
    per_second = internal[::500]
    # it climbs steadily, second after second, while the platform stays put
    assert np.all(np.diff(per_second[:12]) > 0.5)
    assert per_second[1] < 3.0
    # and ends with the drives at the limit, pushing against each other: pure null-space
    # torque (|u| = 2 x 15 N m along n = (1, -1, 1, -1) / 2) that moves nothing
    assert np.all(fight.saturated[-100:].any(axis=1))
    assert np.all(np.abs(fight.torques[-1]) > 0.99 * LIMIT)
    assert internal[-1] > 0.99 * 2 * LIMIT
    assert np.max(np.abs(fight.pose[-1, :2])) < 2e-4


def test_pid_joint_projected_keeps_the_internal_torque_near_zero(standstill):
    _, projected = standstill
    internal = _internal(projected)
    assert np.max(internal) < 0.05
    assert not projected.saturated.any()
    assert np.max(np.abs(projected.pose[-1, :2])) < 1e-4


def test_the_fighting_comes_from_the_model_mismatch():
    """With a plant equal to the model the same drive PIDs barely build internal torque."""
    result = run(perfect_plant(), None, ControllerSettings(strategy="pid_joint"), duration=3.0)
    assert np.max(_internal(result)) < 0.05


# -- tracking -----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", STRATEGIES)
def test_every_strategy_tracks_the_stadium(stadium_runs, name):
    result = stadium_runs[name]
    m = metrics(result)
    assert result.error is None
    assert m["tracking"]["e_xy_max_mm"] < 2.0
    assert m["tracking"]["e_psi_max_mrad"] < 10.0
    assert m["torque"]["saturated_fraction"] == 0.0      # the stadium does not need the limit
    assert m["torque"]["peak_Nm"] < 6.0


@pytest.mark.parametrize("name", MODEL_BASED)
def test_model_based_strategies_stay_within_0p2_mm_of_the_kinematic_floor(stadium_runs, name):
    t = metrics(stadium_runs[name])["tracking"]
    assert t["kinematic_floor_mm"] > 0.1                 # the plant's errors do show
    assert t["e_xy_max_mm"] < t["kinematic_floor_mm"] + 0.2
    assert t["e_psi_max_mrad"] < t["kinematic_floor_psi_mrad"] + 0.5


def test_centralized_strategies_make_no_internal_torque(stadium_runs):
    for name in ["pid_joint_projected", "pid_cartesian", "pd_computed_torque", "idc", "smc"]:
        assert metrics(stadium_runs[name])["torque"]["internal_rms_Nm"] < 0.02, name
    assert metrics(stadium_runs["pid_joint"])["torque"]["internal_rms_Nm"] > 0.5


@pytest.mark.parametrize("name", STRATEGIES)
def test_strategies_work_at_the_papers_10_ms(plant, name):
    traj = circle_trajectory(cruise=0.8, knot_period=0.01)
    result = run(plant, traj, ControllerSettings(strategy=name), period=0.01)
    m = metrics(result)
    assert result.error is None
    bound = 2.0 if name.startswith("pid") else m["tracking"]["kinematic_floor_mm"] + 0.2
    assert m["tracking"]["e_xy_max_mm"] < bound


# -- saturation and anti-windup -----------------------------------------------------------------
@pytest.fixture(scope="module")
def fast_limit(plant, stadium_fast):
    """85% of the plan's nominal peak torque (at most the drive limit): the limit binds."""
    t = np.arange(stadium_fast.start_time, stadium_fast.end_time, 0.002)
    q, qd, qdd = stadium_fast.sample_many(t)
    return min(LIMIT, 0.85 * float(np.nanmax(np.abs(inverse_dynamics_batch(plant.nominal, q, qd, qdd)))))


@pytest.fixture(scope="module")
def fast_runs(plant, stadium_fast, fast_limit):
    return {name: run(plant, stadium_fast, ControllerSettings(strategy=name, torque_limit=fast_limit),
                      duration=stadium_fast.end_time + 0.4) for name in STRATEGIES}


@pytest.mark.parametrize("name", STRATEGIES)
def test_stadium_fast_saturates_without_windup_or_instability(fast_runs, fast_limit, name):
    result = fast_runs[name]
    assert result.error is None
    assert result.saturated.any(axis=1).sum() >= 3           # the limit did bind
    assert np.max(np.abs(result.torques)) <= fast_limit + 1e-9
    e_xy, _ = tracking_errors(result)
    floor = metrics(result)["tracking"]["kinematic_floor_mm"] * 1e-3
    assert np.max(e_xy) < 0.02                       # bounded during the saturated stretches
    tail = result.t > result.t[-1] - 0.2
    assert np.max(e_xy[tail]) < floor + 0.1e-3       # back at the floor once the motion ends
    # no drift in the last 0.2 s: the torque settles (no limit cycle, no leftover windup)
    assert np.ptp(result.torques[tail], axis=0).max() < 0.5


@pytest.mark.parametrize("name", ["pid_joint", "pid_joint_projected", "pid_cartesian", "idc"])
def test_anti_windup_prevents_the_overshoot_after_a_long_saturation(plant, name):
    """A 20 mm set-point step with the limit at 2 N m saturates for a long stretch. With
    back-calculation (tt default) the platform arrives without overshoot; with tt = 10 s
    (practically no anti-windup) the integrators wind up and it overshoots by far."""
    step = Trajectory.hold((0.02, 0.0, 0.0), start_time=0.1)
    base = ControllerSettings(strategy=name, torque_limit=2.0)
    if name == "idc":
        base = base.with_gains("idc", ki=[2e4, 2e4, 2e4])
    good = run(plant, step, base, duration=1.2, initial_pose=(0.0, 0.0, 0.0))
    bad = run(plant, step, base.with_gains(name, tt=10.0), duration=1.2, initial_pose=(0.0, 0.0, 0.0))
    assert good.saturated.any()
    assert good.pose[:, 0].max() - 0.02 < 0.5e-3
    assert bad.pose[:, 0].max() - 0.02 > 5e-3


# -- antibacklash -------------------------------------------------------------------------------
def test_antibacklash_keeps_its_sign_pattern_through_the_stadium(plant, stadium):
    sign = np.array([1.0, -1.0, 1.0, -1.0])     # the stadium lies in this pattern's region
    ab = run(plant, stadium, ControllerSettings(strategy="idc", redundancy="antibacklash", antibacklash_min=0.5))
    mn = run(plant, stadium, ControllerSettings(strategy="idc", redundancy="min_norm"))
    assert np.min(sign * ab.torques) >= 0.5 - 1e-6
    assert np.min(sign * mn.torques) < 0.0             # without it the signs do change
    m_ab, m_mn = metrics(ab), metrics(mn)
    assert m_ab["tracking"]["e_xy_max_mm"] < m_mn["tracking"]["e_xy_max_mm"] + 0.05


def test_min_peak_lowers_the_peak_and_preload_adds_internal_torque(plant, stadium):
    mn = run(plant, stadium, ControllerSettings(strategy="idc"), duration=2.0)
    mp = run(plant, stadium, ControllerSettings(strategy="idc", redundancy="min_peak"), duration=2.0)
    pl = run(plant, stadium, ControllerSettings(strategy="idc", redundancy="preload", preload=2.0), duration=2.0)
    assert np.max(np.abs(mp.torques)) < 0.95 * np.max(np.abs(mn.torques))
    internal = _internal(pl)
    np.testing.assert_allclose(internal[10:], 2.0, atol=0.02)
    assert metrics(pl)["tracking"]["e_xy_max_mm"] < metrics(mn)["tracking"]["e_xy_max_mm"] + 0.05


# -- switching and geometry swap ----------------------------------------------------------------
def _max_jump(result, t0, steps=5):
    k = int(np.searchsorted(result.t, t0 - 1e-9))
    return float(np.max(np.abs(np.diff(result.torques[k - 1:k + steps], axis=0))))


@pytest.mark.parametrize("bumpless_time,bumpless", [(0.05, True), (0.0, False)])
def test_strategy_switch_is_bumpless(plant, bumpless_time, bumpless):
    """pid_joint builds internal torque at standstill, then idc takes over at t = 3 s. Bumpless,
    the command continues and the internal torque fades; with bumpless_time = 0 it jumps."""
    base = ControllerSettings(strategy="pid_joint", bumpless_time=bumpless_time)
    switch = 3.0
    result = run(plant, None, base, duration=3.4,
                 events=[(switch, lambda c: c.configure(base.replace(strategy="idc")))])
    before = float(np.max(np.abs(np.diff(result.torques[(result.t > 2.5) & (result.t < switch)], axis=0))))
    jump = _max_jump(result, switch)
    assert _internal(result)[int(round(switch / 0.002)) - 1] > 4.0
    if bumpless:
        assert jump < max(4 * before, 0.3)
        assert _internal(result)[-1] < 0.5          # the internal torque has faded
    else:
        assert jump > 3.0


def test_gain_change_is_bumpless(plant, stadium):
    base = ControllerSettings(strategy="pid_cartesian")
    new = base.with_gains("pid_cartesian", kp=[2.4e4, 2.4e4, 200.0], ki=[2e5, 2e5, 1600.0])
    result = run(plant, stadium, base, duration=2.0, events=[(1.0, lambda c: c.configure(new))])
    k = int(round(1.0 / 0.002))
    before = float(np.max(np.abs(np.diff(result.torques[k - 50:k], axis=0))))
    assert _max_jump(result, 1.0) < 2 * before + 0.05
    assert result.settings.strategy == "pid_cartesian"


@pytest.mark.parametrize("name", ["idc", "pid_joint_projected"])
def test_geometry_swap_without_torque_jump(plant, stadium, name):
    """Mid-stadium the controller gets the plant's true geometry (what a perfect calibration
    would set). The torques continue smoothly, and the tracking error then drops far below the
    nominal model's kinematic floor, so the new model is in use."""
    swap = 1.0
    true_geometry = plant.model.geometry
    result = run(plant, stadium, ControllerSettings(strategy=name), duration=2.5,
                 events=[(swap, lambda c: c.set_geometry(true_geometry))])
    k = int(round(swap / 0.002))
    before = float(np.max(np.abs(np.diff(result.torques[k - 50:k], axis=0))))
    assert _max_jump(result, swap) < 1.5 * before + 0.02
    assert np.allclose(result.estimated_pose[-1], result.pose[-1], atol=2e-5)   # FK with the true model
    if name == "idc":     # the PID's own lag hides the floor; idc's error is the floor
        e_xy, _ = tracking_errors(result)
        floor = metrics(result, end=swap)["tracking"]["kinematic_floor_mm"] * 1e-3
        settled = result.t > swap + 0.4
        assert np.max(e_xy[settled]) < min(0.1e-3, 0.5 * floor)
    if name != "idc":
        return
    # idc has no integrator to absorb the change: without the transfer offset the swap jumps
    rough = run(plant, stadium, ControllerSettings(strategy=name, bumpless_time=0.0), duration=swap + 0.05,
                events=[(swap, lambda c: c.set_geometry(true_geometry))])
    assert _max_jump(rough, swap) > 2 * _max_jump(result, swap)


@pytest.mark.parametrize("name", ["idc", "pid_joint_projected"])
def test_a_drive_without_tachometer_is_tracked_with_differenced_velocity(name):
    """The drives difference their quantized readings (noisy rates). Estimating the velocity
    from filtered FK differences instead keeps the tracking and smooths the torques."""
    from crosshead_model.plant import generate_plant
    plant = generate_plant(seed=1, velocity_source="differenced")
    traj = circle_trajectory(cruise=0.5)
    raw = metrics(run(plant, traj, ControllerSettings(strategy=name, velocity_source="rates")))
    filtered = metrics(run(plant, traj, ControllerSettings(strategy=name, velocity_source="differenced")))
    assert filtered["tracking"]["e_xy_max_mm"] < 1.5
    assert filtered["torque"]["tv_per_s"] < 0.7 * raw["torque"]["tv_per_s"]
