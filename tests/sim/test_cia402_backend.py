"""backend: cia402 against the emulated drives on python-can's virtual bus (no ROS).

The backend takes the drives through NMT, SDO set-up and the CiA 402 state machine, runs the
loop on RPDOs, SYNC and TPDOs, and reports a faulted, disabled, silent or missing drive with
its name and state; the emulated drives deliver torque only when enabled. Against the
``simulated`` backend with the same torques the plant moves the same, up to the bus's torque
step (1 mN m) and encoder counts.
"""
import itertools

import numpy as np
import pytest

from crosshead_sim import cia402
from crosshead_sim.backend import BackendError, BackendSettings, SimulatedBackend, backend_class
from crosshead_sim.cia402 import State
from crosshead_sim.cia402_backend import Cia402Backend

_channels = itertools.count()
TS = 0.002


def make(**options) -> Cia402Backend:
    backend = Cia402Backend()
    backend.configure(BackendSettings(period=TS, options={"channel": f"test-{next(_channels)}", **options}))
    return backend


@pytest.fixture
def bus():
    backend = make()
    yield backend
    backend.close()


def drive_states(backend) -> list[State]:
    """The drives' states as the drives themselves hold them (read by SDO)."""
    return [cia402.state_of(int(node.sdo[cia402.STATUSWORD].raw)) for node in backend.nodes]


def test_the_registry_knows_it_and_configure_sets_every_drive_up(bus):
    assert backend_class("cia402") is Cia402Backend
    for node in bus.nodes:
        assert node.sdo[cia402.MODES_OF_OPERATION].raw == cia402.CYCLIC_SYNCHRONOUS_TORQUE
        assert node.sdo[0x1600][1].raw == 0x60400010 and node.sdo[0x1600][2].raw == 0x60710010
        assert node.sdo[0x1A00][2].raw == 0x60640020 and node.sdo[0x1A01][1].raw == 0x606C0020
        assert node.sdo[0x1800][2].raw == 1                         # TPDO on every SYNC
    assert [s.rated_torque for s in bus.scalings] == [1.0] * 4     # read from 0x6076: 1000 mN m
    assert drive_states(bus) == [State.SWITCH_ON_DISABLED] * 4     # configured: no torque yet


def test_the_bus_budget_is_checked_before_the_bus_is_opened():
    with pytest.raises(BackendError, match=r"bus load too high: .* of a 0.5 Mbit/s bus \(at most 80 %\)") as err:
        make(bitrate="500000")
    assert err.value.field == "backend_options.bitrate"
    slow = Cia402Backend()
    slow.configure(BackendSettings(period=0.004, options={"channel": f"test-{next(_channels)}", "bitrate": "500000"}))
    slow.close()


@pytest.mark.parametrize("options, field", [({"node_ids": "1,2,3"}, "node_ids"), ({"node_ids": "1,1,2,3"}, "node_ids"),
                                            ({"bitrate": "fast"}, "backend_options"),
                                            ({"counts_per_revolution": "4096,4096"}, "counts_per_revolution"),
                                            ({"counts_per_revolution": "0"}, "counts_per_revolution")])
def test_bad_options_are_refused_with_the_option_named(options, field):
    with pytest.raises(BackendError) as err:
        make(**options)
    assert field in err.value.field


def test_activate_enables_every_drive_and_deactivate_stops_them(bus):
    bus.activate()
    assert drive_states(bus) == [State.OPERATION_ENABLED] * 4
    bus.write(0.0, TS, np.zeros(4))
    bus.read(TS, TS)
    bus.deactivate()
    assert drive_states(bus) == [State.SWITCH_ON_DISABLED] * 4


def test_no_torque_reaches_a_drive_that_is_not_enabled(bus):
    start = bus.ground_truth()[0].copy()
    for k in range(20):                                  # configured, not enabled: commands go nowhere
        bus.write(k * TS, TS, np.full(4, 2.0))
        _, _, efforts = bus.read((k + 1) * TS, TS)
        assert not efforts.any()
    np.testing.assert_array_equal(bus.ground_truth()[0], start)
    bus.activate()
    node = bus.nodes[1]
    node.sdo[cia402.CONTROLWORD].raw = cia402.CONTROLWORDS[cia402.Command.DISABLE_VOLTAGE]   # drive 2 drops out
    bus.write(20 * TS, TS, np.full(4, 2.0))
    with pytest.raises(BackendError, match=r"drive_2 \(node 2\) left operation enabled: it is in 'switch on disabled'"):
        bus.read(21 * TS, TS)
    assert bus.emulation.drives[1].state is State.SWITCH_ON_DISABLED    # the RPDO's enable did not re-enable it
    torques = [d.scaling.torque(d.target) if cia402.delivers_torque(d.state) else 0.0 for d in bus.emulation.drives]
    assert torques[1] == 0.0 and torques[0] == pytest.approx(2.0)


def test_a_faulted_drive_is_reported_with_its_state_and_error_code(bus):
    bus.activate()
    bus.write(0.0, TS, np.zeros(4))
    bus.read(TS, TS)
    assert bus.status()["drive_3.state"] == "operation enabled" and bus.status()["drive_3.error_code"] == ""
    bus.emulation.fault(2, error_code=0x7305)
    with pytest.raises(BackendError, match=r"drive_3 \(node 3\) fault: state 'fault', error code 0x7305"):
        bus.write(TS, TS, np.zeros(4))
        bus.read(2 * TS, TS)
    assert bus.emulation.drives[2].state is State.FAULT
    status = bus.status()                               # what /diagnostics carries (backend.*)
    assert status["drive_3.state"] == "fault" and status["drive_3.error_code"] == "0x7305"
    assert status["drive_1.state"] == "operation enabled" and "of a 1 Mbit/s bus" in status["bus_load"]


