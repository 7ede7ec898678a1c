"""The planner node survives any input: malformed path requests and parameter sets thrown at
a running node (in-process, its own context and domain) are refused with a reason and
counted; the running trajectory stays, diagnostics keep coming, a good request afterwards
is planned.
"""
import math

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory

from crosshead_model.plant import load_plant
from crosshead_planner import planner_node as planner_node_module
from crosshead_planner.planner_node import PlannerNode
from ros_helpers import executor_for, spin_until

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _pose(x, y, z=0.0, q=(0.0, 0.0, 0.0, 1.0)):
    p = PoseStamped()
    p.pose.position.x, p.pose.position.y, p.pose.position.z = float(x), float(y), float(z)
    o = p.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return p


def _request(*poses):
    msg = PathMsg()
    msg.poses = list(poses)
    return msg


class Probe:
    def __init__(self, context):
        self.node = rclpy.create_node("probe", context=context)
        self.trajectories, self.diagnostics = [], []
        self.node.create_subscription(JointTrajectory, "trajectory", self.trajectories.append, LATCHED)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 50)
        self.requests = self.node.create_publisher(PathMsg, "path_request", 10)


@pytest.fixture
def graph(ros_context):
    planner = PlannerNode(context=ros_context, parameter_overrides=[
        Parameter("scenario", value="square"), Parameter("diagnostics_period", value=0.1)])
    probe = Probe(ros_context)
    with executor_for(ros_context, planner, probe.node) as executor:
        assert spin_until(executor, lambda: probe.trajectories and probe.requests.get_subscription_count() > 0,
                          timeout_sec=10.0)
        yield planner, probe, executor


def test_malformed_path_requests_are_refused_and_the_trajectory_stays(graph):
    planner, probe, executor = graph
    before = planner.result
    bad = [
        (_request(), "no poses"),
        (_request(_pose(math.nan, 0.0)), "pose 0 must be finite"),
        (_request(_pose(0.0, -math.inf)), "pose 0 must be finite"),
        (_request(_pose(1e308, 1e308)), "position must be within +-10 m"),
        (_request(_pose(-1e308, 0.0)), "position must be within +-10 m"),
        (_request(_pose(0.01, 0.0, 1e308)), "position must be within +-10 m"),
        (_request(_pose(50.0, 0.0)), "position must be within +-10 m, got [50.0, 0.0, 0.0]"),
        (_request(_pose(0.01, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0))),
         "must be a unit quaternion (norm within 0.001 of 1), got norm 0 "),
        (_request(_pose(0.01, 0.0, 0.0, (0.0, 0.0, 0.0, 3.0))), "got norm 3 "),
        (_request(_pose(0.01, 0.0, 0.0, (0.0, 0.0, 1e308, 1.0))), "must be a unit quaternion"),
        (_request(_pose(0.01, 0.0, 0.0, (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))), "must be a rotation about z"),
        (_request(*[_pose(0.01 * (k % 5), 0.0) for k in range(10_000)]), "10000 poses, more than the limit of 100"),
    ]
    for refused, (msg, words) in enumerate(bad, start=1):
        probe.requests.publish(msg)
        assert spin_until(executor, lambda n=refused: planner.counters["requests_refused"] == n,
                          timeout_sec=10.0), words
        assert words in planner.last_refusal, (words, planner.last_refusal)
        assert planner.result is before
    assert planner.counters["malformed_messages"] == len(bad)
    assert planner.guard.count == 0
    # diagnostics say so (once the burst of statuses has arrived) and keep coming; nothing new
    # went out on the trajectory topic
    def latest():
        status = [s for d in probe.diagnostics for s in d.status if s.name == "planner_node: planner"][-1]
        return status, {kv.key: kv.value for kv in status.values}
    assert spin_until(executor, lambda: latest()[1]["malformed_messages"] == str(len(bad)), timeout_sec=5.0)
    seen = len(probe.diagnostics)
    assert spin_until(executor, lambda: len(probe.diagnostics) > seen + 2, timeout_sec=5.0)
    status, values = latest()
    assert values["malformed_messages"] == str(len(bad)) and "refused" in status.message
    assert values["requests_refused"] == str(len(bad)) and values["internal_errors"] == "0"
    assert len(probe.trajectories) == 1
    # and it still plans
    probe.requests.publish(_request(_pose(0.03, 0.0), _pose(0.03, 0.03)))
    assert spin_until(executor, lambda: len(probe.trajectories) == 2, timeout_sec=10.0)
    assert planner.counters["requests_accepted"] == 1


