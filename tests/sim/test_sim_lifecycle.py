"""The sim node as a managed drive node: the standard lifecycle services, what each state
means for the drives (unconfigured: no backend; inactive: zero torque; active: the loop),
and error processing with zero torque first."""
import time

import numpy as np
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableStates, GetState
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from crosshead_ros.conversions import stamp_to_ns
from crosshead_sim.sim_node import FAULTED, INACTIVE, RUNNING, SimNode
from ros_helpers import executor_for, spin_until

NAMES = ["drive_1", "drive_2", "drive_3", "drive_4"]


class Bringup(Node):
    """Drives the sim's lifecycle through its services and answers states like a controller."""

    def __init__(self, ctx, torque=0.0):
        super().__init__("bringup", context=ctx)
        self.torque = torque
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.stamps = []
        self.create_subscription(JointState, "joint_states", self._on_state, qos)
        self.commands = self.create_publisher(JointState, "drive_commands", qos)
        self.change = self.create_client(ChangeState, "/sim_node/change_state")
        self.get = self.create_client(GetState, "/sim_node/get_state")
        self.available = self.create_client(GetAvailableStates, "/sim_node/get_available_states")

    def _on_state(self, msg):
        self.stamps.append(stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec))
        cmd = JointState(name=NAMES, effort=[self.torque] * 4)
        cmd.header.stamp = msg.header.stamp
        self.commands.publish(cmd)

    def call(self, ex, client, request):
        assert spin_until(ex, client.service_is_ready, 10.0)
        future = client.call_async(request)
        assert spin_until(ex, future.done, 10.0)
        return future.result()

    def transition(self, ex, transition_id):
        return self.call(ex, self.change, ChangeState.Request(transition=Transition(id=transition_id))).success

    def state(self, ex):
        return self.call(ex, self.get, GetState.Request()).current_state.label


def _spin_for(ex, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)


def _sim(ctx, **params):
    params = {"autostart": False, "command_timeout": 0.05, "diagnostics_period": 60.0, "publish_markers": False,
              **params}
    return SimNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def test_a_bringup_configures_activates_and_deactivates_the_drives_through_the_services(ros_context):
    sim = _sim(ros_context)
    bringup = Bringup(ros_context, torque=0.2)
    with executor_for(ros_context, sim, bringup) as ex:
        assert bringup.state(ex) == "unconfigured" and sim.backend is None
        labels = {s.label for s in bringup.call(ex, bringup.available, GetAvailableStates.Request()).available_states}
        assert {"unconfigured", "inactive", "active", "finalized"} <= labels
        assert bringup.transition(ex, Transition.TRANSITION_CONFIGURE)
        assert bringup.state(ex) == "inactive" and sim.backend is not None and sim.state == INACTIVE
        _spin_for(ex, 0.3)
        assert bringup.stamps == []                      # lockstep: time stands still, nothing new to say
        assert bringup.transition(ex, Transition.TRANSITION_ACTIVATE)
        assert spin_until(ex, lambda: len(set(bringup.stamps)) >= 50, 10.0)
        assert sim.state == RUNNING and bringup.state(ex) == "active"
        assert bringup.transition(ex, Transition.TRANSITION_DEACTIVATE)
        step = sim.step
        _spin_for(ex, 0.3)
        assert sim.step == step and sim.state == INACTIVE    # no steps while inactive
        assert not sim.backend._active                       # disabled: a command delivers no torque
        assert bringup.transition(ex, Transition.TRANSITION_ACTIVATE)
        assert spin_until(ex, lambda: sim.step >= step + 20, 10.0)   # on from where it stopped
        assert sorted(set(bringup.stamps)) == [k * sim.period_ns for k in range(len(set(bringup.stamps)))]


def test_free_run_publishes_states_with_zero_torque_while_inactive(ros_context):
    sim = _sim(ros_context, mode="free_run")
    bringup = Bringup(ros_context, torque=3.0)
    with executor_for(ros_context, sim, bringup) as ex:
        assert bringup.transition(ex, Transition.TRANSITION_CONFIGURE)
        assert spin_until(ex, lambda: len(bringup.stamps) >= 20, 10.0)    # readings go on
        positions = sim.backend.read(sim.step * sim.period, sim.period)[0]
        _spin_for(ex, 0.2)
        # commands of 3 N m came all along, but the drives are disabled: the arms stay put
        np.testing.assert_allclose(sim.backend.read(sim.step * sim.period, sim.period)[0], positions, atol=1e-9)
        assert sim.dropped["not_running"] > 0


def test_a_fault_goes_through_error_processing_with_zero_torque_first(ros_context):
    # a torque that drives the plant out of its workspace makes the backend fail
    sim = _sim(ros_context, autostart=True)
    bringup = Bringup(ros_context, torque=15.0)
    with executor_for(ros_context, sim, bringup) as ex:
        assert spin_until(ex, lambda: sim.state == FAULTED, 20.0)
        assert "left the workspace" in sim.fault_message
        assert bringup.state(ex) == "unconfigured" and sim.backend is None      # drives disabled, dropped
        stamps = len(bringup.stamps)
        _spin_for(ex, 0.2)
        assert len(bringup.stamps) == stamps                                   # no more states
