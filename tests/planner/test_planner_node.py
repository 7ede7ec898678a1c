"""Planner node in-process: latched trajectory, path requests, parameters, diagnostics."""
import math
import re

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from crosshead_planner.planner_node import PlannerNode  # noqa: E402
from ros_helpers import executor_for, next_domain_id, ros_context, spin_until  # noqa: E402

# this module's domain ids (the planner's share of the suite's range)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture
def context():
    with ros_context(next_domain_id()) as ctx:
        yield ctx


def _planner(context, **params):
    overrides = [Parameter(k, value=v) for k, v in {"scenario": "square", **params}.items()]
    return PlannerNode(context=context, parameter_overrides=overrides)


class Probe:
    """A node that listens like a late controller and sends path requests."""

    def __init__(self, context):
        self.node = rclpy.create_node("probe", context=context)
        self.trajectories, self.paths, self.diagnostics = [], [], []
        self.node.create_subscription(JointTrajectory, "trajectory", self.trajectories.append, LATCHED)
        self.node.create_subscription(PathMsg, "planned_path", self.paths.append, LATCHED)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.requests = self.node.create_publisher(PathMsg, "path_request", 10)

    def request(self, waypoints):
        msg = PathMsg()
        for x, y, psi in waypoints:
            p = PoseStamped()
            p.pose.position.x, p.pose.position.y = float(x), float(y)
            p.pose.orientation.z, p.pose.orientation.w = math.sin(psi / 2), math.cos(psi / 2)
            msg.poses.append(p)
        self.requests.publish(msg)
        return msg

    def last_status(self):
        status = [s for d in self.diagnostics for s in d.status if "planner" in s.name]
        return status[-1], {kv.key: kv.value for kv in status[-1].values}


def _knots(msg):
    return np.array([p.positions for p in msg.points]), np.array([p.velocities for p in msg.points]), \
        np.array([p.accelerations for p in msg.points])


def test_late_subscriber_gets_the_trajectory(context):
    planner = _planner(context, start_time=1.25)
    with executor_for(context, planner) as executor:
        executor.spin_once(timeout_sec=0.1)
        probe = Probe(context)              # joins after the trajectory was published
        executor.add_node(probe.node)
        assert spin_until(executor, lambda: probe.trajectories and probe.paths, timeout_sec=10.0)
        msg = probe.trajectories[0]
        assert list(msg.joint_names) == ["x", "y", "psi"]
        assert msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 250_000_000
        result = planner.result
        assert len(msg.points) == result.trajectory.num_knots
        q, v, a = _knots(msg)
        np.testing.assert_array_equal(q, result.trajectory.positions)
        np.testing.assert_array_equal(v, result.trajectory.velocities)
        np.testing.assert_array_equal(a, result.trajectory.accelerations)
        t = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in msg.points]
        np.testing.assert_allclose(np.diff(t), 0.002, atol=1e-9)
        # the planned path is the square
        xy = np.array([[p.pose.position.x, p.pose.position.y] for p in probe.paths[0].poses])
        assert np.abs(xy).max() == pytest.approx(0.05, abs=1e-9)


@pytest.mark.parametrize("waypoints, words", [
    ([], "no poses"),
    ([(0.01, float("nan"), 0.0)], "must be finite"),
    ([(0.4, 0.0, 0.0)], "stretched|unreachable"),
    ([(0.0, 0.0, 1.5)], "singularity|ill-conditioned"),
    ([(-0.05, -0.05, 0.3)], "pure rotations"),      # the square ends at (-0.05, -0.05)
])
def test_bad_path_request_is_refused_and_the_trajectory_stays(context, waypoints, words):
    planner = _planner(context)
    with executor_for(context, planner) as executor:
        probe = Probe(context)
        executor.add_node(probe.node)
        assert spin_until(executor, lambda: probe.trajectories, timeout_sec=10.0)
        before = planner.result
        probe.request(waypoints)
        assert spin_until(executor, lambda: planner.counters["requests_refused"] == 1, timeout_sec=10.0)
        assert planner.result is before
        assert spin_until(executor, lambda: probe.diagnostics and "refused" in probe.last_status()[0].message,
                          timeout_sec=5.0)
        status, values = probe.last_status()
        assert status.level == status.WARN
        assert values["requests_refused"] == "1"
        assert re.search(words, values["last_refusal"]), values["last_refusal"]
        # nothing new on the trajectory topic
        executor.spin_once(timeout_sec=0.2)
        assert len(probe.trajectories) == 1


