"""The faults a plant can have (DESIGN §10), in the plant simulator of every mechanism: each
kind does what it says, at its time and for its duration, against the same plant without it;
the brake of a locked drive holds, slips and keeps the energy balance; the plant files read
old and new entries and name a bad one."""
from dataclasses import dataclass

import numpy as np
import pytest
import yaml

from crosshead_model.errors import GeometryError
from crosshead_model.kinematics import jacobian
from crosshead_model.mechanism import get_mechanism, load_plant_file
from crosshead_model.plant import (
    FAULT_KINDS,
    DriveFault,
    fault_entry_from_spec,
    fault_from_entry,
    faults_from_entries,
)
from crosshead_model.plant_simulator import brake_gains

PERIOD = 0.002
MECHANISMS = ("crosshead", "delta_3prs")
# the drive-space size of a test signal per mechanism: rad or m, N m or N
SCALE = {"crosshead": 1e-3, "delta_3prs": 1e-5}


@pytest.fixture(params=MECHANISMS)
def mech(request):
    return get_mechanism(request.param)


@dataclass
class Trace:
    """One open-loop run: row k is the sample at t[k] = k * PERIOD (row 0: after reset)."""

    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    applied: np.ndarray
    reported: np.ndarray
    pose: np.ndarray
    sim: object


def _efforts(mech, plant, k):
    """Open-loop efforts of step k: the static hold of home (the Delta's weight) plus a
    wobble."""
    home = mech.home_pose(plant.model)
    zero = np.zeros(mech.num_task)
    hold = mech.inverse_dynamics(plant.model, home, zero, zero)
    amp = 0.2 if mech.name == "crosshead" else 2.0
    # cosines from rest: the motion stays bounded
    return hold + amp * np.cos(0.03 * k * (1.0 + 0.3 * np.arange(mech.num_drives)))


def _run(mech, faults=(), steps=150, seed=3, efforts=None, **options) -> Trace:
    plant = mech.generate_plant(seed=seed, faults=tuple(faults), **options)
    sim = mech.create_plant_simulator(plant, period=PERIOD)
    rows, poses = [sim.read()], [sim.pose]
    for k in range(steps):
        sim.step(_efforts(mech, plant, k) if efforts is None else efforts(k))
        rows.append(sim.read())
        poses.append(sim.pose)
    return Trace(np.arange(steps + 1) * PERIOD, np.array([r.positions for r in rows]),
                 np.array([r.velocities for r in rows]), np.array([r.efforts for r in rows]),
                 np.array([r.reported_efforts for r in rows]), np.array(poses), sim)


def _window(trace, start, duration):
    """Rows whose sample time is in [start, start + duration)."""
    return (trace.t >= start - 1e-9) & (trace.t < start + duration - 1e-9)


# -- effort faults ---------------------------------------------------------------------------------
@pytest.mark.parametrize("failed_effort", ["command", "zero"])
def test_a_torque_loss_delivers_nothing_for_its_duration_and_reports_per_the_option(mech, failed_effort):
    fault = DriveFault(1, 0.05, "torque_loss", duration=0.1)
    trace = _run(mech, [fault], failed_effort=failed_effort)
    plant = trace.sim.plant

    def without(k):                    # the same efforts, drive 2 silenced over the fault's steps
        u = _efforts(mech, plant, k)
        if fault.active(k * PERIOD):
            u[1] = 0.0
        return u

    ref = _run(mech, efforts=without)
    np.testing.assert_array_equal(trace.pose, ref.pose)        # the plant felt exactly that
    # row k + 1 reports the step from t_k: applied zero while the fault acts on that step
    steps = np.array([fault.active(k * PERIOD) for k in range(150)])
    assert steps.sum() == 50 and steps[25] and not steps[24] and not steps[75]
    command = np.array([_efforts(mech, plant, k)[1] for k in range(150)])
    np.testing.assert_array_equal(trace.applied[1:, 1], np.where(steps, 0.0, command))
    expected = np.where(steps, command if failed_effort == "command" else 0.0, command)
    np.testing.assert_array_equal(trace.reported[1:, 1], expected)
    np.testing.assert_array_equal(trace.reported[1:, [0, 2]], trace.applied[1:, [0, 2]])


