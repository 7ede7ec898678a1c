"""Faults detected, isolated and accommodated in closed loop (the harness: plant + Controller).

A drive that loses its torque (plant fault ``torque_loss`` at 1.0 s on the stadium) is named
within 10 ms of the first step after the fault at which its command is at least 0.3 N m, and
the remaining three drives carry the platform to within 0.2 mm of the kinematic floor, with
idc and gpc, drive rates true and differenced. Each encoder fault (freeze, jump, noise,
dropout: the readings handed to ``Controller.step`` are corrupted as a faulty encoder would
corrupt them) on each encoder is named and the pose comes from the others, to within
0.02 mm of the floor of the encoders in use. The strategies' accommodation (the redundancy
resolution on the remaining drives, GPC with the failed drive's columns fixed at zero) and
the node's report (one /diagnostics status per drive, error processing beyond the
redundancy) are checked too.
"""
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.parameter import Parameter

from crosshead_bringup.harness import run
from crosshead_bringup.metrics import metrics
from crosshead_controller.controller import FAULT, Controller, ControllerSettings
from crosshead_controller.controller_node import ControllerNode
from crosshead_controller.estimator import StateEstimator
from crosshead_controller.strategies import remaining_drives_torques
from crosshead_model.mechanism import get_mechanism
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario
from ros_helpers import joint_state_msg, next_domain_id, ros_context

FAULT_TIME = 1.0
CLOCK_TORQUE = 0.3          # the delay counts from the first step the failed drive is asked this
RES = 2.0 * np.pi / 2 ** 18


@pytest.fixture(scope="module")
def stadium():
    return plan_scenario("stadium", period=0.002, start_time=0.2).trajectory


def _clock(result, drive, since=FAULT_TIME):
    """The first stamp at or after ``since`` whose command of ``drive`` is at least 0.3 N m."""
    k = np.flatnonzero((result.t >= since - 1e-9) & (np.abs(result.torques[:, drive]) >= CLOCK_TORQUE))
    return float(result.t[k[0]]) if k.size else np.inf


# -- drives ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("velocity", ["true", "differenced"])
@pytest.mark.parametrize("strategy", ["idc", "gpc"])
@pytest.mark.parametrize("drive", range(4))
def test_a_torque_loss_is_isolated_within_10_ms_and_the_others_carry_the_platform(stadium, drive, strategy,
                                                                                  velocity):
    plant = load_plant(velocity_source=velocity, faults=[{"drive": drive + 1, "time": FAULT_TIME}])
    ctrl = Controller(plant.nominal, ControllerSettings(strategy=strategy))
    result = run(plant, stadium, ControllerSettings(strategy=strategy), controller=ctrl)
    assert result.error is None and set(result.status) == {"ok"}
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive, fault.source) == ("torque_loss", drive, "observer")
    assert FAULT_TIME - 0.004 <= fault.onset <= FAULT_TIME + 1e-9
    assert fault.time - _clock(result, drive) <= 0.010 + 1e-9
    assert abs(fault.residual) >= fault.threshold
    # commanded zero from the declaring step on (measured: e_xy max - floor <= 0.09 mm; without
    # the monitor +2.2 .. +5.2 mm)
    assert np.all(result.torques[result.t >= fault.time - 1e-9, drive] == 0.0)
    tracking = metrics(result)["tracking"]
    assert tracking["e_xy_max_mm"] <= tracking["kinematic_floor_mm"] + 0.2


def test_a_partial_loss_is_told_from_a_whole_one(stadium):
    plant = load_plant(faults=[{"kind": "torque_gain", "drive": 2, "time": FAULT_TIME, "value": 0.5}])
    ctrl = Controller(plant.nominal, ControllerSettings())
    result = run(plant, stadium, ControllerSettings(), controller=ctrl, duration=1.5)
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive) == ("torque_gain", 1)
    assert 0.3 <= fault.value <= 0.7                      # the delivered fraction (0.5)
    assert fault.time - _clock(result, 1) <= 0.03