def test_a_drive_whose_heartbeat_stops_is_lost():
    import time
    bus = make(heartbeat_ms="20", heartbeat_timeout="0.1")
    try:
        bus.activate()
        bus.emulation.silence(3)
        time.sleep(0.3)
        with pytest.raises(BackendError, match=r"drive_4 \(node 4\) lost: no heartbeat for"):
            for k in range(5):
                bus.write(k * TS, TS, np.zeros(4))
                bus.read((k + 1) * TS, TS)
    finally:
        bus.close()


def test_tpdos_that_do_not_come_are_a_named_error(bus):
    bus.activate()
    bus.emulation._network.unsubscribe(0x80)            # the drives stop answering SYNC
    bus.write(0.0, TS, np.zeros(4))
    with pytest.raises(BackendError, match=r"no TPDO from drive_1, drive_2, drive_3, drive_4 within 50 ms"):
        bus.read(TS, TS)


def test_the_plant_moves_as_with_the_simulated_backend_to_the_bus_resolution(bus):
    sim = SimulatedBackend()
    sim.configure(BackendSettings(period=TS))
    sim.activate()
    bus.activate()
    rng = np.random.default_rng(4)
    cpr = bus.scalings[0].counts_per_revolution
    for k in range(300):
        u = np.round(rng.normal(0.0, 0.5, 4), 3)         # on the 1 mN m grid: both deliver the same
        sim.write(k * TS, TS, u)
        bus.write(k * TS, TS, u)
        p_sim, v_sim, e_sim = sim.read((k + 1) * TS, TS)
        p_bus, v_bus, e_bus = bus.read((k + 1) * TS, TS)
        assert np.abs(p_bus - p_sim).max() <= np.pi / cpr + 1e-12        # half a count
        np.testing.assert_allclose(e_bus, e_sim, atol=0.5e-3 + 1e-12)
    np.testing.assert_allclose(bus.ground_truth()[0], sim.ground_truth()[0], atol=1e-12)


def test_with_the_torque_step_as_a_plant_option_the_bus_changes_nothing(tmp_path):
    """The simulated backend with the plant's torque_resolution = the bus's torque step and
    differenced rates (whole counts per period) gives the emulated drives' readings exactly."""
    import yaml
    plant = tmp_path / "plant.yaml"
    plant.write_text(yaml.safe_dump({"seed": 1, "velocity_source": "differenced", "torque_resolution": 1e-3}))
    settings = BackendSettings(period=TS, plant_file=str(plant))
    sim = SimulatedBackend()
    sim.configure(settings)
    sim.activate()
    bus = Cia402Backend()
    bus.configure(BackendSettings(period=TS, plant_file=str(plant), options={"channel": f"test-{next(_channels)}"}))
    try:
        bus.activate()
        rng = np.random.default_rng(9)
        for k in range(300):
            u = rng.normal(0.0, 0.5, 4)                 # anywhere: both deliver it on the 1 mN m grid
            sim.write(k * TS, TS, u)
            bus.write(k * TS, TS, u)
            for a, b in zip(bus.read((k + 1) * TS, TS), sim.read((k + 1) * TS, TS)):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        np.testing.assert_allclose(bus.ground_truth()[0], sim.ground_truth()[0], rtol=0, atol=1e-15)
    finally:
        bus.close()


def test_the_torque_step_is_a_checked_plant_option():
    from crosshead_model.errors import GeometryError
    from crosshead_model.plant import load_plant
    assert load_plant().torque_resolution == 0.0
    assert load_plant(torque_resolution=0.002).torque_resolution == 0.002
    with pytest.raises(GeometryError, match="torque_resolution"):
        load_plant(torque_resolution=-1.0)


def test_a_faulted_drive_is_reset_and_enabled_again_by_the_next_activate(bus):
    bus.activate()
    bus.emulation.fault(0)
    assert drive_states(bus)[0] is State.FAULT
    try:
        bus.deactivate()                     # quick stop and disable voltage: a drive in fault takes neither
    except BackendError:
        pass
    assert drive_states(bus) == [State.FAULT] + [State.SWITCH_ON_DISABLED] * 3
    bus.activate()                           # fault reset first, then the usual sequence
    assert drive_states(bus) == [State.OPERATION_ENABLED] * 4
    bus.write(0.0, TS, np.full(4, 0.5))
    _, _, efforts = bus.read(TS, TS)
    np.testing.assert_allclose(efforts, 0.5)


def test_each_drive_has_its_own_encoder_counts():
    bus = make(counts_per_revolution="4096, 8192, 16384, 32768")
    try:
        assert [s.counts_per_revolution for s in bus.scalings] == [4096, 8192, 16384, 32768]
        bus.activate()
        bus.write(0.0, TS, np.zeros(4))
        positions, _, _ = bus.read(TS, TS)
        truth = bus.emulation.plant.read(TS, TS)[0]
        for angle, true, counts in zip(positions, truth, (4096, 8192, 16384, 32768)):
            assert abs(angle - true) <= np.pi / counts + 1e-12         # half a count of its own encoder
    finally:
        bus.close()