def test_a_torque_gain_delivers_value_times_the_command_and_reports_the_command(mech):
    trace = _run(mech, [DriveFault(0, 0.1, "torque_gain", value=0.5)])
    plant = trace.sim.plant

    def halved(k):
        u = _efforts(mech, plant, k)
        if k * PERIOD >= 0.1 - 1e-9:
            u[0] *= 0.5
        return u

    ref = _run(mech, efforts=halved)
    np.testing.assert_array_equal(trace.pose, ref.pose)
    command = np.array([_efforts(mech, plant, k)[0] for k in range(150)])
    after = np.arange(150) >= 50
    np.testing.assert_array_equal(trace.applied[1:, 0], np.where(after, 0.5 * command, command))
    np.testing.assert_array_equal(trace.reported[1:, 0], command)


def test_a_torque_gain_acts_on_the_saturated_command():
    mech = get_mechanism("crosshead")
    trace = _run(mech, [DriveFault(2, 0.0, "torque_gain", value=2.0)], steps=3, efforts=lambda k: [0, 0, 20.0, 0])
    np.testing.assert_array_equal(trace.applied[1:, 2], 30.0)
    np.testing.assert_array_equal(trace.reported[1:, 2], 15.0)


# -- the brake of a locked drive -------------------------------------------------------------------
def _crosshead_internal_load(plant, pose, alpha):
    """Efforts on drives 2-4 that make no platform force with a holding effort alpha on drive 1
    (the null space of J^T): the brake of a locked drive 1 must hold exactly alpha."""
    jac = jacobian(plant.model.geometry, pose)
    null = np.linalg.svd(jac.T)[2][-1]
    return alpha * null / null[0]


@pytest.mark.parametrize("needed, capacity, holds", [(3.0, 5.0, True), (6.0, None, True), (8.0, 5.0, False)])
def test_a_locked_crosshead_drive_holds_below_its_capacity_and_slips_above(needed, capacity, holds):
    mech = get_mechanism("crosshead")
    plant = mech.generate_plant(seed=2, faults=(DriveFault(0, 0.0, "locked", value=capacity),))
    sim = mech.create_plant_simulator(plant, period=PERIOD)
    u = _crosshead_internal_load(plant, sim.pose, needed)
    start = sim.read().positions[0]
    rates = []
    for _ in range(100):
        sim.step(u)
        rates.append(sim.read().velocities[0])
        assert sim.read().efforts[0] == 0.0          # its motor is off
    moved = sim.read().positions[0] - start
    cap = 15.0 if capacity is None else capacity
    inertia = plant.model.inertia
    stiffness = brake_gains(inertia.outer_arm_mass * plant.model.geometry.outer_length ** 2 / 3
                            + inertia.rotor_inertia)[0][0]
    if holds:
        # the spring deflects by the load over its stiffness, then the drive stands still
        assert abs(moved) < 1.5 * needed / stiffness
        assert np.abs(rates[50:]).max() < 1e-5
    else:
        assert abs(moved) > 100 * cap / stiffness and np.abs(rates[50:]).max() > 0.1
        assert sim.brake_loss > 0.5


@pytest.mark.parametrize("capacity, holds", [(None, True), (20.0, True), (4.0, False)])
def test_a_locked_delta_slider_holds_its_weight_below_the_capacity_and_slips_above(capacity, holds):
    mech = get_mechanism("delta_3prs")
    plant = mech.generate_plant(seed=2, faults=(DriveFault(0, 0.0, "locked", value=capacity),))
    sim = mech.create_plant_simulator(plant, period=PERIOD)
    home = mech.home_pose(plant.model)
    hold = mech.inverse_dynamics(plant.model, home, np.zeros(3), np.zeros(3))
    assert 5.0 < hold[0] < 15.0                       # what the brake must carry (its motor is off)
    start = sim.read().positions[0]
    rates = []
    for _ in range(100):
        sim.step(hold)
        rates.append(sim.read().velocities[0])
    moved = sim.read().positions[0] - start
    if holds:
        assert abs(moved) < 1e-4 and np.abs(rates[50:]).max() < 1e-5
        np.testing.assert_allclose(sim.pose, home, atol=1e-4)
    else:
        assert moved < -1e-3 and min(rates[50:]) < -0.05      # it slides down
        assert sim.brake_loss > 0.0


