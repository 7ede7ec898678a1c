"""The fault monitor's residuals and decisions (crosshead_controller.fault_monitor).

What real drives report goes in (readings, rates, efforts when given, the commands sent),
never the plant's ground truth. Checked here: the thresholds follow the encoder resolution;
a healthy robot raises no alarm and, with no alarm, the torques are those of a controller
without the monitor; dropouts are declared only when they last; what the redundancy does
not cover (two drives, two silent encoders, a drive of the Delta 3-PRS, encoders that
disagree in a way no single one explains) stops the controller: the working drives brake
the platform (taking energy out only), then zero torque; a drive
that reports the effort it did not deliver is named at once.
"""
import math

import numpy as np
import pytest

from crosshead_bringup.harness import run
from crosshead_controller import controller as core
from crosshead_controller import fault_monitor as fm
from crosshead_controller.controller import BRAKING, FAULT, Controller, ControllerSettings
from crosshead_controller.fault_monitor import Fault, FaultMonitor
from crosshead_model.mechanism import get_mechanism
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario

START = 0.2


def _trajectory(name, model=None):
    return plan_scenario(name, model=model, period=0.002, start_time=START).trajectory


@pytest.fixture(scope="module")
def stadium():
    return _trajectory("stadium")


class Corrupted(Controller):
    """Hands ``Controller.step`` readings with ``corrupt(stamp, positions, rates)`` applied."""

    def __init__(self, *args, corrupt, **kwargs):
        super().__init__(*args, **kwargs)
        self.corrupt = corrupt

    def step(self, stamp, positions, velocities=None, efforts=None):
        phi = np.array(positions, dtype=float)
        rates = None if velocities is None else np.array(velocities, dtype=float)
        self.corrupt(stamp, phi, rates)
        return super().step(stamp, phi, rates, efforts)


# -- thresholds ------------------------------------------------------------------------------------
def test_the_thresholds_follow_the_encoder_resolution_and_the_period():
    model = load_plant().nominal
    res = get_mechanism("crosshead").encoder_resolution(model)
    monitor = FaultMonitor(model, 0.002)
    assert monitor._threshold == pytest.approx(fm.CONSISTENCY_COUNTS * res)
    # quantization, uniform in +-res/2: the variance of a second difference and of a rate check
    assert monitor._var_second == pytest.approx(6 * res * res / 12)
    assert monitor._var_first == pytest.approx(2 * res * res / 12)
    # the observer's pulse response starts with the h^2/2 of one period's acceleration
    assert monitor._pulse[0] == pytest.approx(0.5 * 0.002 ** 2)
    slow = FaultMonitor(model, 0.01)
    assert slow._pulse[0] == pytest.approx(0.5 * 0.01 ** 2)


def test_a_fault_reads_as_a_report_entry():
    f = Fault("torque_loss", 1, 1.006, 1.0, 0.84, "N m", 0.17, source="observer", message="drive_2: ...")
    entry = f.as_dict(("drive_1", "drive_2", "drive_3", "drive_4"))
    assert entry["drive"] == 2 and entry["drive_name"] == "drive_2"          # 1-based, as plant files
    assert entry["time_detected"] == 1.006 and entry["onset"] == 1.0 and math.isnan(entry["value"])
    assert Fault(fm.UNISOLABLE, -1, 1.0, 1.0, 0.0, "rad", 0.0).as_dict()["drive"] == 0


# -- no alarm, no change ---------------------------------------------------------------------------
@pytest.mark.parametrize("strategy", ["idc", "gpc", "pid_joint"])
def test_without_an_alarm_the_torques_are_those_without_the_monitor(stadium, strategy):
    plant = load_plant(seed=2)
    on = run(plant, stadium, ControllerSettings(strategy=strategy), duration=2.0)
    off = run(plant, stadium, ControllerSettings(strategy=strategy, fault_detection=False), duration=2.0)
    assert np.array_equal(on.torques, off.torques)
    assert np.array_equal(on.estimated_pose, off.estimated_pose)


#: Sim time the false-alarm checks run of each scenario [s]: the calibration tour's first
#: pass visits all of its extreme poses (the whole tour, four passes, lasts 51 s).
ALARM_DURATIONS = {"calibration": 13.0}


def _alarms(plant, trajectory, strategy, scenario=""):
    ctrl = Controller(plant.nominal, ControllerSettings(strategy=strategy))
    result = run(plant, trajectory, ControllerSettings(strategy=strategy), controller=ctrl,
                 duration=ALARM_DURATIONS.get(scenario))
    return result, ctrl.faults


