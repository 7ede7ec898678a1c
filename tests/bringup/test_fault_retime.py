"""A drive torque fault on stadium_fast, whose speed the three drives left cannot carry: the
rest of the trajectory is re-timed (what the planner node does, in process) and the platform
keeps to its path, in the workspace, within the drives' limits."""
from __future__ import annotations

import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_bringup.metrics import metrics
from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario

FAST = plan_scenario("stadium_fast", period=0.002).trajectory


def _run(strategy, drive, time, retime):
    plant = load_plant(faults=[{"drive": drive + 1, "time": time}])
    ctrl = Controller(plant.nominal, ControllerSettings(strategy=strategy))
    result = run(plant, FAST, ControllerSettings(strategy=strategy), controller=ctrl, retime_on_fault=retime)
    return result, ctrl, result.retimed


# (strategy, drive, fault time, allowed e_xy max above the floor [mm]; measured 0.12, 0.10, 0.68)
CASES = [("idc", 1, 1.0, 0.4), ("idc", 3, 1.4, 0.4), ("gpc", 1, 1.0, 1.0)]


@pytest.mark.parametrize("strategy,drive,time,allowed", CASES)
def test_the_rest_is_retimed_within_50_ms_and_tracked(strategy, drive, time, allowed):
    result, ctrl, retimed = _run(strategy, drive, time, True)
    assert result.error is None and set(result.status) == {"ok"}
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive) == ("torque_loss", drive)
    (res,) = retimed
    assert 0.0 < res.switch_time - fault.time <= 0.050
    assert 0.3 < res.time_scale < 0.95 and not res.stopped
    # the run goes on to the re-timed end, and the platform gets there
    assert result.t[-1] >= res.trajectory.end_time
    np.testing.assert_allclose(result.pose[-1, :2], FAST.positions[-1, :2], atol=1e-3)
    tracking = metrics(result)["tracking"]
    assert tracking["e_xy_max_mm"] - tracking["kinematic_floor_mm"] <= allowed
    # past the transition the three drives stay within their limits
    after = result.t >= res.switch_time + res.transition + 0.05
    assert not result.saturated[after].any()

    baseline, _, none = _run(strategy, drive, time, False)
    assert not none
    assert metrics(baseline)["tracking"]["e_xy_max_mm"] > 2.0 * tracking["e_xy_max_mm"]


def test_an_encoder_fault_retimes_nothing():
    plant = load_plant(faults=[{"kind": "encoder_jump", "drive": 2, "time": 1.0, "value": 1e-3}])
    ctrl = Controller(plant.nominal, ControllerSettings(strategy="idc"))
    result = run(plant, FAST, ControllerSettings(strategy="idc"), controller=ctrl)
    assert [f.kind for f in ctrl.faults] == ["encoder_jump"]
    assert result.t[-1] < FAST.end_time + 0.25          # the planned length: no re-timed rest