def test_a_brake_that_engages_while_moving_stops_the_drive_and_releases_after_its_duration():
    mech = get_mechanism("crosshead")
    fault = DriveFault(0, 0.1, "locked", duration=0.2)
    trace = _run(mech, [fault], steps=250, efforts=lambda k: [0.3, 0.0, 0.0, 0.0])
    rate = trace.velocities[:, 0]
    assert abs(rate[45]) > 0.1                                          # moving before
    locked = _window(trace, 0.15, 0.15)
    assert np.abs(rate[locked]).max() < 1e-3                             # held
    assert abs(rate[-1]) > 0.1                                           # free again
    frozen = trace.positions[locked, 0]
    assert np.ptp(frozen) < 1e-3


def _energy_run(mech, substeps=None):
    """A run with one brake that holds, slips and releases and one that stays: the worst
    energy residual E(t) - E(0) - (W_u - W_friction - W_brake) [J], and the simulator."""
    name = mech.name
    capacity = 0.5 if name == "crosshead" else 12.0
    faults = [DriveFault(0, 0.06, "locked", duration=0.15, value=capacity),
              DriveFault(1, 0.1, "locked", value=None if name == "crosshead" else 30.0)]
    plant = mech.generate_plant(seed=5, faults=tuple(faults))
    sim = mech.create_plant_simulator(plant, period=PERIOD, substeps=substeps)
    e0 = mech.energy(plant.model, sim.pose, sim.velocity)
    losses, worst = [], 0.0
    for k in range(250):
        sim.step(_efforts(mech, plant, k) * (3.0 if name == "crosshead" else 1.0))
        gained = mech.energy(plant.model, sim.pose, sim.velocity) - e0
        worst = max(worst, abs(gained - (sim.torque_work - sim.friction_loss - sim.brake_work)))
        losses.append(sim.brake_loss)
    return worst, sim, np.array(losses)


def test_the_energy_balance_holds_with_a_brake_that_holds_slips_and_releases(mech):
    worst, sim, losses = _energy_run(mech)
    assert sim.brake_work != 0.0 and losses[-1] > 0.0
    assert worst < 1e-6 * abs(sim.torque_work)
    assert np.diff(losses).min() > -1e-9                # the brake only dissipates
    assert sim.brake_energy >= 0.0
    # what is left is the integrator's error: it shrinks at its order with finer substeps
    finer, _, _ = _energy_run(mech, substeps=4 * sim.substeps)
    assert finer < worst / 50


def test_a_locked_drive_makes_the_integrator_take_more_substeps_and_stays_stable(mech):
    plain = mech.create_plant_simulator(mech.generate_plant(seed=1), period=0.01)
    for period in (0.002, 0.01):
        plant = mech.generate_plant(seed=1, faults=(DriveFault(0, 0.0, "locked"),))
        sim = mech.create_plant_simulator(plant, period=period)
        zero = np.zeros(mech.num_task)
        hold = mech.inverse_dynamics(plant.model, mech.home_pose(plant.model), zero, zero)
        for _ in range(int(0.2 / period)):
            sim.step(hold)
        assert np.all(np.isfinite(sim.velocity)) and np.abs(sim.velocity).max() < 1e-3
    assert sim.substeps > plain.substeps


# -- encoder faults --------------------------------------------------------------------------------
@pytest.mark.parametrize("source", ["true", "differenced"])
def test_a_frozen_encoder_repeats_its_last_reading_with_rate_zero(mech, source):
    fault = DriveFault(2, 0.1, "encoder_freeze", duration=0.1)
    trace, ref = _run(mech, [fault], velocity_source=source), _run(mech, velocity_source=source)
    np.testing.assert_array_equal(trace.pose, ref.pose)         # readings only
    inside = _window(trace, 0.1, 0.1)
    first = int(np.argmax(inside))
    assert trace.t[first] == pytest.approx(0.1) and inside.sum() == 50
    np.testing.assert_array_equal(trace.positions[inside, 2], ref.positions[first - 1, 2])
    np.testing.assert_array_equal(trace.velocities[inside, 2], 0.0)
    assert np.ptp(ref.positions[inside, 2]) > 0.0                      # it would have moved
    np.testing.assert_array_equal(trace.positions[~inside], ref.positions[~inside])
    np.testing.assert_array_equal(np.delete(trace.positions, 2, axis=1), np.delete(ref.positions, 2, axis=1))


