"""A plant file's faults through the drive node's backends (no ROS): the simulated backend
reports what faulty drives report (the command of a drive that lost its torque, NaN for an
encoder that dropped out), on either mechanism; the emulated CiA 402 drives carry the same
faults over the bus, and a drive whose encoder drops out goes into fault and says why."""
import itertools

import numpy as np
import pytest
import yaml

from crosshead_model.mechanism import get_mechanism
from crosshead_sim.backend import BackendError, BackendSettings, SimulatedBackend
from crosshead_sim.cia402 import State
from crosshead_sim.cia402_backend import Cia402Backend
from crosshead_sim.cia402_emulation import ENCODER_LOST

TS = 0.002
_channels = itertools.count()


def _plant_file(tmp_path, faults, name="plant.yaml", **keys):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"seed": 1, "faults": faults, **keys}))
    return str(path)


def _simulated(plant_file="", **settings):
    backend = SimulatedBackend()
    backend.configure(BackendSettings(period=TS, plant_file=plant_file, **settings))
    backend.activate()
    return backend


def _torques(k, n=4):
    return 0.4 * np.cos(0.02 * k * (1.0 + 0.25 * np.arange(n)))


@pytest.mark.parametrize("failed_effort", ["command", "zero"])
def test_a_drive_without_torque_reports_per_the_plant_and_the_plant_gets_nothing(tmp_path, failed_effort):
    faulty = _simulated(_plant_file(tmp_path, [{"kind": "torque_loss", "drive": 2, "time": 0.02, "duration": 0.04}],
                                    failed_effort=failed_effort, torque_resolution=1e-3))
    reference = _simulated(_plant_file(tmp_path, [], "reference.yaml", torque_resolution=1e-3))
    for k in range(50):
        u = _torques(k)
        faulty.write(k * TS, TS, u)
        silenced = u.copy()
        if 0.02 - 1e-9 <= k * TS < 0.06 - 1e-9:
            silenced[1] = 0.0
        reference.write(k * TS, TS, silenced)
        _, _, efforts = faulty.read((k + 1) * TS, TS)
        expected = np.round(u / 1e-3) * 1e-3              # the bus step first, then the fault
        if silenced[1] == 0.0 and failed_effort == "zero":
            expected[1] = 0.0
        np.testing.assert_array_equal(efforts, expected)
        np.testing.assert_array_equal(faulty.ground_truth()[0], reference.ground_truth()[0])
    assert [f.kind for f in faulty.faults] == ["torque_loss"] and faulty.faults[0].drive == 1


def test_a_disabled_drive_reports_zero_whatever_its_faults(tmp_path):
    backend = SimulatedBackend()
    backend.configure(BackendSettings(period=TS, plant_file=_plant_file(
        tmp_path, [{"kind": "torque_gain", "drive": 1, "time": 0.0, "value": 2.0}, {"drive": 2, "time": 0.0}])))
    backend.write(0.0, TS, np.ones(4))                      # not active: nothing delivered
    np.testing.assert_array_equal(backend.read(TS, TS)[2], 0.0)
    backend.activate()
    backend.write(TS, TS, np.ones(4))
    np.testing.assert_array_equal(backend.read(2 * TS, TS)[2], 1.0)     # each reports its command


@pytest.mark.parametrize("mechanism", ["crosshead", "delta_3prs"])
def test_an_encoder_dropout_reaches_the_node_as_nan_readings(tmp_path, mechanism):
    mech = get_mechanism(mechanism)
    backend = _simulated(_plant_file(tmp_path, [{"kind": "encoder_dropout", "drive": 1, "time": 0.01,
                                                 "duration": 0.01}], mechanism=mechanism))
    assert backend.mechanism is mech
    zero = np.zeros(mech.num_task)
    hold = mech.inverse_dynamics(backend.plant.model, mech.home_pose(backend.plant.model), zero, zero)
    missing = []
    for k in range(15):
        backend.write(k * TS, TS, hold)
        positions, velocities, _ = backend.read((k + 1) * TS, TS)
        assert np.isnan(positions[0]) == np.isnan(velocities[0])
        assert np.all(np.isfinite(positions[1:]))
        missing.append(bool(np.isnan(positions[0])))
    assert missing == [False] * 4 + [True] * 5 + [False] * 6       # samples 0.01 .. 0.018 s