@pytest.mark.parametrize("strategy", ["pid_joint", "pid_joint_projected", "pid_cartesian", "pd_computed_torque",
                                      "smc"])
def test_every_strategy_goes_on_without_the_failed_drive(stadium, strategy):
    plant = load_plant(faults=[{"drive": 2, "time": FAULT_TIME}])
    ctrl = Controller(plant.nominal, ControllerSettings(strategy=strategy))
    result = run(plant, stadium, ControllerSettings(strategy=strategy), controller=ctrl)
    assert result.error is None
    assert [(f.kind, f.drive) for f in ctrl.faults] == [("torque_loss", 1)]
    assert ctrl.faults[0].time - _clock(result, 1) <= 0.010 + 1e-9
    assert np.all(result.torques[result.t >= ctrl.faults[0].time - 1e-9, 1] == 0.0)
    healthy = metrics(run(load_plant(), stadium, ControllerSettings(strategy=strategy)))["tracking"]
    faulty = metrics(result)["tracking"]
    # the centralized laws and the projected PID track as they do healthy (measured within
    # 0.001 mm); the naive drive PIDs have no resolution to redistribute with (+5.5 mm)
    margin = 6.0 if strategy == "pid_joint" else 0.05
    assert faulty["e_xy_max_mm"] <= healthy["e_xy_max_mm"] + margin


def test_the_remaining_drives_make_the_platform_force():
    mech = get_mechanism("crosshead")
    model = load_plant().nominal
    jac = mech.jacobian(model, np.array([0.03, -0.02, 0.2]))
    force = np.array([2.0, -1.0, 0.3])
    friction = np.array([0.05, -0.05, 0.02, 0.05])
    for drive in range(4):
        failed = np.arange(4) == drive
        u = remaining_drives_torques(jac, force, friction, failed)
        assert u[drive] == 0.0
        # the failed drive delivers nothing and its friction still acts
        np.testing.assert_allclose(jac.T @ (u - friction), force, atol=1e-12)


@pytest.mark.parametrize("gains", [{}, {"qp_active_set": 1.0}, {"increment_limit": 2.0}])
def test_gpc_fixes_the_failed_drives_efforts_at_zero_over_the_horizon(stadium, gains):
    plant = load_plant(faults=[{"drive": 1, "time": FAULT_TIME}])
    settings = ControllerSettings(strategy="gpc", redundancy="antibacklash").with_gains("gpc", **gains)
    ctrl = Controller(plant.nominal, settings)
    result = run(plant, stadium, settings, controller=ctrl, duration=1.6)
    assert result.error is None and [(f.kind, f.drive) for f in ctrl.faults] == [("torque_loss", 0)]
    gpc = ctrl.strategy
    assert gpc.plan is not None and np.all(gpc.plan[:, 0] == 0.0)
    assert gpc.resolution == "identity"            # three drives for three DOF: no null space
    assert np.all(result.torques[result.t >= ctrl.faults[0].time - 1e-9, 0] == 0.0)
    after = result.t >= 1.1
    err = np.linalg.norm(result.pose[after, :2] - result.planned[after, :2], axis=1)
    assert err.max() < 1e-3


def test_gpc_feedforward_after_a_fault_comes_from_the_drives_left():
    # the feedforward of the minimum-norm share of four drives leaves the three a force short:
    # measured e_xy max - floor +0.023 mm that way (drive 1, to 2.0 s), +0.006 mm now
    trajectory = plan_scenario("stadium", period=0.002, start_time=0.2).trajectory
    plant = load_plant(faults=[{"drive": 1, "time": FAULT_TIME}])
    result = run(plant, trajectory, ControllerSettings(strategy="gpc"), duration=2.0)
    assert [(f.kind, f.drive) for f in result.faults] == [("torque_loss", 0)]
    tracking = metrics(result)["tracking"]
    assert tracking["e_xy_max_mm"] - tracking["kinematic_floor_mm"] < 0.015