@pytest.mark.parametrize("source", ["true", "differenced"])
def test_an_encoder_jump_adds_its_offset_from_its_time_on(mech, source):
    jump = 50 * SCALE[mech.name]
    trace, ref = _run(mech, [DriveFault(0, 0.05, "encoder_jump", value=jump)], velocity_source=source), \
        _run(mech, velocity_source=source)
    after = trace.t >= 0.05 - 1e-9
    np.testing.assert_array_equal(trace.positions[after, 0], ref.positions[after, 0] + jump)
    np.testing.assert_array_equal(trace.positions[~after], ref.positions[~after])
    k = int(np.argmax(after))
    if source == "true":
        np.testing.assert_array_equal(trace.velocities, ref.velocities)
    else:       # the rate differenced across the jump sees it once
        assert trace.velocities[k, 0] == pytest.approx(ref.velocities[k, 0] + jump / PERIOD, rel=1e-9)
        np.testing.assert_allclose(trace.velocities[k + 1:, 0], ref.velocities[k + 1:, 0], rtol=0, atol=1e-9)


def test_encoder_noise_has_its_sigma_for_its_duration_and_is_reproducible_by_seed(mech):
    sigma = 10 * SCALE[mech.name]
    fault = DriveFault(1, 0.1, "encoder_noise", duration=1.0, value=sigma)
    steps = 700
    trace, ref = _run(mech, [fault], steps=steps, quantize=False), _run(mech, steps=steps, quantize=False)
    again, other = _run(mech, [fault], steps=steps, quantize=False), _run(mech, [fault], steps=steps, seed=4,
                                                                         quantize=False)
    inside = _window(trace, 0.1, 1.0)
    noise = trace.positions[:, 1] - ref.positions[:, 1]
    assert np.all(noise[~inside] == 0.0) and np.all(noise[inside] != 0.0)
    assert np.std(noise[inside]) == pytest.approx(sigma, rel=0.1) and abs(np.mean(noise[inside])) < 0.2 * sigma
    np.testing.assert_array_equal(trace.positions, again.positions)
    assert not np.array_equal(noise, other.positions[:, 1] - _run(mech, steps=steps, seed=4,
                                                                  quantize=False).positions[:, 1])
    np.testing.assert_array_equal(trace.velocities, ref.velocities)      # a true rate is untouched
    np.testing.assert_array_equal(trace.pose, ref.pose)


@pytest.mark.parametrize("source", ["true", "differenced"])
def test_an_encoder_dropout_gives_no_reading_for_its_duration(mech, source):
    trace = _run(mech, [DriveFault(0, 0.1, "encoder_dropout", duration=0.05)], velocity_source=source)
    ref = _run(mech, velocity_source=source)
    inside = _window(trace, 0.1, 0.05)
    assert inside.sum() == 25
    assert np.all(np.isnan(trace.positions[inside, 0])) and np.all(np.isnan(trace.velocities[inside, 0]))
    assert not np.isnan(trace.positions[~inside]).any() and not np.isnan(trace.velocities[~inside]).any()
    np.testing.assert_array_equal(trace.positions[~inside], ref.positions[~inside])
    back = int(np.flatnonzero(inside)[-1]) + 1
    if source == "differenced":
        assert trace.velocities[back, 0] == 0.0            # nothing to difference against yet
        np.testing.assert_array_equal(trace.velocities[back + 1:], ref.velocities[back + 1:])
    else:
        np.testing.assert_array_equal(trace.velocities[~inside], ref.velocities[~inside])


def test_faults_from_time_zero_act_on_the_first_reading(mech):
    jump = SCALE[mech.name]
    sim = mech.create_plant_simulator(mech.generate_plant(seed=3, faults=(
        DriveFault(0, 0.0, "encoder_dropout", duration=0.01), DriveFault(1, 0.0, "encoder_jump", value=jump))))
    ref = mech.create_plant_simulator(mech.generate_plant(seed=3))
    first = sim.read()
    assert np.isnan(first.positions[0]) and first.positions[1] == ref.read().positions[1] + jump
    sim.reset(mech.home_pose(sim.plant.model))
    assert np.isnan(sim.read().positions[0])