def test_an_encoder_jump_and_a_locked_drive_through_the_simulated_backend(tmp_path):
    backend = _simulated(_plant_file(tmp_path, [{"kind": "encoder_jump", "drive": 3, "time": 0.01, "value": 0.05},
                                                {"kind": "locked", "drive": 4, "time": 0.0}]))
    reference = _simulated(_plant_file(tmp_path, [], "reference.yaml"))
    for k in range(50):
        backend.write(k * TS, TS, _torques(k))
        positions, velocities, efforts = backend.read((k + 1) * TS, TS)
    assert backend.simulator.substeps > reference.simulator.substeps       # the stiff brake
    assert abs(velocities[3]) < 1e-3 and efforts[3] == _torques(49)[3]     # held, reports its command
    start = reference.read(0.0, TS)[0]
    assert positions[2] - start[2] > 0.04                                  # the jump shows


# -- over the bus: the emulated CiA 402 drives with the faulty plant behind them ------------------
def _bus(plant_file, **options) -> Cia402Backend:
    backend = Cia402Backend()
    backend.configure(BackendSettings(period=TS, plant_file=plant_file,
                                      options={"channel": f"fault-test-{next(_channels)}", **options}))
    return backend


def test_the_emulated_drives_report_the_plants_faults_as_the_simulated_backend_does(tmp_path):
    """Torque and encoder faults act in the plant behind the drives: with the bus's torque step
    as the plant's and differenced rates, the bus reads exactly what the simulated backend reads."""
    plant = _plant_file(tmp_path, [{"kind": "torque_loss", "drive": 1, "time": 0.1},
                                   {"kind": "torque_gain", "drive": 2, "time": 0.05, "value": 0.5},
                                   {"kind": "encoder_freeze", "drive": 3, "time": 0.2, "duration": 0.1},
                                   # a jump of whole counts: a drive counts whole ones
                                   {"kind": "encoder_jump", "drive": 4, "time": 0.15, "value": 83 * 2 * np.pi / 2**18}],
                        velocity_source="differenced", torque_resolution=1e-3)
    sim = _simulated(plant)
    bus = _bus(plant)
    try:
        bus.activate()
        for k in range(200):
            u = _torques(k)
            sim.write(k * TS, TS, u)
            bus.write(k * TS, TS, u)
            for a, b in zip(bus.read((k + 1) * TS, TS), sim.read((k + 1) * TS, TS)):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        np.testing.assert_allclose(bus.ground_truth()[0], sim.ground_truth()[0], rtol=0, atol=1e-15)
        _, _, efforts = bus.read(200 * TS, TS)
        assert efforts[0] == pytest.approx(round(_torques(199)[0], 3))      # the command, per failed_effort
    finally:
        bus.close()


def test_an_emulated_drive_whose_encoder_drops_out_faults_with_its_error_code(tmp_path):
    import time
    bus = _bus(_plant_file(tmp_path, [{"kind": "encoder_dropout", "drive": 2, "time": 0.01, "duration": 0.02}]))
    try:
        bus.activate()
        last = None
        with pytest.raises(BackendError, match=r"drive_2 \(node 2\) fault: state 'fault', "
                                               rf"error code 0x{ENCODER_LOST:04X}"):
            for k in range(20):
                bus.write(k * TS, TS, np.zeros(4))
                last = bus.read((k + 1) * TS, TS)
        assert k == 4                                         # the SYNC of t = 0.01 s
        emulated = bus.emulation.drives[1]
        assert emulated.state is State.FAULT and emulated.error_code == ENCODER_LOST
        held = bus.emulation._readings[0]
        assert np.all(np.isfinite(held)) and held[1] == pytest.approx(last[0][1], abs=1e-5)   # its last count
        # a fault reset while the encoder is still gone: at the next SYNC it faults again
        bus.activate()
        with pytest.raises(BackendError, match="drive_2"):
            bus.write(5 * TS, TS, np.zeros(4))
            bus.read(6 * TS, TS)
        # SYNCs (no loop: a drive is in fault) until the dropout is over, then a reset: it runs again
        deadline = time.monotonic() + 5.0
        while bus.emulation.time < 0.03 - 1e-9 and time.monotonic() < deadline:
            bus.network.send_message(0x80, b"")
            time.sleep(0.005)
        bus.activate()
        bus.write(0.04, TS, np.zeros(4))
        assert np.all(np.isfinite(bus.read(0.042, TS)[0]))
        assert bus.emulation.drives[1].state is State.OPERATION_ENABLED
    finally:
        bus.close()
