"""The plant simulator's actuator and sensor behaviour (the physics is in test_dynamics)."""
import numpy as np
import pytest

from crosshead_model.plant import DriveFault, generate_plant, perfect_plant
from crosshead_model.plant_simulator import PlantError, PlantSimulator


def test_torques_are_saturated_and_flagged():
    sim = PlantSimulator(perfect_plant())
    clipped = sim.step([20.0, -1.0, -30.0, 0.0])
    np.testing.assert_array_equal(clipped, [True, False, True, False])
    np.testing.assert_array_equal(sim.read().efforts, [15.0, -1.0, -15.0, 0.0])


def test_failed_drive_delivers_no_torque_from_its_time():
    plant = generate_plant(seed=1, faults=(DriveFault(drive=2, time=0.01),))
    sim = PlantSimulator(plant)
    for _ in range(8):
        sim.step([0.1, 0.1, 0.1, 0.1])
    assert sim.read().efforts[2] == 0.0
    sim.reset()
    sim.step([0.1, 0.1, 0.1, 0.1])
    assert sim.read().efforts[2] == 0.1


def test_differenced_velocity_is_the_difference_of_readings():
    sim = PlantSimulator(generate_plant(seed=1, velocity_source="differenced"), initial_velocity=[0.1, 0.0, 0.5])
    before = sim.read().positions
    sim.step(np.zeros(4))
    now = sim.read()
    np.testing.assert_allclose(now.velocities, (now.positions - before) / sim.period, rtol=1e-12)
    true_sim = PlantSimulator(generate_plant(seed=1), initial_velocity=[0.1, 0.0, 0.5])
    true_sim.step(np.zeros(4))
    np.testing.assert_allclose(now.velocities, true_sim.read().velocities, atol=0.02)


def test_leaving_the_workspace_is_an_error_not_nan():
    sim = PlantSimulator(perfect_plant(), initial_velocity=[3.0, 0.0, 0.0])
    with pytest.raises(PlantError, match="left the workspace"):
        for _ in range(500):
            sim.step(np.zeros(4))


def test_reset_restores_pose_time_and_counters():
    sim = PlantSimulator(perfect_plant(), initial_pose=[0.01, 0.0, 0.0])
    for _ in range(10):
        sim.step([1.0, 0.0, 0.0, 0.0])
    sim.reset([0.02, 0.01, 0.1])
    assert sim.time == 0.0 and sim.step_index == 0 and sim.torque_work == 0.0
    np.testing.assert_array_equal(sim.pose, [0.02, 0.01, 0.1])