def test_several_faults_on_one_drive_combine(mech):
    jump = SCALE[mech.name]
    faults = [DriveFault(0, 0.02, "encoder_jump", value=jump), DriveFault(0, 0.04, "encoder_jump", value=jump),
              DriveFault(0, 0.03, "torque_gain", value=0.5), DriveFault(0, 0.05, "torque_loss", duration=0.02)]
    trace, ref = _run(mech, faults, steps=50), _run(mech, faults[2:], steps=50)
    np.testing.assert_allclose(trace.positions[[5, 15, 25], 0] - ref.positions[[5, 15, 25], 0],
                               [0.0, jump, 2 * jump], rtol=1e-6, atol=0.0)
    command = trace.reported[1:, 0]
    np.testing.assert_array_equal(trace.applied[1:16, 0], command[:15])
    np.testing.assert_array_equal(trace.applied[16:26, 0], 0.5 * command[15:25])
    np.testing.assert_array_equal(trace.applied[26:36, 0], 0.0)
    np.testing.assert_array_equal(trace.applied[36:, 0], 0.5 * command[35:])


# -- plant files -----------------------------------------------------------------------------------
def test_old_style_entries_are_torque_losses_to_the_end(mech, tmp_path):
    path = tmp_path / "plant.yaml"
    path.write_text(yaml.safe_dump({"mechanism": mech.name, "faults": [{"drive": 2, "time": 0.5}]}))
    (fault,) = load_plant_file(path).faults
    assert fault == DriveFault(1, 0.5) and fault.kind == "torque_loss" and fault.duration == np.inf
    assert fault.value is None and fault.to_entry() == {"kind": "torque_loss", "drive": 2, "time": 0.5}


def test_every_kind_reads_from_a_plant_file_and_writes_back(mech, tmp_path):
    entries = [{"kind": "torque_loss", "drive": 1, "time": 0.1},
               {"kind": "torque_gain", "drive": 2, "time": 0.2, "value": 0.8},
               {"kind": "locked", "drive": 3, "time": 0.3, "duration": 0.5},
               {"kind": "locked", "drive": 1, "time": 0.9, "value": 4.0},
               {"kind": "encoder_freeze", "drive": 2, "time": 1.0, "duration": None},
               {"kind": "encoder_jump", "drive": 3, "time": 1.1, "value": -0.01},
               {"kind": "encoder_noise", "drive": 1, "time": 1.2, "duration": 0.3, "value": 1e-4},
               {"kind": "encoder_dropout", "drive": 2, "time": 1.3, "duration": ""}]
    path = tmp_path / "plant.yaml"
    path.write_text(yaml.safe_dump({"mechanism": mech.name, "failed_effort": "zero", "faults": entries}))
    plant = load_plant_file(path)
    assert plant.failed_effort == "zero"
    assert [f.kind for f in plant.faults] == [e["kind"] for e in entries]
    again = faults_from_entries([f.to_entry() for f in plant.faults], mech.num_drives)
    assert again == plant.faults
    assert plant.faults[2].end == pytest.approx(0.8) and plant.faults[4].duration == np.inf
    assert {f.kind for f in plant.faults} == set(FAULT_KINDS)
    mech.create_plant_simulator(plant).step(np.zeros(mech.num_drives))