def test_good_path_request_starts_from_the_reference(context):
    planner = _planner(context)
    with executor_for(context, planner) as executor:
        probe = Probe(context)
        executor.add_node(probe.node)
        assert spin_until(executor, lambda: probe.trajectories, timeout_sec=10.0)
        old = planner.result.trajectory
        probe.request([(0.03, 0.0, 0.1), (0.03, 0.03, 0.0)])
        assert spin_until(executor, lambda: len(probe.trajectories) == 2, timeout_sec=10.0)
        msg = probe.trajectories[1]
        q, v, _ = _knots(msg)
        # the wall clock is far past the square's end: the new path starts where it rests
        np.testing.assert_allclose(q[0], old.positions[-1], atol=1e-15)
        assert np.all(v[0] == 0.0)
        np.testing.assert_allclose(q[-1], (0.03, 0.03, 0.0), atol=1e-12)
        start = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        now = planner.get_clock().now().nanoseconds * 1e-9
        assert 0.0 <= now - start < 5.0
        assert planner.counters["requests_accepted"] == 1


def test_geometry_update_accepted_and_refused(context):
    planner = _planner(context)
    try:
        before = planner.model
        refused = planner.set_parameters([Parameter("geometry.outer_length", value=[0.3, 0.3, 0.3])])[0]
        assert not refused.successful and "4 entries" in refused.reason
        assert planner.model is before
        far = planner.set_parameters([Parameter("geometry.base_x", value=[-2.0, 0.35, 0.35, -0.35])])[0]
        assert not far.successful and "home pose is unreachable" in far.reason
        new = [0.3001, 0.2999, 0.3, 0.3]
        ok = planner.set_parameters_atomically([
            Parameter("geometry.outer_length", value=new),
            Parameter("geometry.encoder_offset", value=[1e-3, 0.0, 0.0, 0.0])])
        assert ok.successful
        np.testing.assert_array_equal(planner.model.geometry.outer_length, new)
        assert planner.model.geometry.encoder_offset[0] == 1e-3
        # other parameters: ranges and cross-field rules
        bad_knot = planner.set_parameters([Parameter("knot_period", value=0.003)])[0]
        assert not bad_knot.successful and "multiple of period" in bad_knot.reason
        negative = planner.set_parameters([Parameter("v_max", value=-1.0)])[0]
        assert not negative.successful
        assert planner.set_parameters([Parameter("v_max", value=0.1)])[0].successful
        assert planner.counters["parameter_updates_refused"] >= 3
    finally:
        planner.destroy_node()


@pytest.mark.parametrize("params, words", [
    ({"scenario": "nope"}, "parameter 'scenario': unknown scenario 'nope' (expected one of stadium, "),
    ({"period": 0.0}, "parameter 'period': expected a double in 0.0001 .. 1.0, got 0.0"),
    ({"max_waypoints": 2.5}, "parameter 'max_waypoints': expected an integer in 1 .. 100000, got 2.5"),
    ({"robot_file": "/no/such/robot.yaml"}, "parameter 'robot_file': cannot read robot file /no/such/robot.yaml"),
    ({"geometry.base_x": [-2.0, 0.35, 0.35, -0.35]},
     "parameter 'geometry.*': with this geometry the home pose is unreachable"),
    ({"geometry.outer_length": [0.3, 0.3, 0.3]}, "parameter 'geometry.outer_length': expected a list of 4 doubles"),
    ({"max_knots": 10}, "parameter 'scenario': cannot plan 'square': the plan would last 2.872 s, 1437 knots"),
    ({"path_file": "/no/such/path.yaml"}, "parameter 'path_file': /no/such/path.yaml: cannot read the path file"),
])
def test_a_node_that_cannot_plan_its_job_does_not_start(context, params, words):
    from crosshead_ros.errors import StartupError

    with pytest.raises(StartupError) as refused:
        _planner(context, **params)
    assert words in str(refused.value)


def test_the_executable_refuses_a_bad_parameter_with_exit_code_2(ros_domain_id):
    import subprocess
    import sys
    from pathlib import Path

    from ros_helpers import ros_env

    exe = Path(sys.executable).parent / "planner_node"
    proc = subprocess.run([str(exe), "--ros-args", "-p", "period:=0.0"], capture_output=True, text=True,
                          timeout=60, env=ros_env(ros_domain_id))
    assert proc.returncode == 2, proc.stderr
    assert ("planner_node: cannot start: parameter 'period': expected a double in 0.0001 .. 1.0, got 0.0"
            in proc.stderr)
    assert "Traceback" not in proc.stderr


PRESETS = ["stadium", "stadium_fast", "paper", "calibration", "calibration_legacy", "circle", "square",
           "figure_eight", "hold"]