def test_a_plan_beyond_max_knots_is_refused(graph):
    planner, probe, executor = graph
    assert planner.set_parameters([Parameter("request_hold", value=3600.0)])[0].successful
    probe.requests.publish(_request(_pose(0.03, 0.0)))
    assert spin_until(executor, lambda: planner.counters["requests_refused"] == 1, timeout_sec=10.0)
    assert "more than the limit of 200000 knots (parameter max_knots)" in planner.last_refusal
    assert planner.counters["malformed_messages"] == 0 and len(probe.trajectories) == 1


def _bad_values(spec):
    d = spec.default
    if isinstance(d, bool):
        return ["true", 1, 0.0]
    if isinstance(d, int):
        return [float(d), "3", True, [d], int(spec.low) - 1, int(spec.high) + 1]
    if isinstance(d, float):
        return ["0.1", 1, False, [d], math.nan, math.inf, spec.low - 1.0, spec.high * 10.0 + 1.0]
    if isinstance(d, str):
        return [1.0, True, [d]]
    return ["x", 1.0, [1] * len(d), d[:-1], d + [0.0], [math.nan] + d[1:], [math.inf] + d[1:], [1e308] + d[1:]]


def test_every_parameter_refuses_wrong_types_and_ranges_alone_and_in_a_batch(graph):
    planner, probe, executor = graph
    before = {name: planner.get_parameter(name).value for name in planner.specs}
    model = planner.model
    refused = 0
    for name, spec in planner.specs.items():
        for value in _bad_values(spec) + ([spec.default] if spec.read_only else []):
            result = planner.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and f"'{name}'" in result.reason or (
                name.startswith("geometry.") and "home pose is unreachable" in result.reason), (name, value, result)
            batch = planner.set_parameters_atomically([Parameter("blend_radius", value=0.01),
                                                       Parameter(name, value=value)])
            assert not batch.successful, (name, value)
            refused += 2
    too_small = planner.set_parameters([Parameter("v_max", value=1e-300)])[0]
    assert not too_small.successful and "at least 0.001" in too_small.reason
    refused += 1
    after = {name: planner.get_parameter(name).value for name in planner.specs}
    for name in before:
        assert list(np.atleast_1d(after[name])) == list(np.atleast_1d(before[name])), name
    assert planner.model is model and planner.values["blend_radius"] == 0.02
    assert planner.counters["parameter_updates_refused"] == refused
    assert planner.guard.count == 0
    probe.requests.publish(_request(_pose(0.03, 0.0)))
    assert spin_until(executor, lambda: len(probe.trajectories) == 2, timeout_sec=10.0)


def test_geometry_with_an_apply_time_is_used_for_the_next_plan(graph):
    planner, probe, executor = graph
    new = load_plant().model.geometry
    params = [Parameter(k, value=v) for k, v in new.to_parameters().items()]
    result = planner.set_parameters_atomically(params + [Parameter("geometry_apply_time", value=12.5)])
    assert result.successful
    np.testing.assert_array_equal(planner.model.geometry.to_vector(), new.to_vector())
    assert planner.get_parameter("geometry_apply_time").value == 12.5
    refused = planner.set_parameters([Parameter("geometry_apply_time", value=-1.0)])[0]
    assert not refused.successful and "'geometry_apply_time'" in refused.reason


def test_an_unforeseen_exception_is_counted_and_does_not_end_the_node(graph, monkeypatch):
    planner, probe, executor = graph

    def broken(*args, **kwargs):
        raise RuntimeError("simulated defect")
    monkeypatch.setattr(planner_node_module, "plan_continuation", broken)
    probe.requests.publish(_request(_pose(0.03, 0.0)))
    assert spin_until(executor, lambda: planner.guard.count == 1, timeout_sec=10.0)
    # counted on /diagnostics too
    assert spin_until(executor, lambda: any(kv.key == "internal_errors" and kv.value == "1"
                                            for d in probe.diagnostics[-3:] for s in d.status
                                            if s.name == "planner_node: planner" for kv in s.values),
                      timeout_sec=5.0)
    monkeypatch.undo()
    probe.requests.publish(_request(_pose(0.03, 0.0)))
    assert spin_until(executor, lambda: len(probe.trajectories) == 2, timeout_sec=10.0)
