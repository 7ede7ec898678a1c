"""The plant step kernel against the model library's integrator, and the drive backend interface."""
import dataclasses

import numpy as np
import pytest

from crosshead_model import kernels
from crosshead_model.plant import DriveFault, generate_plant, load_plant
from crosshead_model.plant_simulator import PlantError, PlantSimulator
from crosshead_sim import backend as backend_mod
from crosshead_sim.backend import (
    BACKENDS,
    BackendError,
    BackendSettings,
    DriveBackend,
    SimulatedBackend,
    backend_class,
    make_backend,
    register_backend,
)

PERIOD = 0.002


def _torques(k):
    t = k * PERIOD
    return np.array([1.2 * np.cos(9 * t), 0.9 * np.cos(13 * t + 1), -1.1 * np.cos(7 * t), 0.5 * np.cos(17 * t)])


class ReferencePlant:
    """The simulator as the lead wrote it first: kernels.integrate_rk4 plus PlantSpec.encoder_readings."""

    def __init__(self, plant, pose, substeps):
        self.plant, self.substeps = plant, substeps
        self.packed = kernels.pack_model(plant.model)
        self.y = np.zeros(8)
        self.y[0:3] = pose
        self.rng = np.random.default_rng(plant.seed + 7919)
        self.time = 0.0
        self.readings = self.last = self._read()
        self.steps = 0

    def _read(self):
        table = np.empty((4, kernels.L_SIZE))
        kernels.leg_table(self.packed, self.y[0:3], table)
        self.jac = np.empty((4, 3))
        kernels.jacobian_from_table(table, self.jac)
        return self.plant.encoder_readings(table[:, kernels.L_ARM], self.rng)

    def step(self, u):
        lim = self.plant.model.drives.torque_limit
        u = np.clip(u, -lim, lim)
        for fault in self.plant.faults:
            if self.time >= fault.time:
                u[fault.drive] = 0.0
        assert kernels.integrate_rk4(self.packed, self.y, u, PERIOD, self.substeps) == 0
        self.time = (self.steps + 1) * PERIOD
        self.steps += 1
        self.last, self.readings = self.readings, self._read()
        self.applied = u

    def rates(self):
        if self.plant.velocity_source == "differenced":
            return (self.readings - self.last) / PERIOD
        return self.jac @ self.y[3:6]


