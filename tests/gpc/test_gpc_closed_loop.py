"""GPC in the closed loop on the simulated plant (crosshead_bringup.harness, the planner's
scenarios): it tracks the stadium down to the kinematic floor with smooth torques, keeps the
limits on stadium_fast, and lambda = 0 runs without NaN or blow-up.

The reference figures (the measured tables) are in docs/gpc.md; the bounds here are loose
enough for any machine and tight enough that a broken law fails them (a GPC without its
drift term, with the wrong sign or with a mis-assembled G leaves the workspace or misses by
millimetres).
"""
import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_bringup.metrics import metrics
from crosshead_controller.controller import ControllerSettings
from crosshead_model.geometry import load_robot
from crosshead_model.plant import load_plant, perfect_plant
from crosshead_planner.planner import PlannerSettings, plan_path
from crosshead_planner.scenarios import get_scenario

MODEL = load_robot()
_PLANS = {}


def planned(name, period=0.002):
    if (name, period) not in _PLANS:
        sc = get_scenario(name)
        settings = PlannerSettings(period=period, knot_period=period, torque_fraction=sc.torque_fraction)
        _PLANS[(name, period)] = plan_path(sc.path(), sc.limits, MODEL, settings=settings, hold=sc.hold).trajectory
    return _PLANS[(name, period)]


def _run(plant, scenario, period=0.002, **gains):
    cs = ControllerSettings(strategy="gpc", period=period).with_gains("gpc", **gains)
    res = run(plant, planned(scenario, period), cs)
    return res, metrics(res)


def test_stadium_is_tracked_to_the_kinematic_floor_with_smooth_torques():
    res, m = _run(load_plant(), "stadium")
    assert res.error is None
    tr, tq = m["tracking"], m["torque"]
    # the model's geometric error sets a floor (~0.4 mm) no controller using it can beat
    assert tr["e_xy_max_mm"] < tr["kinematic_floor_mm"] + 0.1
    assert tr["e_psi_max_mrad"] < 4.0
    assert tq["peak_Nm"] < 3.0                     # nowhere near the limit on this scenario
    assert tq["tv_per_s"] < 60.0                   # smooth: about the IDC's figure
    assert tq["internal_rms_Nm"] < 0.05            # no fighting: the optimum is minimum-norm


def test_perfect_plant_is_tracked_within_a_tenth_of_a_millimetre():
    # without model error what is left is the law's own lag at the curvature steps of the
    # path (the penalty and the 10 ms prediction step of the defaults)
    res, m = _run(perfect_plant(), "stadium")
    assert res.error is None
    assert m["tracking"]["e_xy_max_mm"] < 0.1
    assert m["tracking"]["e_xy_rms_mm"] < 0.03
    assert m["tracking"]["e_psi_max_mrad"] < 0.1


def test_stadium_fast_keeps_the_limits():
    res, m = _run(load_plant(), "stadium_fast", prediction_multiple=1.0, penalty=1e-6)
    assert res.error is None
    assert np.all(np.abs(res.torques) <= MODEL.drives.torque_limit + 1e-9)
    assert m["tracking"]["e_xy_max_mm"] < 1.0


@pytest.mark.parametrize("multiple", [1.0, 5.0])
def test_zero_penalty_runs_without_nan_or_blow_up(multiple):
    res, m = _run(load_plant(), "stadium", penalty=0.0, prediction_multiple=multiple)
    assert res.error is None
    assert np.all(np.isfinite(res.torques))
    assert np.all(np.abs(res.torques) <= MODEL.drives.torque_limit + 1e-9)
    assert m["tracking"]["e_xy_max_mm"] < 2.0