class Messages(Controller):
    """Keeps every step's message."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.messages = []

    def step(self, stamp, positions, velocities=None, efforts=None):
        out = super().step(stamp, positions, velocities, efforts)
        self.messages.append(out.message)
        return out


@pytest.mark.parametrize("redundancy", ["antibacklash", "preload"])
def test_antibacklash_and_preload_are_dropped_with_a_message(stadium, redundancy):
    plant = load_plant(faults=[{"drive": 3, "time": FAULT_TIME}])
    settings = ControllerSettings(strategy="idc", redundancy=redundancy, preload=1.0)
    ctrl = Messages(plant.nominal, settings)
    run(plant, stadium, settings, controller=ctrl, duration=1.2)
    said = [m for m in ctrl.messages if "drive fault on drive_3" in m]
    assert len(said) == 1 and f"{redundancy} dropped: with drive_3 failed the null space is gone" in said[0]
    assert ctrl.strategy.failed_drives.tolist() == [False, False, True, False]


# -- encoders --------------------------------------------------------------------------------------
class FaultyEncoder(Controller):
    """Hands ``Controller.step`` what a faulty encoder ``drive`` reports from ``time`` on:
    ``freeze`` (the last reading again, rate 0), ``jump`` (``value`` added), ``noise``
    (Gaussian of std ``value``, quantized), ``dropout`` (NaN position and rate)."""

    def __init__(self, *args, kind, drive, time=FAULT_TIME, value=0.0, **kwargs):
        super().__init__(*args, **kwargs)
        self.kind, self.drive, self.time, self.value = kind, drive, time, value
        self.rng = np.random.default_rng(drive)
        self.frozen = None
        self.previous = None

    def step(self, stamp, positions, velocities=None, efforts=None):
        phi = np.array(positions, dtype=float)
        rates = None if velocities is None else np.array(velocities, dtype=float)
        i = self.drive
        if stamp >= self.time - 1e-9:
            if self.kind == "freeze":
                self.frozen = self.previous[i] if self.frozen is None else self.frozen
                phi[i] = self.frozen
                if rates is not None:
                    rates[i] = 0.0
            elif self.kind == "jump":
                phi[i] += self.value
            elif self.kind == "noise":
                phi[i] = np.round((phi[i] + self.rng.normal(0.0, self.value)) / RES) * RES
            else:
                phi[i] = np.nan
                if rates is not None:
                    rates[i] = np.nan
        self.previous = phi.copy()
        return super().step(stamp, phi, rates, efforts)


def _floor_in_use(result, nominal, drive, since):
    """The kinematic floor of the encoders the controller should use: all before ``since``,
    the others after [mm] (no controller using the nominal model does better)."""
    est = StateEstimator(nominal)
    worst = 0.0
    for k in range(result.steps):
        phi = result.positions[k].copy()
        if result.t[k] >= since - 1e-9:
            phi[drive] = np.nan
        worst = max(worst, float(np.linalg.norm(est.update(result.t[k], phi).pose[:2] - result.pose[k, :2])))
    return worst * 1e3


ENCODER_FAULTS = [("freeze", 0.0), ("jump", 1e-3), ("noise", 5e-4), ("dropout", 0.0)]


@pytest.mark.parametrize("drive", range(4))
@pytest.mark.parametrize(("kind", "value"), ENCODER_FAULTS)
def test_an_encoder_fault_is_isolated_and_the_others_give_the_pose(stadium, kind, value, drive):
    plant = load_plant()
    ctrl = FaultyEncoder(plant.nominal, ControllerSettings(), kind=kind, drive=drive, value=value)
    result = run(plant, stadium, ControllerSettings(), controller=ctrl)
    assert result.error is None and set(result.status) == {"ok"}
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive) == (f"encoder_{kind}", drive)
    # a dropout is declared when it has lasted 50 ms; the others at once (measured 0 .. 4 ms)
    assert fault.time - FAULT_TIME <= (0.05 if kind == "dropout" else 0.006) + 1e-9
    if kind == "jump":
        assert fault.value == pytest.approx(value, abs=3 * RES)
    if kind != "dropout":
        assert ctrl.monitor.excluded_encoders.tolist() == [d == drive for d in range(4)]
    floor = _floor_in_use(result, plant.nominal, drive, FAULT_TIME)
    assert metrics(result)["tracking"]["e_xy_max_mm"] <= floor + 0.02


@pytest.mark.parametrize(("kind", "value"), [("encoder_freeze", None), ("encoder_jump", 1e-3),
                                             ("encoder_noise", 5e-4)])
def test_the_plants_own_encoder_faults_are_isolated_alike(stadium, kind, value):
    entry = {"kind": kind, "drive": 2, "time": FAULT_TIME} | ({} if value is None else {"value": value})
    plant = load_plant(faults=[entry])
    ctrl = Controller(plant.nominal, ControllerSettings())
    result = run(plant, stadium, ControllerSettings(), controller=ctrl, duration=1.5)
    assert [(f.kind, f.drive) for f in ctrl.faults] == [(kind, 1)]
    assert ctrl.faults[0].time - FAULT_TIME <= 0.006 + 1e-9
    assert set(result.status) == {"ok"}


# -- the node ---------------------------------------------------------------------------------------
@pytest.fixture
def ctx():
    with ros_context(next_domain_id()) as context:
        yield context


def test_the_node_reports_each_drive_and_stops_beyond_the_redundancy(ctx, stadium):
    node = ControllerNode(context=ctx, parameter_overrides=[Parameter("diagnostics_period", value=10.0)])
    try:
        node.controller.set_trajectory(stadium)
        plant = load_plant(faults=[{"drive": 2, "time": FAULT_TIME}, {"drive": 4, "time": 1.3}])
        sim = get_mechanism("crosshead").create_plant_simulator(plant, period=0.002,
                                                                initial_pose=stadium.positions[0])
        sent = []
        for k in range(950):
            reading = sim.read()
            node._on_joint_state(joint_state_msg(k * 0.002, reading))
            torques = np.array(node._command.effort)
            sent.append(torques)
            sim.step(torques)
            if k * 0.002 == pytest.approx(1.2):
                statuses = node.drive_statuses()
                assert [s.name for s in statuses] == [f"controller_node: drive_{i}" for i in range(1, 5)]
                assert [s.level for s in statuses] == [DiagnosticStatus.OK, DiagnosticStatus.ERROR,
                                                       DiagnosticStatus.OK, DiagnosticStatus.OK]
                values = {kv.key: kv.value for kv in statuses[1].values}
                assert values["kind"] == "torque_loss" and values["drive"] == "commanded zero"
                assert 1.0 < float(values["time_detected"]) <= 1.02
                assert node.diagnostics_status().level == DiagnosticStatus.WARN
                assert node.lifecycle_state == "active"
        # the second drive fault is beyond the redundancy: the two left brake, then zero
        # torque and error processing
        assert node.controller.faults[-1].kind == "beyond_redundancy"
        assert node.lifecycle_state == "unconfigured"
        stop = node.controller.faults[-1].time
        sent = np.array(sent)[int(round(stop / 0.002)):]
        braked = int(np.flatnonzero(np.all(sent == 0.0, axis=1))[0])
        assert 10 < braked <= 251 and np.all(sent[braked:] == 0.0) and np.all(sent[:, [1, 3]] == 0.0)
        assert node.diagnostics_status().level == DiagnosticStatus.ERROR
        assert node.last_status in (FAULT, "unconfigured")
        # configuring again is the restart: the faults are cleared
        node.trigger_configure()
        assert node.controller.faults == [] and not node.controller.monitor.failed_drives.any()
    finally:
        node.destroy_node()