@pytest.mark.parametrize("scenario", ["stadium", "stadium_fast", "calibration"])
@pytest.mark.parametrize("strategy", ["idc", "gpc", "pid_joint"])
def test_no_false_alarm_on_healthy_plants(scenario, strategy):
    trajectory = _trajectory(scenario)
    for seed, velocity in ((1, "true"), (3, "differenced")):
        result, faults = _alarms(load_plant(seed=seed, velocity_source=velocity), trajectory, strategy, scenario)
        assert faults == [], (seed, velocity, [f.message for f in faults])
        assert set(result.status) == {"ok"}


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["idc", "gpc", "pid_joint", "pid_joint_projected", "pid_cartesian",
                                      "pd_computed_torque", "smc"])
def test_no_false_alarm_over_seeds_scenarios_and_rates(strategy):
    """The broader check on seeds of its own (1 and 3 are the fast test's) with differenced
    rates; the true rates of the default plant are the sweep's (`crosshead sweep --scenarios
    stadium stadium_fast calibration --seeds 1-20`, the README's figure)."""
    trajectories = {name: _trajectory(name) for name in ("stadium", "stadium_fast", "calibration")}
    for seed in (2, 4, 5):
        plant = load_plant(seed=seed, velocity_source="differenced")
        for name, trajectory in trajectories.items():
            _, faults = _alarms(plant, trajectory, strategy, name)
            assert faults == [], (seed, name, [f.message for f in faults])


# -- dropouts --------------------------------------------------------------------------------------
def _silence(drives, start, end):
    def corrupt(stamp, phi, rates):
        if start - 1e-9 <= stamp < end - 1e-9:
            phi[list(drives)] = np.nan
            if rates is not None:
                rates[list(drives)] = np.nan
    return corrupt


def test_a_dropout_is_a_fault_only_when_it_lasts_and_the_encoder_returns(stadium):
    plant = load_plant()
    short = Corrupted(plant.nominal, ControllerSettings(), corrupt=_silence([2], 1.0, 1.04))
    result = run(plant, stadium, ControllerSettings(), controller=short, duration=1.5)
    assert short.faults == [] and set(result.status) == {"ok"}

    def twice(stamp, phi, rates):
        _silence([2], 1.0, 1.08)(stamp, phi, rates)
        _silence([2], 1.2, 1.3)(stamp, phi, rates)
    long = Corrupted(plant.nominal, ControllerSettings(), corrupt=twice)
    result = run(plant, stadium, ControllerSettings(), controller=long, duration=1.5)
    assert [(f.kind, f.drive) for f in long.faults] == [("encoder_dropout", 2)]      # declared once
    fault = long.faults[0]
    assert fault.time == pytest.approx(1.05) and fault.onset == pytest.approx(1.0)
    assert fault.residual >= fm.DROPOUT_TIME - 1e-9 and fault.unit == "s"
    # no wrong reading came from it: it is used again when it returns
    assert not long.monitor.excluded_encoders.any()
    assert set(result.status) == {"ok"}


def test_two_silent_encoders_stop_the_controller_until_the_faults_are_cleared(stadium):
    plant = load_plant()
    ctrl = Corrupted(plant.nominal, ControllerSettings(), corrupt=_silence([0, 3], 1.0, 1.2))
    result = run(plant, stadium, ControllerSettings(), controller=ctrl, duration=1.3)
    after = result.t >= 1.05 - 1e-9
    assert set(result.status[(result.t >= 1.0 - 1e-9) & ~after]) == {"no_pose"}
    assert set(result.status[after]) == {FAULT}                # also once the readings are back
    assert np.all(result.torques[result.t >= 1.0 - 1e-9] == 0.0)
    assert ctrl.faults[-1].kind == fm.BEYOND and "too few encoders" in ctrl.faults[-1].message
    ctrl.clear_faults()
    assert ctrl.faults == []
    assert ctrl.step(1.302, result.positions[-1]).status == "ok"


# -- beyond the redundancy -------------------------------------------------------------------------
def test_the_delta_has_no_spare_drive():
    delta = get_mechanism("delta_3prs")
    plant = delta.load_plant(None, seed=1, faults=[{"drive": 2, "time": 1.0}])
    settings = ControllerSettings.for_mechanism(delta, strategy="idc")
    ctrl = Controller(plant.nominal, settings)
    result = run(plant, _trajectory("delta_helix", plant.nominal), settings, controller=ctrl, duration=1.2)
    assert [(f.kind, f.drive) for f in ctrl.faults] == [(fm.BEYOND, 1)]
    assert ctrl.faults[0].time - 1.0 <= 0.01 and ctrl.faults[0].unit == "N"
    after = result.t >= ctrl.faults[0].time - 1e-9
    # the two drives left brake (gravity pulls the platform down meanwhile), the lost one is off
    assert set(result.status[after]) <= {BRAKING, FAULT}
    assert np.all(result.torques[after, 1] == 0.0) and np.abs(result.torques[after][:, [0, 2]]).max() > 1.0