@pytest.mark.parametrize("name", PRESETS)
def test_the_published_trajectory_of_every_preset_carries_the_plan_exactly(context, name):
    """Field by field: the knots of the plan, times to the nanosecond, the start as the stamp."""
    from crosshead_planner.scenarios import plan_scenario, scenario_names

    assert sorted(PRESETS) == sorted(scenario_names())
    period = 0.01 if name == "paper" else 0.002
    planner = _planner(context, scenario=name, period=period, start_time=0.2)
    with executor_for(context, planner) as executor:
        probe = Probe(context)
        executor.add_node(probe.node)
        assert spin_until(executor, lambda: probe.trajectories, timeout_sec=10.0)
    msg = probe.trajectories[0]
    # the node plans what the ROS-free planner plans with the same settings
    trajectory = plan_scenario(name, period=period, start_time=0.2).trajectory
    assert msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 200_000_000
    assert msg.header.frame_id == "world" and list(msg.joint_names) == ["x", "y", "psi"]
    assert len(msg.points) == trajectory.num_knots
    q, v, a = _knots(msg)
    np.testing.assert_array_equal(q, trajectory.positions)
    np.testing.assert_array_equal(v, trajectory.velocities)
    np.testing.assert_array_equal(a, trajectory.accelerations)
    step_ns = int(round(trajectory.knot_period * 1e9))
    times_ns = [p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in msg.points]
    assert times_ns == [int(round(k * trajectory.knot_period * 1e9)) for k in range(trajectory.num_knots)]
    assert set(np.diff(times_ns)) <= {step_ns - 1, step_ns, step_ns + 1}
    assert all(len(p.effort) == 0 for p in msg.points)


def test_path_file_parameter(context, tmp_path):
    f = tmp_path / "line.yaml"
    f.write_text("segments:\n  - line: {to: [0.04, 0.0], psi: 0.1}\nhold: 0.2\n")
    planner = _planner(context, path_file=str(f), torque_fraction=0.5, knot_period=0.004)
    try:
        r = planner.result
        assert r is not None and r.trajectory.knot_period == 0.004 and r.torque_fraction == 0.5
        np.testing.assert_allclose(r.trajectory.positions[-1], (0.04, 0.0, 0.1), atol=1e-12)
    finally:
        planner.destroy_node()


def test_request_while_moving_on_sim_time_continues_the_reference(context):
    from rosgraph_msgs.msg import Clock

    planner = _planner(context, use_sim_time=True)
    with executor_for(context, planner) as executor:
        probe = Probe(context)
        executor.add_node(probe.node)
        clock = probe.node.create_publisher(Clock, "/clock", 10)
        assert spin_until(executor, lambda: probe.trajectories, timeout_sec=10.0)
        old = planner.result
        now = 0.5 * (old.rest_times[1] + old.rest_times[2]) + 0.0007    # on the square's first side
        ns = int(round(now * 1e9))
        stamp = Clock()
        stamp.clock.sec, stamp.clock.nanosec = ns // 10**9, ns % 10**9

        def clock_is_set():
            clock.publish(stamp)
            return planner.get_clock().now().nanoseconds == ns
        assert spin_until(executor, clock_is_set, timeout_sec=10.0)
        probe.request([(0.0, 0.0, 0.0)])
        assert spin_until(executor, lambda: len(probe.trajectories) == 2, timeout_sec=10.0)
        msg = probe.trajectories[1]
        start = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        h = old.trajectory.knot_period
        assert start <= now < start + h
        q, v, a = _knots(msg)
        k0 = int(round((start - old.trajectory.start_time) / h))
        assert np.abs(v[0]).max() > 0.01       # it was moving, and the new plan moves on
        np.testing.assert_array_equal(q[:10], old.trajectory.positions[k0:k0 + 10])
        np.testing.assert_array_equal(v[:10], old.trajectory.velocities[k0:k0 + 10])
        np.testing.assert_array_equal(a[:10], old.trajectory.accelerations[k0:k0 + 10])
        np.testing.assert_allclose(q[-1], (0.0, 0.0, 0.0), atol=1e-12)


def test_plans_after_a_geometry_update_use_it(context):
    from crosshead_planner.feasibility import MarginSettings, check_reachable

    planner = _planner(context)
    with executor_for(context, planner) as executor:
        probe = Probe(context)
        executor.add_node(probe.node)
        assert spin_until(executor, lambda: probe.trajectories, timeout_sec=10.0)
        old_model = planner.model
        assert planner.set_parameters([Parameter("geometry.outer_length", value=[0.28, 0.3, 0.3, 0.3])])[0].successful
        probe.request([(0.06, -0.05, 0.0)])
        assert spin_until(executor, lambda: len(probe.trajectories) == 2, timeout_sec=10.0), planner.last_refusal
        result = planner.result
        margins = MarginSettings()
        assert result.margins == check_reachable(result.path, planner.model, margins)
        assert result.margins != check_reachable(result.path, old_model, margins)
        # a shorter first arm cannot reach as far: a request the old geometry allowed is refused
        assert check_reachable(_line_path(result.path.end, (0.15, 0.15)), old_model, margins)
        probe.request([(0.15, 0.15, 0.0)])
        assert spin_until(executor, lambda: planner.counters["requests_refused"] == 1, timeout_sec=10.0)
        assert "leg 1" in planner.last_refusal


def _line_path(start, point):
    from crosshead_planner.planner import waypoint_path
    return waypoint_path(start, np.array([[point[0], point[1], 0.0]]), 0.0)
