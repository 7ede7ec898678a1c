"""What a strategy's step returns (``StrategyResult``) and what the controller keeps of it.

Checked against facts computed here: the internal-torque figure is n . u with n the null
space of J^T (scipy); SMC's sliding variable comes from its definition; the PD's
inconsistency is the least-squares residual of its drive-space command; saturation is
reported as it was handled (clipped per drive, scaled, or moved along the null space with
the platform force kept); an infeasible antibacklash pattern is a fallback with its reason;
the controller passes each result on, and its tallies are the sums of the results.
"""
import numpy as np
import pytest
import scipy.linalg
from controller_helpers import circle_trajectory

from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.settings import make_strategy
from crosshead_controller.strategy import ControlInput, StrategyResult
from crosshead_model.geometry import load_robot
from crosshead_model.kinematics import drive_angles, jacobian
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_model.redundancy_resolution import RESOLUTION_METHODS
from crosshead_model.trajectory import Trajectory

MODEL = load_robot()
CLASSICAL = ["pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque", "idc", "smc"]
SIGN = np.array([1.0, -1.0, 1.0, -1.0])


def _input(pose, ref, *, velocity=(0.0, 0.0, 0.0), encoder_error=(0.0, 0.0, 0.0, 0.0), limit=15.0):
    """A state at ``pose`` (encoders off by ``encoder_error``) and a reference held at ``ref``."""
    j = jacobian(MODEL.geometry, pose)
    vel = np.asarray(velocity, float)
    phi = drive_angles(MODEL.geometry, pose) + np.asarray(encoder_error, float)
    return ControlInput(0.0, 0.002, np.asarray(pose, float), vel, phi, j @ vel, j, np.asarray(ref, float),
                        np.zeros(3), np.zeros(3), lambda n, h: (np.tile(ref, (n, 1)), np.zeros((n, 3)),
                                                                 np.zeros((n, 3))),
                        drive_angles(MODEL.geometry, ref), np.zeros(4), np.zeros(4), np.full(4, limit))


def _step(name, inp, **settings):
    strategy = make_strategy(name, MODEL, {"bumpless_time": 0.0, **settings})
    return strategy.step(inp)


def _null(jac):
    n = scipy.linalg.null_space(jac.T)[:, 0]
    return n if n @ SIGN > 0 else -n


@pytest.mark.parametrize("name", CLASSICAL + ["gpc"])
def test_every_strategy_returns_a_typed_result(name):
    result = _step(name, _input((0.01, -0.005, 0.05), (0.0, 0.0, 0.0), velocity=(0.05, 0.0, 0.1)))
    assert isinstance(result, StrategyResult)
    assert result.torques.shape == (4,) and np.all(np.isfinite(result.torques))
    assert result.saturated.shape == (4,) and result.saturated.dtype == bool
    assert result.resolution in RESOLUTION_METHODS + ("none",)
    assert all(isinstance(v, int) and v >= 0 for v in result.counts.values())
    assert all(isinstance(v, (int, float, str)) for v in result.figures.values())
    with pytest.raises(AttributeError):
        result.torques = np.zeros(4)               # frozen


@pytest.mark.parametrize("name", CLASSICAL)
def test_the_internal_torque_figure_is_the_null_space_content(name):
    # an encoder 5 mrad off makes the drive set-points inconsistent: the drive PIDs fight
    inp = _input((0.0005, 0.0002, 0.002), (0.0, 0.0, 0.0), encoder_error=(0.005, 0.0, 0.0, 0.0))
    result = _step(name, inp)
    assert not result.saturated.any()
    internal = _null(inp.jacobian) @ result.torques
    assert result.figures["internal_torque_Nm"] == pytest.approx(internal, abs=1e-9)
    if name == "pid_joint":
        assert abs(internal) > 0.1
    else:                                           # the others make only platform force
        assert abs(internal) < 1e-9


def test_a_decentralized_law_clips_each_drive_and_its_integrators_track_the_applied_torque():
    result = _step("pid_joint", _input((0.03, -0.02, 0.1), (0.0, 0.0, 0.0), velocity=(1.0, -0.5, 2.0), limit=2.0),
                   torque_limit=2.0)
    assert result.counts == {"antiwindup_steps": 1, "clipped_steps": 1}
    assert result.resolution == "none" and not result.fell_back
    np.testing.assert_array_equal(result.saturated, np.abs(result.torques) == 2.0)
    assert result.saturated.any()