def _kinetic_energy(plant, result):
    """0.5 v^T M(x) v of the true platform along a run (velocity by central differences)."""
    mech = get_mechanism("crosshead")
    data = mech.create_data(plant.model)
    velocity = np.gradient(result.pose, result.t, axis=0)
    energy = np.empty(result.t.size)
    for k, (x, v) in enumerate(zip(result.pose, velocity)):
        assert mech.dynamics_into(plant.model, data, x, v)
        energy[k] = 0.5 * v @ data.mass @ v
    return energy


def test_encoders_no_single_one_explains_brake_then_zero_torque(stadium):
    """All drives still work: they bring the platform to rest on the four-encoder pose, within
    the stop's share of the limits, and only then does the torque go to zero."""
    rng = np.random.default_rng(5)

    def two_noisy(stamp, phi, rates):
        if stamp >= 1.0 - 1e-9:
            phi[[0, 2]] += rng.normal(0.0, 1e-3, 2)
    plant = load_plant()
    ctrl = Corrupted(plant.nominal, ControllerSettings(), corrupt=two_noisy)
    result = run(plant, stadium, ControllerSettings(), controller=ctrl, duration=1.5)
    assert [f.kind for f in ctrl.faults] == [fm.UNISOLABLE], [f.message for f in ctrl.faults]
    stop = ctrl.faults[-1].time
    assert stop <= 1.0 + fm.ISOLATION_TIME + 1e-9
    after = result.t >= stop - 1e-9
    braking = after & (result.status == BRAKING)
    zero = int(np.flatnonzero(after & (result.status == FAULT))[0])
    assert braking.sum() >= 5 and np.all(result.status[after][:braking.sum()] == BRAKING)
    assert result.t[zero] - stop < core.BRAKE_TIME
    assert np.all(np.abs(result.torques[braking]) <= core.STOP_TORQUE_SHARE * 15.0 + 1e-12)
    assert np.all(result.torques[zero:] == 0.0)
    speed = np.linalg.norm(np.gradient(result.pose[:, :2], result.t, axis=0), axis=1)
    k_stop = int(np.flatnonzero(after)[0])
    assert speed[k_stop] > 0.2 and speed[zero] < 0.02, (speed[k_stop], speed[zero])


def test_two_lost_drives_brake_with_the_two_left(stadium, monkeypatch):
    """A second drive fault is beyond the redundancy. Two drives left cannot hold a 3-DOF
    path, but damping their own rates takes energy out:
    the platform's kinetic energy falls at every step of the brake, and faster than when the
    torque goes to zero at once."""
    faults = [{"drive": 2, "time": 1.0}, {"drive": 4, "time": 1.3}]

    def energy_after(brake_time):
        monkeypatch.setattr(core, "BRAKE_TIME", brake_time)
        plant = load_plant(faults=faults)
        ctrl = Controller(plant.nominal, ControllerSettings())
        result = run(plant, stadium, ControllerSettings(), controller=ctrl, duration=1.5)
        kinds = [(f.kind, f.drive) for f in ctrl.faults]
        assert kinds[0] == ("torque_loss", 1) and kinds[-1] == (fm.BEYOND, 3), kinds
        return result, _kinetic_energy(plant, result), ctrl.faults[-1].time
    braked, energy, stop = energy_after(core.BRAKE_TIME)
    assert 1.3 < stop <= 1.32
    after = braked.t >= stop - 1e-9
    assert set(braked.status[after]) <= {BRAKING, FAULT} and braked.status[after][0] == BRAKING
    window = (braked.t >= stop + 0.004) & (braked.status == BRAKING)
    assert window.sum() > 50
    assert np.all(braked.torques[window][:, [1, 3]] == 0.0)
    assert np.all(np.diff(energy[window]) < 0.0)
    coasted, energy_coast, _ = energy_after(0.0)
    assert set(coasted.status[coasted.t >= stop - 1e-9]) == {FAULT}
    later = int(np.flatnonzero(braked.t >= stop + 0.1)[0])
    assert energy[later] < 0.9 * energy_coast[later], (energy[later], energy_coast[later])


# -- the drive's own report ------------------------------------------------------------------------
def test_a_drive_reporting_zero_while_commanded_is_named_at_once(stadium):
    """With the reported efforts handed in (the node does), a drive that reports what it
    delivers names itself within two samples; the observer is not needed for it."""
    plant = load_plant(faults=[{"drive": 3, "time": 1.0}], failed_effort="zero")
    mech = get_mechanism("crosshead")
    sim = mech.create_plant_simulator(plant, period=0.002, initial_pose=stadium.positions[0])
    ctrl = Controller(plant.nominal, ControllerSettings())
    ctrl.set_trajectory(stadium)
    for k in range(560):
        r = sim.read()
        out = ctrl.step(k * 0.002, r.positions, r.velocities, r.reported_efforts)
        sim.step(out.torques)
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive, fault.source) == ("torque_loss", 2, "effort")
    # the efforts of step k report the command of step k - 1: two such samples, 4 ms
    assert fault.time == pytest.approx(1.004)
