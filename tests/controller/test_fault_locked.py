"""A locked drive (plant fault ``locked``: the motor off, a brake holding the arm) in closed loop.

The locked leg leaves the platform two degrees of freedom, so the controller cannot follow a
three-DOF path with the other drives. The monitor names the drive ``locked`` (its reading
stands still where the reference moves it, once the drive test has named the drive) and the
controller stops: the reference becomes a stop from the estimated pose and velocity within
a share of the torque limit, the locked drive commanded zero, the other three hold the pose
it reaches; trajectories are refused until the faults are cleared. A torque loss stays a
torque loss, also where the drives left cannot follow the reference (the reading then
follows the model's free drive, not the reference).
"""
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.parameter import Parameter

from crosshead_bringup.harness import run
from crosshead_controller.controller import Controller, ControllerSettings
from crosshead_controller.controller_node import ControllerNode
from crosshead_controller.errors import InputError
from crosshead_model.mechanism import get_mechanism
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario
from crosshead_ros.conversions import trajectory_to_msg
from ros_helpers import joint_state_msg, next_domain_id, ros_context

LIMIT = 15.0                # the robot file's effort limit [N m]


@pytest.fixture(scope="module")
def stadium():
    return plan_scenario("stadium", period=0.002, start_time=0.2).trajectory


def _run(stadium, kind, drive, time, strategy, duration):
    plant = load_plant(faults=[{"kind": kind, "drive": drive + 1, "time": time}])
    settings = ControllerSettings(strategy=strategy)
    ctrl = Controller(plant.nominal, settings)
    return ctrl, run(plant, stadium, settings, controller=ctrl, duration=duration)


@pytest.mark.parametrize(("drive", "time", "strategy"), [(1, 1.0, "idc"), (2, 2.0, "gpc"), (3, 1.0, "idc")])
def test_a_locked_drive_is_declared_locked_and_the_platform_stops_and_holds(stadium, drive, time, strategy):
    ctrl, result = _run(stadium, "locked", drive, time, strategy, time + 0.8)
    assert result.error is None and set(result.status) == {"ok"}
    faults = ctrl.faults
    assert {f.drive for f in faults} == {drive}
    lock = faults[-1]
    assert (lock.kind, lock.source) == ("locked", "stillness")
    assert "locked" in lock.message and "controlled stop, holding" in lock.message
    # named within 50 ms of the lock (measured 26-48 ms on stadium; the drive test names
    # the drive, its still reading tells the lock)
    assert time < lock.time <= time + 0.05
    after = result.t >= lock.time - 1e-9
    assert np.all(result.torques[after, drive] == 0.0)
    # the stop: the platform slides along the set the locked leg allows at up to ~0.3 m/s
    # when it is named; decelerating within 40 % of the limit takes 20-40 ms, i.e. 3-6 mm,
    # plus the feedback's settling (measured: at most 7.7 mm over eight drives and times)
    pose = result.pose[after]
    moved = np.hypot(*(pose[:, :2] - pose[0, :2]).T)
    assert moved.max() <= 0.010
    lower, upper = ctrl.settings.workspace_lower, ctrl.settings.workspace_upper
    assert np.all((result.pose >= lower) & (result.pose <= upper))
    # within the torque limits: the stop plans 40 % of them, the feedback adds (measured
    # 3.8-7.3 N m, 12.2 N m where the brake had slipped under the pushing drives before the
    # declaration); the hold asks little (the held pose is on the locked leg's set at the
    # angle read at the declaration, brake deflection included: measured <= 0.7 N m)
    assert np.abs(result.torques[after]).max() <= 0.6 * LIMIT
    assert np.abs(result.torques[result.t >= result.t[-1] - 0.3]).max() <= 0.1 * LIMIT
    # it holds: the last 0.3 s still to 20 um, the estimate at the held pose to 0.5 mm (the
    # true pose differs from the estimate by the nominal model's error, the kinematic floor)
    held = ctrl.locked_stop.positions[-1]
    hold = result.t >= result.t[-1] - 0.3
    assert np.ptp(result.pose[hold, :2], axis=0).max() <= 20e-6
    assert np.hypot(*(result.estimated_pose[-1, :2] - held[:2])) <= 0.5e-3
    assert np.hypot(*(result.pose[-1, :2] - held[:2])) <= 1.0e-3