def test_the_projected_law_scales_and_keeps_the_torques_free_of_internal_torque():
    inp = _input((0.03, -0.02, 0.1), (0.0, 0.0, 0.0), velocity=(1.0, -0.5, 2.0), limit=2.0)
    result = _step("pid_joint_projected", inp, torque_limit=2.0)
    assert result.counts["scaled_steps"] == 1 and result.resolution == "min_norm"
    assert np.max(np.abs(result.torques)) == pytest.approx(2.0)
    assert abs(_null(inp.jacobian) @ result.torques) < 1e-9


@pytest.mark.parametrize("name", ["pid_cartesian", "idc", "smc"])
def test_a_centralized_law_first_keeps_the_force_with_the_null_space(name):
    # the resolution keeps its own torques within the limit; the bumpless offset can still
    # carry a command beyond it (a last command with 10 N m of internal torque, 5 N m on each
    # drive, limit 4 N m):
    # the saturation step moves it along the null space and keeps its platform force
    inp = _input((0.0002, 0.0, 0.0), (0.0, 0.0, 0.0), limit=4.0)
    strategy = make_strategy(name, MODEL, {"torque_limit": 4.0, "bumpless_time": 0.05})
    last = 10.0 * _null(inp.jacobian) + np.array([0.1, 0.2, -0.1, 0.0])
    strategy.reset(inp, last)
    held = strategy.step(inp)
    assert held.counts["shifted_steps"] == 1 and held.counts["scaled_steps"] == 0
    assert held.resolution == "min_peak" and held.fell_back and not held.saturated.any()
    assert np.max(np.abs(held.torques)) <= 4.0 + 1e-12
    np.testing.assert_allclose(inp.jacobian.T @ held.torques, inp.jacobian.T @ last, atol=1e-9)
    assert abs(_null(inp.jacobian) @ held.torques) < 8.0
    again = strategy.step(inp)                      # the offset decays: the resolution decides again
    for _ in range(100):
        again = strategy.step(inp)
    assert again.resolution == "min_norm" and not again.fell_back and again.counts["shifted_steps"] == 0


def test_an_infeasible_antibacklash_pattern_is_a_fallback_with_its_reason():
    # at home n = (1, -1, 1, -1)/2; the pattern (1, -1, 1, 1) cannot hold for a push along -y
    settings = dict(redundancy="antibacklash", antibacklash_sign=[1.0, -1.0, 1.0, 1.0], antibacklash_min=0.5)
    result = _step("idc", _input((0.0, 0.003, 0.0), (0.0, 0.0, 0.0)), **settings)
    assert result.resolution == "antibacklash" and result.fell_back
    assert "sign pattern [1, -1, 1, 1]" in result.message
    feasible = _step("idc", _input((0.0, 0.003, 0.0), (0.0, 0.0, 0.0)), redundancy="antibacklash",
                     antibacklash_min=0.5)
    assert not feasible.fell_back and feasible.message == "" and np.all(SIGN * feasible.torques >= 0.5 - 1e-9)


def test_smc_reports_its_sliding_variable():
    boundary = np.array([0.022, 0.022, 0.22])
    for pose, velocity, outside in [((0.0001, 0.0, 0.0), (0.0, 0.0, 0.0), False),
                                    ((0.002, 0.0, 0.0), (0.01, 0.0, 0.0), True)]:
        result = _step("smc", _input(pose, (0.0, 0.0, 0.0), velocity=velocity))
        s = np.asarray(velocity) + 40.0 * np.asarray(pose)          # e_dot + lambda e
        assert result.figures["sliding_norm"] == pytest.approx(np.linalg.norm(s / boundary), rel=1e-9)
        assert result.counts["reaching_steps"] == int(outside)


