"""geometry_apply_time: a geometry set with an apply time is swapped in at the first state
stamped at or after it, whatever the wall-clock moment the set_parameters_atomically call
arrives; a call that arrives after its apply time swaps at the next step and is counted.

The controller node runs in-process against the plant simulator (stepped by the probe, one
state per command, as the lockstep sim does), holding home with the nominal model; the
calibration node's call is made between two states at a chosen step.
"""
import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from crosshead_controller.controller_node import ControllerNode
from crosshead_model.geometry import DRIVE_NAMES, load_robot
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from ros_helpers import executor_for, next_domain_id, ros_context, spin_until

PLANT = load_plant()
NEW = PLANT.model.geometry          # the true geometry, as a calibration would find it
STEPS = 90
TS_NS = 2_000_000


def _state(k, reading):
    msg = JointState()
    ns = k * TS_NS
    msg.header.stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
    msg.name = list(DRIVE_NAMES)
    msg.position = [float(v) for v in reading.positions]
    msg.velocity = [float(v) for v in reading.velocities]
    return msg


def _geometry_call(apply_time=None, geometry=NEW, pause=0.0):
    params = [Parameter(k, value=v) for k, v in geometry.to_parameters().items()]
    if apply_time is not None:
        params.append(Parameter("geometry_apply_time", value=float(apply_time)))

    def call(node):
        time.sleep(pause)               # wall time passes; sim time does not
        return node.set_parameters_atomically(params)
    return call


def _run(calls):
    """Closed loop of STEPS states; ``calls`` maps a step to a call made before that state.

    Returns the commands (STEPS, 4), per step whether the controller's model has the new
    geometry, the call results and the node's diagnostics values.
    """
    results = {}
    with ros_context(next_domain_id()) as ctx:
        node = ControllerNode(context=ctx)
        probe = rclpy.create_node("probe", context=ctx)
        commands = []
        probe.create_subscription(JointState, "drive_commands", commands.append, 50)
        states = probe.create_publisher(JointState, "joint_states", 50)
        swapped = []
        with executor_for(ctx, node, probe) as executor:
            assert spin_until(executor, lambda: states.get_subscription_count() > 0
                              and probe.count_publishers("drive_commands") > 0, timeout_sec=10.0)
            sim = PlantSimulator(PLANT, period=TS_NS * 1e-9)
            for k in range(STEPS):
                if k in calls:
                    results[k] = calls[k](node)
                states.publish(_state(k, sim.read()))
                assert spin_until(executor, lambda: len(commands) > k, timeout_sec=5.0)
                swapped.append(bool(np.array_equal(node.controller.model.geometry.to_vector(), NEW.to_vector())))
                sim.step(np.asarray(commands[k].effort))
            values = {kv.key: kv.value for kv in node.diagnostics_status().values}
    return np.array([c.effort for c in commands]), np.array(swapped), results, values


def test_the_swap_happens_at_the_apply_time_whatever_the_call_time():
    # apply time 0.1 s = step 50; the call arrives 0.1 s ahead (step 0) or at step 40 after a
    # wall-clock pause: the swap is at step 50 both times and the runs are identical
    early, swapped_early, res_early, diag_early = _run({0: _geometry_call(0.1)})
    late, swapped_late, res_late, _ = _run({40: _geometry_call(0.1, pause=0.3)})
    never, swapped_never, _, _ = _run({})
    assert res_early[0].successful and res_late[40].successful
    expected = np.arange(STEPS) >= 50
    np.testing.assert_array_equal(swapped_early, expected)
    np.testing.assert_array_equal(swapped_late, expected)
    assert not swapped_never.any()
    np.testing.assert_array_equal(early, late)                  # bitwise: deterministic
    np.testing.assert_array_equal(early[:50], never[:50])        # nothing changed before
    assert np.max(np.abs(early[50:] - never[50:])) > 1e-6      # the new model acts from there
    # bumpless: the step at the swap does not jump more than the steps around it
    assert np.max(np.abs(early[50] - early[49])) < 0.1
    assert diag_early["late_geometry_applies"] == "0"


def test_a_pending_geometry_is_replaced_by_a_newer_one():
    nominal = load_robot().geometry
    # at step 0 ask for NEW at 0.1 s, at step 20 for NEW again at 0.14 s (step 70):
    # only the second request stands
    _, swapped, res, diag = _run({0: _geometry_call(0.1), 20: _geometry_call(0.14)})
    assert res[0].successful and res[20].successful
    np.testing.assert_array_equal(swapped, np.arange(STEPS) >= 70)
    # and a request back to the nominal geometry replaces a pending one too
    _, swapped, _, _ = _run({0: _geometry_call(0.1), 20: _geometry_call(0.0, geometry=nominal)})
    assert not swapped.any()
    assert diag["pending_geometry_apply_time"] == ""


def test_a_geometry_that_arrives_after_its_apply_time_is_swapped_at_once_and_counted():
    _, swapped, res, diag = _run({60: _geometry_call(0.1)})     # step 60 is t = 0.12 s
    assert res[60].successful
    np.testing.assert_array_equal(swapped, np.arange(STEPS) >= 60)
    assert diag["late_geometry_applies"] == "1"
    assert "after its apply time" in diag["last_message"] and "not reproducible" in diag["last_message"]


def test_without_an_apply_time_the_swap_is_at_the_next_step():
    _, swapped, res, diag = _run({30: _geometry_call(None)})
    assert res[30].successful
    np.testing.assert_array_equal(swapped, np.arange(STEPS) >= 30)
    assert diag["late_geometry_applies"] == "0"


def test_an_invalid_geometry_with_an_apply_time_is_refused_at_once():
    bad = NEW.to_parameters()
    bad["geometry.base_x"] = [-2.0, 0.35, 0.35, -0.35]          # home unreachable

    def call(node):
        params = [Parameter(k, value=v) for k, v in bad.items()] + [Parameter("geometry_apply_time", value=0.1)]
        return node.set_parameters_atomically(params)
    _, swapped, res, diag = _run({10: call})
    assert not res[10].successful and "home pose is unreachable" in res[10].reason
    assert not swapped.any()
    assert diag["refused_parameters"] == "1" and diag["pending_geometry_apply_time"] == ""
