"""A drive fault's kind: the fraction of its commands a drive lost, told at its declaration.

The drive test weighs a few onsets before its window; a partial loss whose evidence came
while the drive's command was large and that is declared when the command is small and old
(stadium, drive 1 or 3 at 2.0 s: the command falls from 1.3 N m to near zero just after the
fault) was fitted at an onset that left the first deficits out, and the fraction made up for
them (1.3 of the command: a torque loss). At the declaration the onset and the fraction now
come from every onset the kept commands allow.

Late answers (free-run: the drives hold the last command that arrived) are no fault: the
reported efforts are then an earlier command, which the monitor takes as the one applied.
"""
import dataclasses

import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_controller import fault_monitor as fm
from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario


@pytest.fixture(scope="module")
def stadium():
    return plan_scenario("stadium", period=0.002, start_time=0.2).trajectory


@pytest.mark.parametrize("strategy", ["idc", "gpc"])
@pytest.mark.parametrize("drive", [0, 2])
def test_a_partial_loss_declared_late_is_still_a_partial_loss(stadium, drive, strategy):
    plant = load_plant(faults=[{"kind": "torque_gain", "drive": drive + 1, "time": 2.0, "value": 0.5}])
    ctrl = Controller(plant.nominal, ControllerSettings(strategy=strategy))
    run(plant, stadium, ControllerSettings(strategy=strategy), controller=ctrl, duration=2.3)
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive) == ("torque_gain", drive)
    assert 0.35 <= fault.value <= 0.65                     # the delivered fraction (0.5)
    assert 2.0 - 0.004 <= fault.onset <= 2.0 + 0.004        # the onset found again


def test_the_onset_fit_finds_the_onset_and_the_fraction_of_a_synthetic_deficit():
    """Innovations made by the observer's own pulse response from a known deficit."""
    monitor = fm.FaultMonitor(load_plant().nominal, 0.002)
    n, m = 4, 3
    rng = np.random.default_rng(3)
    jac = rng.normal(size=(n, m))
    mass = np.diag([2.0, 2.0, 0.1])
    cmds = np.zeros((fm.COMMAND_HISTORY, n))
    cmds[:, 1] = np.linspace(1.5, 0.1, fm.COMMAND_HISTORY)
    onset, lost = 27, 0.5                                   # commands since the onset, the fraction lost
    rows, size = cmds.shape[0], fm.GLR_WINDOW
    accel = np.linalg.solve(mass, -jac[1])                  # per N m lost
    innov = np.zeros((size, m))
    for a in range(size):
        last = rows - size + a
        e = sum(monitor._pulse[last - b] * cmds[b, 1] for b in range(rows - onset, last + 1))
        innov[a] = lost * e * accel
    out = np.empty(3)
    fm._onset_fit(monitor._pulse, cmds, rows, innov, size, jac, mass, 1e6, 0, 1, out)
    assert int(out[1]) == onset
    assert out[2] == pytest.approx(lost, rel=1e-9)


class LateAnswers(Controller):
    """At a share of the steps the answer comes late: the drives hold what they held."""

    def __init__(self, *args, share, seed, **kwargs):
        super().__init__(*args, **kwargs)
        self.rng = np.random.default_rng(seed)
        self.share = share
        self.held = None
        self.late = 0

    def step(self, stamp, positions, velocities=None, efforts=None):
        out = super().step(stamp, positions, velocities, efforts)
        held, self.held = self.held, out.torques.copy()
        if held is not None and self.rng.random() < self.share:
            self.late += 1
            self.held = held
            return dataclasses.replace(out, torques=held)
        return out


@pytest.mark.parametrize("strategy", ["idc", "pid_joint"])
def test_late_answers_are_no_fault_and_a_loss_still_is_one(strategy):
    # measured without taking the efforts as applied: 5 % late answers on stadium_fast gave
    # a false torque_gain (from the effort test) in 4 of 9 runs, 20 % in all of them
    trajectory = plan_scenario("stadium_fast", period=0.002, start_time=0.2).trajectory
    settings = ControllerSettings(strategy=strategy)
    plant = load_plant(seed=2)
    ctrl = LateAnswers(plant.nominal, settings, share=0.2, seed=2)
    run(plant, trajectory, settings, controller=ctrl)
    assert ctrl.late > 100 and ctrl.monitor.late_answers > 0
    assert ctrl.faults == [], [f.message for f in ctrl.faults]
    plant = load_plant(faults=[{"drive": 2, "time": 1.0}])
    ctrl = LateAnswers(plant.nominal, settings, share=0.2, seed=2)
    run(plant, plan_scenario("stadium", period=0.002, start_time=0.2).trajectory, settings, controller=ctrl,
        duration=1.3)
    assert [(f.kind, f.drive) for f in ctrl.faults] == [("torque_loss", 1)]
    assert ctrl.faults[0].time <= 1.012