def test_the_pd_reports_the_inconsistent_part_of_its_drive_command():
    # at rest with a reference at rest v = -kp e; no platform acceleration makes its component
    # along the left null space of J, kp |n . e|
    inp = _input((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), encoder_error=(0.002, 0.0, 0.0, 0.0))
    result = _step("pd_computed_torque", inp)
    e = inp.drive_angles - inp.ref_drive_angles
    assert result.figures["inconsistency_rad_s2"] == pytest.approx(3600.0 * abs(_null(inp.jacobian) @ e), rel=1e-9)
    # an error the platform can make (to first order) is consistent
    consistent = _step("pd_computed_torque", _input((0.0001, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert consistent.figures["inconsistency_rad_s2"] < 1e-3 * result.figures["inconsistency_rad_s2"]


def test_idc_reports_its_integrator_only_when_it_has_one():
    inp = _input((0.01, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert "antiwindup_steps" not in _step("idc", inp).counts
    with_ki = _step("idc", inp, ki=[100.0, 100.0, 100.0])
    assert with_ki.counts["antiwindup_steps"] == 0 and with_ki.figures["integrator_xy_m_s2"] == pytest.approx(
        0.002 * 100.0 * 0.01)                       # one step of z_dot = ki e


# -- the controller -------------------------------------------------------------------------------
def _closed_loop(ctrl, steps, sim):
    outs = []
    for _ in range(steps):
        r = sim.read()
        outs.append(ctrl.step(sim.time, r.positions, r.velocities))
        sim.step(outs[-1].torques)
    return outs


def test_the_controller_passes_each_result_on_and_sums_them():
    plant = load_plant()
    settings = ControllerSettings(strategy="idc", redundancy="antibacklash", antibacklash_sign=(1, -1, 1, 1))
    ctrl = Controller(plant.nominal, settings)
    ctrl.set_trajectory(Trajectory.hold((0.0, 0.01, 0.0), start_time=0.01))
    sim = PlantSimulator(plant)
    outs = _closed_loop(ctrl, 60, sim)
    results = [o.strategy_result for o in outs]
    assert all(o.status == "ok" and r is not None for o, r in zip(outs, results))
    for o, r in zip(outs, results):
        np.testing.assert_array_equal(o.torques, np.clip(r.torques, -15.0, 15.0))
        np.testing.assert_array_equal(o.saturated, r.saturated)
        assert (r.message in o.message) if r.message else True
    diag = ctrl.strategy_diagnostics()
    assert diag["idc.steps"] == 60
    assert diag["idc.resolution_fallbacks"] == sum(r.fell_back for r in results) > 0
    assert ctrl.counters["resolution_infeasible"] == sum(bool(r.message) for r in results)
    assert diag["idc.shifted_steps"] == sum(r.counts["shifted_steps"] for r in results)
    assert diag["idc.internal_torque_Nm"] == results[-1].figures["internal_torque_Nm"]
    assert diag["idc.resolution"] == results[-1].resolution
    assert all(isinstance(k, str) and isinstance(v, (int, float, str)) for k, v in diag.items())


def test_a_switch_keeps_the_totals_of_the_strategy_before_it():
    plant = load_plant()
    ctrl = Controller(plant.nominal, ControllerSettings(strategy="smc"))
    ctrl.set_trajectory(circle_trajectory(cruise=0.3))
    sim = PlantSimulator(plant)
    _closed_loop(ctrl, 30, sim)
    before = {k: v for k, v in ctrl.strategy_diagnostics().items() if k.startswith("smc.")}
    ctrl.configure(ControllerSettings(strategy="gpc"))
    outs = _closed_loop(ctrl, 20, sim)
    diag = ctrl.strategy_diagnostics()
    assert {k: v for k, v in diag.items() if k.startswith("smc.")} == before and before["smc.steps"] == 30
    assert diag["gpc.steps"] == 20
    assert diag["gpc.qp_skipped"] + diag["gpc.qp_solves"] == 20
    assert diag["gpc.solver"] == outs[-1].strategy_result.figures["solver"] == "qr"
    ctrl.estop()
    stopped = _closed_loop(ctrl, 3, sim)
    assert all(o.status == "estop" and o.strategy_result is None for o in stopped)
    assert ctrl.strategy_diagnostics()["gpc.steps"] == 20           # the law did not run