@pytest.mark.parametrize("entry, message", [
    ({"kind": "melt", "drive": 1, "time": 0.0}, r"plant.faults\[1\].kind must be one of torque_loss, torque_gain, "
                                                r"locked, encoder_freeze, encoder_jump, encoder_noise, "
                                                r"encoder_dropout, got 'melt'"),
    ({"drive": 9, "time": 1.0}, r"plant.faults\[1\].drive must be 1..N, got 9"),
    ({"drive": 1.5, "time": 1.0}, r"plant.faults\[1\].drive must be 1..N"),
    ({"drive": True, "time": 1.0}, r"plant.faults\[1\].drive must be 1..N"),
    ({"drive": 1, "time": -0.5}, r"plant.faults\[1\].time must be a finite number >= 0 \[s\], got -0.5"),
    ({"drive": 1, "time": float("nan")}, r"plant.faults\[1\].time must be a finite number >= 0"),
    ({"drive": 1, "time": "soon"}, r"plant.faults\[1\].time must be a finite number >= 0"),
    ({"drive": 1, "time": 1.0, "duration": 0.0}, r"plant.faults\[1\].duration must be > 0 \[s\]"),
    ({"drive": 1, "time": 1.0, "duration": -1}, r"plant.faults\[1\].duration must be > 0 \[s\]"),
    ({"kind": "torque_gain", "drive": 1, "time": 1.0}, r"plant.faults\[1\].value is required for torque_gain"),
    ({"kind": "encoder_jump", "drive": 1, "time": 1.0}, r"plant.faults\[1\].value is required for encoder_jump"),
    ({"kind": "encoder_noise", "drive": 1, "time": 1.0, "value": 0.0},
     r"plant.faults\[1\].value of encoder_noise must be a positive number, got 0.0"),
    ({"kind": "locked", "drive": 1, "time": 1.0, "value": -2.0}, r"plant.faults\[1\].value of locked must be a "
                                                                 r"positive number"),
    ({"kind": "torque_gain", "drive": 1, "time": 1.0, "value": float("inf")},
     r"plant.faults\[1\].value of torque_gain must be a finite number"),
    ({"kind": "encoder_freeze", "drive": 1, "time": 1.0, "value": 1.0},
     r"plant.faults\[1\].value is not taken by encoder_freeze"),
    ({"drive": 1, "time": 1.0, "value": 1.0}, r"plant.faults\[1\].value is not taken by torque_loss"),
    ({"drive": 1, "time": 1.0, "colour": "red"}, r"unknown key plant.faults\[1\].colour"),
    ({"kind": "locked", "drive": 1}, r"plant.faults\[1\] must be \{kind, drive: 1..N, time: s, duration: s, "
                                     r"value\} with at least drive and time"),
    ("torque_loss", r"plant.faults\[1\] must be \{kind"),
])
def test_a_bad_fault_entry_is_refused_naming_it(mech, tmp_path, entry, message):
    path = tmp_path / "plant.yaml"
    path.write_text(yaml.safe_dump({"mechanism": mech.name, "faults": [{"drive": 1, "time": 0.0}, entry]}))
    with pytest.raises(GeometryError, match=message.replace("N", str(mech.num_drives))):
        load_plant_file(path)


def test_bad_fault_lists_and_failed_effort_are_refused(mech):
    with pytest.raises(GeometryError, match=r"plant.faults must be a list"):
        mech.load_plant(None, faults={"drive": 1, "time": 0.0})
    with pytest.raises(GeometryError, match="failed_effort must be one of command, zero, got 'maybe'"):
        mech.load_plant(None, failed_effort="maybe")
    with pytest.raises(GeometryError, match=f"drive 1..{mech.num_drives}"):
        mech.generate_plant(faults=(DriveFault(mech.num_drives, 0.0),))
    with pytest.raises(GeometryError, match="fault.kind must be one of"):
        DriveFault(0, 0.0, "melt")
    with pytest.raises(GeometryError, match="fault.duration must be > 0"):
        DriveFault(0, 0.0, duration=0.0)
    assert mech.load_plant(None).faults == () and mech.load_plant(None).failed_effort == "command"


@pytest.mark.parametrize("text, entry", [
    ("torque_loss:2@1.0", {"kind": "torque_loss", "drive": 2, "time": 1.0}),
    ("encoder_jump:3@2.0=0.01", {"kind": "encoder_jump", "drive": 3, "time": 2.0, "value": 0.01}),
    ("encoder_noise:1@0.5+0.2=1e-4", {"kind": "encoder_noise", "drive": 1, "time": 0.5, "duration": 0.2,
                                      "value": 1e-4}),
    ("locked:4@0+1.5", {"kind": "locked", "drive": 4, "time": 0.0, "duration": 1.5}),
    ("torque_gain:1@0.25=-1", {"kind": "torque_gain", "drive": 1, "time": 0.25, "value": -1.0}),
])
def test_a_command_line_fault_is_a_plant_file_entry(text, entry):
    assert fault_entry_from_spec(text) == entry
    fault_from_entry(entry, 4)


@pytest.mark.parametrize("text", ["torque_loss", "torque_loss:2", "torque_loss:two@1", "torque_loss:2@soon",
                                  "encoder_jump:3@2.0=big", "torque_loss:2@1.0+", ":2@1", "Torque:2@1",
                                  "torque_loss:2@1.0+0.5+0.5"])
def test_a_malformed_command_line_fault_says_the_syntax(text):
    with pytest.raises(ValueError, match=r"is not KIND:DRIVE@TIME\[\+DURATION\]\[=VALUE\]"):
        fault_entry_from_spec(text)
