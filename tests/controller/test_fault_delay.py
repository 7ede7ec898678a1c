"""A torque loss is named within 10 ms wherever on the stadium it happens.

The delay counts from the first step at or after the fault time at which the failed drive's
command is at least 0.3 N m (a drive asked for little loses little). Over fault times 1.0 ..
3.0 s every 0.25 s, drives 1-4, idc and GPC, true and differenced rates (measured: 2 .. 10 ms),
the drive named is the failed one, as a torque loss, and never before the fault. A fault whose
drive is not asked for 0.3 N m within the run may be named or not. The fast test runs a
subset: a time where a small command follows a large change of the others' commands.
"""
import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario

CLOCK_TORQUE = 0.3
AFTER = 0.12            # the run goes on this long after the fault [s]
TIMES = [1.0 + 0.25 * k for k in range(9)]


@pytest.fixture(scope="module")
def stadium():
    return plan_scenario("stadium", period=0.002, start_time=0.2).trajectory


def _check(stadium, strategy, velocity, drive, time):
    plant = load_plant(velocity_source=velocity, faults=[{"drive": drive, "time": time}])
    settings = ControllerSettings(strategy=strategy)
    ctrl = Controller(plant.nominal, settings)
    result = run(plant, stadium, settings, controller=ctrl, duration=time + AFTER)
    asked = np.flatnonzero((result.t >= time - 1e-9) & (np.abs(result.torques[:, drive - 1]) >= CLOCK_TORQUE))
    faults = ctrl.faults
    if faults:
        assert (faults[0].kind, faults[0].drive) == ("torque_loss", drive - 1)
        assert faults[0].time >= time - 1e-9
    if asked.size:
        assert faults, "not named"
        assert faults[0].time - result.t[asked[0]] <= 0.010 + 1e-9


@pytest.mark.parametrize("velocity", ["true", "differenced"])
@pytest.mark.parametrize("strategy", ["idc", "gpc"])
@pytest.mark.parametrize("time", [2.0])
def test_a_torque_loss_after_a_step_of_the_commands_is_named_within_10_ms(stadium, strategy, velocity, time):
    for drive in (1, 2, 3, 4):
        _check(stadium, strategy, velocity, drive, time)


@pytest.mark.slow
@pytest.mark.parametrize("velocity", ["true", "differenced"])
@pytest.mark.parametrize("strategy", ["idc", "gpc"])
@pytest.mark.parametrize("drive", [1, 2, 3, 4])
def test_a_torque_loss_is_named_within_10_ms_at_any_time(stadium, strategy, velocity, drive):
    for time in TIMES:
        _check(stadium, strategy, velocity, drive, time)