@pytest.mark.parametrize("variant", ["default", "noisy_eccentric_faulty", "differenced"])
def test_fused_step_matches_the_model_library_integrator(variant):
    options = {"default": {},
               "noisy_eccentric_faulty": dict(noise_sigma=2e-5, eccentricity=3e-4,
                                              faults=(DriveFault(2, 0.05),)),
               "differenced": dict(velocity_source="differenced")}[variant]
    plant = generate_plant(seed=4, **options)
    pose = np.array([0.01, -0.02, 0.1])
    sim = PlantSimulator(plant, period=PERIOD, initial_pose=pose)
    ref = ReferencePlant(plant, pose, sim.substeps)
    np.testing.assert_array_equal(sim.read().positions, ref.readings)
    for k in range(100):
        u = 8.0 * _torques(k) if k == 10 else _torques(k)      # one over-limit step
        clipped = sim.step(u)
        ref.step(u.copy())
        assert clipped.tolist() == (np.abs(u) > 15.0).tolist()
        r = sim.read()
        np.testing.assert_allclose(sim.pose, ref.y[0:3], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(r.positions, ref.readings)
        np.testing.assert_allclose(r.velocities, ref.rates(), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(r.efforts, ref.applied)
    assert sim.time == pytest.approx(100 * PERIOD, abs=1e-15)
    assert np.abs(sim.pose - pose).max() > 1e-4          # it moved
    if plant.faults:
        assert sim.read().efforts[2] == 0.0


def test_non_finite_torque_is_refused_and_leaves_the_state():
    sim = PlantSimulator(load_plant())
    before = sim.pose
    with pytest.raises(ValueError, match="finite"):
        sim.step([0.0, np.nan, 0.0, 0.0])
    np.testing.assert_array_equal(sim.pose, before)
    assert sim.step_index == 0


def _backend(**settings):
    b = SimulatedBackend()
    b.configure(BackendSettings(**settings))
    b.activate()
    return b


def test_simulated_backend_read_write_cycle_equals_plant_simulator_stepping():
    pose = (0.02, 0.01, -0.1)
    b = _backend(period=PERIOD, initial_pose=pose, seed=3)
    sim = PlantSimulator(load_plant(seed=3), period=PERIOD, initial_pose=pose)
    positions, velocities, efforts = b.read(0.0, PERIOD)
    np.testing.assert_array_equal(positions, sim.read().positions)
    for k in range(60):
        u = _torques(k)
        b.write(k * PERIOD, PERIOD, u)
        sim.step(u)
        positions, velocities, efforts = b.read((k + 1) * PERIOD, PERIOD)
        ref = sim.read()
        np.testing.assert_array_equal(positions, ref.positions)
        np.testing.assert_array_equal(velocities, ref.velocities)
        np.testing.assert_array_equal(efforts, ref.efforts)
    np.testing.assert_array_equal(b.ground_truth()[0], sim.pose)
    # read returns copies: the caller cannot corrupt the next sample
    positions[:] = 0.0
    assert np.any(b.read(0, PERIOD)[0] != 0.0)


def test_backend_saturates_and_reports_the_mask():
    b = _backend()
    mask = b.write(0.0, PERIOD, np.array([20.0, -30.0, 1.0, 0.0]))
    assert mask.tolist() == [True, True, False, False]
    np.testing.assert_array_equal(b.read(PERIOD, PERIOD)[2], [15.0, -15.0, 1.0, 0.0])


def test_inactive_backend_delivers_no_torque():
    b = _backend()
    b.deactivate()
    b.write(0.0, PERIOD, np.array([5.0, 5.0, 5.0, 5.0]))
    np.testing.assert_array_equal(b.read(PERIOD, PERIOD)[2], np.zeros(4))


def test_seed_overrides_the_plant_file_seed():
    a, b, c = _backend(seed=1), _backend(seed=2), _backend(seed=-1)   # the default file has seed 1
    assert not np.array_equal(a.plant.model.geometry.to_vector(), b.plant.model.geometry.to_vector())
    np.testing.assert_array_equal(a.plant.model.geometry.to_vector(), c.plant.model.geometry.to_vector())


def test_plant_leaving_the_workspace_is_a_backend_error():
    b = _backend(initial_pose=(0.0, 0.0, 0.0))
    with pytest.raises(BackendError, match="left the workspace"):
        for k in range(2000):
            b.write(k * PERIOD, PERIOD, np.array([15.0, 15.0, -15.0, 15.0]))


def test_configure_errors_name_the_setting(tmp_path):
    with pytest.raises(BackendError, match="plant_file") as info:
        _backend(plant_file=str(tmp_path / "missing.yaml"))
    assert info.value.field == "plant_file"
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: 1\nnoise: 3\n")
    with pytest.raises(BackendError, match="noise") as info:
        _backend(plant_file=str(bad))
    assert info.value.field == "plant_file"
    with pytest.raises(BackendError, match="unreachable") as info:
        _backend(initial_pose=(0.5, 0.0, 0.0))
    assert info.value.field == "initial_pose"
    with pytest.raises(BackendError, match="substeps"):
        _backend(substeps=-3)


def test_reset_puts_the_plant_at_rest_at_the_pose_and_time():
    b = _backend()
    for k in range(20):
        b.write(k * PERIOD, PERIOD, _torques(k))
    b.reset((0.01, 0.0, 0.05), 21 * PERIOD)
    pose, velocity = b.ground_truth()
    np.testing.assert_array_equal(pose, [0.01, 0.0, 0.05])
    np.testing.assert_array_equal(velocity, np.zeros(3))
    assert b.simulator.time == pytest.approx(21 * PERIOD)
    np.testing.assert_array_equal(b.read(0, PERIOD)[2], np.zeros(4))
    assert b.check_pose((0.6, 0.0, 0.0)) is not None
    with pytest.raises(BackendError, match="unreachable"):
        b.reset((0.6, 0.0, 0.0), 0.0)


def test_unknown_backend_name_lists_the_valid_ones():
    with pytest.raises(BackendError, match=r"unknown backend 'ethercat'; valid backends: cia402, simulated") as info:
        make_backend("ethercat")
    assert info.value.field == "backend"


class _LoopbackBackend(DriveBackend):
    """A minimal real-style backend: echoes the torques it was given as efforts."""

    def configure(self, settings):
        self.gain = float(settings.options.get("gain", "1"))
        self.sample = (np.zeros(4), np.zeros(4), np.zeros(4))

    def activate(self):
        pass

    def read(self, t, dt):
        return self.sample

    def write(self, t, dt, torques):
        self.sample = (np.zeros(4), np.zeros(4), self.gain * np.asarray(torques))
        return np.zeros(4, dtype=bool)

    def deactivate(self):
        pass

    @property
    def torque_limit(self):
        return np.full(4, 15.0)


def test_a_backend_registered_by_import_path_is_made_by_name(monkeypatch):
    monkeypatch.setitem(BACKENDS, "loopback", f"{__name__}:_LoopbackBackend")
    b = make_backend("loopback")
    assert isinstance(b, _LoopbackBackend)
    b.configure(BackendSettings(options={"gain": "2"}))
    b.write(0.0, PERIOD, np.ones(4))
    np.testing.assert_array_equal(b.read(PERIOD, PERIOD)[2], 2 * np.ones(4))
    assert b.ground_truth() is None and b.markers() is None
    with pytest.raises(BackendError, match="cannot reset"):
        b.reset((0, 0, 0), 0.0)
    assert "loopback" in backend_mod.backend_names()


def test_broken_registrations_are_reported(monkeypatch):
    monkeypatch.setitem(BACKENDS, "missing", "no_such_module:Thing")
    with pytest.raises(BackendError, match="cannot be loaded"):
        backend_class("missing")
    monkeypatch.setitem(BACKENDS, "notabackend", dict)
    with pytest.raises(BackendError, match="not a DriveBackend"):
        backend_class("notabackend")
    with pytest.raises(ValueError):
        register_backend("", SimulatedBackend)


def test_a_run_with_faults_and_eccentricity_stays_deterministic():
    plant = dataclasses.replace(generate_plant(seed=9, noise_sigma=1e-5), faults=(DriveFault(0, 0.02),))
    runs = []
    for _ in range(2):
        sim = PlantSimulator(plant)
        out = []
        for k in range(30):
            sim.step(_torques(k))
            out.append(sim.read().positions)
        runs.append(np.array(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_leaving_the_workspace_raises_plant_error_with_the_time():
    sim = PlantSimulator(load_plant())
    with pytest.raises(PlantError, match=r"t = \d+\.\d{4} s"):
        for _ in range(2000):
            sim.step([15.0, 15.0, -15.0, 15.0])


def test_velocity_source_option_overrides_the_plant_file():
    b = SimulatedBackend()
    b.configure(BackendSettings(options={"velocity_source": "differenced"}))
    assert b.simulator.plant.velocity_source == "differenced"
    b.activate()
    before = b.read(0.0, 0.002)[0]
    b.write(0.0, 0.002, np.array([1.0, -0.5, 0.2, 0.0]))
    positions, velocities, _ = b.read(0.002, 0.002)
    np.testing.assert_allclose(velocities, (positions - before) / 0.002, rtol=1e-12)
    with pytest.raises(BackendError, match="backend_options.velocity_source must be one of"):
        SimulatedBackend().configure(BackendSettings(options={"velocity_source": "tacho"}))