def test_trajectories_are_not_followed_after_a_lock_until_the_faults_are_cleared(stadium):
    ctrl, result = _run(stadium, "locked", 1, 1.0, "idc", 1.3)
    assert ctrl.locked_stop is not None
    with pytest.raises(InputError, match="not followed: holding after a locked drive"):
        ctrl.set_trajectory(stadium)
    assert ctrl.counters["trajectories_not_followed"] == 1
    ctrl.clear_faults()
    assert ctrl.locked_stop is None and ctrl.faults == []
    ctrl.set_trajectory(stadium)        # taken again


@pytest.mark.parametrize("strategy", ["idc", "gpc"])
def test_a_torque_loss_is_not_declared_locked(stadium, strategy):
    ctrl, result = _run(stadium, "torque_loss", 1, 1.0, strategy, 1.6)
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive) == ("torque_loss", 1)
    assert ctrl.locked_stop is None
    assert not ctrl.monitor.locked_drives.any()


@pytest.fixture(scope="module")
def stadium_fast():
    return plan_scenario("stadium_fast", period=0.002, start_time=0.2).trajectory


@pytest.mark.parametrize(("drive", "time", "strategy"), [(3, 0.8, "idc"), (3, 0.8, "gpc"), (1, 1.0, "idc"),
                                                         (2, 1.2, "gpc"), (0, 0.8, "gpc")])
def test_a_torque_loss_while_the_drives_left_saturate_is_not_declared_locked(stadium_fast, drive, time, strategy):
    # stadium_fast asks more than three drives give: after the loss the platform lags the
    # reference, so the free drive's reading moves far less than the reference's angle, but
    # as the model moves a free drive under the commands sent; a braked arm would not move
    ctrl, result = _run(stadium_fast, "torque_loss", drive, time, strategy, time + 0.3)
    assert result.error is None
    (fault,) = ctrl.faults
    assert (fault.kind, fault.drive) == ("torque_loss", drive)
    assert time < fault.time <= time + 0.02
    assert ctrl.locked_stop is None
    assert not ctrl.monitor.locked_drives.any()
    assert ctrl.monitor._lock_watch is None            # the reading followed the free drive: watch over


# -- the node ---------------------------------------------------------------------------------------
@pytest.fixture
def ctx():
    with ros_context(next_domain_id()) as context:
        yield context


def test_the_node_reports_the_lock_holds_and_refuses_trajectories_until_configured(ctx, stadium):
    node = ControllerNode(context=ctx, parameter_overrides=[Parameter("diagnostics_period", value=10.0)])
    try:
        node.controller.set_trajectory(stadium)
        plant = load_plant(faults=[{"kind": "locked", "drive": 2, "time": 1.0}])
        sim = get_mechanism("crosshead").create_plant_simulator(plant, period=0.002,
                                                                initial_pose=stadium.positions[0])
        for k in range(650):
            reading = sim.read()
            node._on_joint_state(joint_state_msg(k * 0.002, reading))
            sim.step(np.array(node._command.effort))
        statuses = node.drive_statuses()
        assert [s.level for s in statuses] == [DiagnosticStatus.OK, DiagnosticStatus.ERROR,
                                               DiagnosticStatus.OK, DiagnosticStatus.OK]
        values = {kv.key: kv.value for kv in statuses[1].values}
        assert values["kind"] == "locked" and values["drive"] == "commanded zero"
        assert statuses[1].message.startswith("drive_2 locked at t = 1.0")
        assert "controlled stop, holding" in statuses[1].message
        main = node.diagnostics_status()
        assert main.level == DiagnosticStatus.ERROR and "controlled stop, holding" in main.message
        assert node.lifecycle_state == "active"
        # a trajectory now is dropped, counted and warned about
        node._on_trajectory(trajectory_to_msg(stadium))
        assert node.refused["trajectory"] == 1
        assert node.controller.counters["trajectories_not_followed"] == 1
        # configuring again clears the faults and the hold
        node.trigger_deactivate()
        node.trigger_cleanup()
        node.trigger_configure()
        assert node.controller.faults == [] and node.controller.locked_stop is None
    finally:
        node.destroy_node()
