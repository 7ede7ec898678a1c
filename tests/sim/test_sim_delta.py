"""The drive node with the Delta 3-PRS: its drive names, poses in x, y, z, its home pose, its
markers, and brakes that hold the platform while the drives are disabled (a vertical axis with
zero force falls)."""
import numpy as np
import pytest
from rclpy.parameter import Parameter
from test_sim_node import Probe, unique_states

import ros_helpers
from crosshead_model.delta_3prs import DELTA_3PRS
from crosshead_sim.backend import BackendError, BackendSettings, SimulatedBackend
from crosshead_sim.sim_node import SimNode, StartupError
from crosshead_sim.torque_driver import TorqueDriver
from ros_helpers import executor_for, spin_until

SLIDERS = ["slider_1", "slider_2", "slider_3"]


@pytest.fixture
def ctx():
    with ros_helpers.ros_context(ros_helpers.next_domain_id()) as context:
        yield context


def _static_forces(model, pose):
    """The forces that hold the platform at rest at ``pose`` (inverse dynamics, friction at rest 0)."""
    return DELTA_3PRS.inverse_dynamics(model, pose, np.zeros(3), np.zeros(3))


def test_simulated_backend_brakes_hold_the_delta_while_disabled():
    backend = SimulatedBackend()
    backend.configure(BackendSettings(mechanism="delta_3prs"))
    assert backend.joint_names == tuple(SLIDERS)
    home = backend.ground_truth()[0].copy()
    np.testing.assert_array_equal(home, [0.0, 0.0, 0.10])
    for k in range(200):                        # 0.4 s disabled: zero force, the brakes hold
        backend.write(k * 0.002, 0.002, np.zeros(3))
    np.testing.assert_array_equal(backend.ground_truth()[0], home)
    backend.activate()                          # enabled with zero force: the platform falls
    for k in range(50):
        backend.write(0.4 + k * 0.002, 0.002, np.zeros(3))
    pose, velocity = backend.ground_truth()
    assert pose[2] < home[2] - 1e-3 and velocity[2] < 0.0
    backend.deactivate()                        # disabled again: held where it is
    held = backend.ground_truth()[0].copy()
    for k in range(50):
        backend.write(0.5 + k * 0.002, 0.002, np.zeros(3))
    np.testing.assert_array_equal(backend.ground_truth()[0], held)


def test_simulated_backend_holds_the_delta_with_its_static_forces():
    backend = SimulatedBackend()
    backend.configure(BackendSettings(mechanism="delta_3prs"))
    backend.activate()
    model = backend.plant.model
    pose = backend.ground_truth()[0].copy()
    forces = _static_forces(model, pose)
    np.testing.assert_allclose(forces, 8.175, atol=0.02)     # the plant's own masses, near the centre
    for k in range(250):
        backend.write(k * 0.002, 0.002, forces)
    np.testing.assert_allclose(backend.ground_truth()[0], pose, atol=1e-9)


def test_a_pose_of_the_wrong_size_or_outside_the_strokes_is_refused():
    backend = SimulatedBackend()
    with pytest.raises(BackendError, match=r"must be 3 finite numbers \[x m, y m, z m\]"):
        backend.configure(BackendSettings(mechanism="delta_3prs", initial_pose=(0.0, 0.0, 0.1, 0.0)))
    with pytest.raises(BackendError, match="unreachable"):
        backend.configure(BackendSettings(mechanism="delta_3prs", initial_pose=(0.0, 0.0, 0.5)))


def test_the_sim_node_publishes_the_delta_and_refuses_a_crosshead_pose_size(ctx):
    sim = SimNode(context=ctx, parameter_overrides=[Parameter("mechanism", value="delta_3prs"),
                                                    Parameter("command_timeout", value=0.05),
                                                    Parameter("diagnostics_period", value=60.0)])
    probe = Probe(ctx)
    driver = TorqueDriver(lambda t: np.full(3, 8.175), kp=0.0, kd=0.0, max_steps=20, names=SLIDERS, context=ctx)
    with executor_for(ctx, sim, probe, driver) as ex:
        assert spin_until(ex, lambda: sim.step >= 20 and len(unique_states(probe.states)) >= 21 and probe.poses,
                          15.0)
        states = unique_states(probe.states)
        assert list(states[0].name) == SLIDERS
        assert sim.values["initial_pose"] == [0.0, 0.0, 0.10]      # the mechanism's home
        pose = probe.poses[0].pose
        assert (pose.position.x, pose.position.y, pose.position.z) == pytest.approx((0.0, 0.0, 0.10), abs=1e-12)
        assert pose.orientation.w == 1.0
    with pytest.raises(StartupError, match="initial_pose.*it must have 3 entries"):
        SimNode(context=ctx, parameter_overrides=[Parameter("mechanism", value="delta_3prs"),
                                                  Parameter("initial_pose", value=[0.0, 0.0, 0.1, 0.0])])
    with pytest.raises(StartupError, match="plant file describes mechanism 'crosshead', not 'delta_3prs'"):
        from importlib import resources
        crosshead_plant = str(resources.files("crosshead_model").joinpath("config/default_plant.yaml"))
        SimNode(context=ctx, parameter_overrides=[Parameter("mechanism", value="delta_3prs"),
                                                  Parameter("plant_file", value=crosshead_plant)])
