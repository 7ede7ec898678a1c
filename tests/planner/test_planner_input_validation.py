"""The planner's ROS-free input validation, property-based (hypothesis) and by example.

path_request messages are built with the real nav_msgs classes. Properties: nothing but the
planner's own errors (``PlannerError``: ``InputError``, ``PathError``, ``LimitsError``,
``PlanningError``) is raised, every well-formed request is accepted as it is, and what is
accepted is finite and of the right shape.
"""
import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Path as PathMsg

from crosshead_model.geometry import load_robot
from crosshead_planner.errors import InputError, PathError, PlannerError, PlanningError
from crosshead_planner.messages import MAX_WAYPOINTS, waypoints_from_message
from crosshead_planner.parameters import (
    MIN_LIMIT,
    check_changes,
    limits_from_values,
    model_from_values,
    parameter_specs,
    settings_from_values,
)
from crosshead_planner.planner import MAX_KNOTS, PlannerSettings, plan_continuation, plan_path, waypoint_path
from crosshead_planner.scenarios import get_scenario
from crosshead_ros.conversions import MAX_POSITION, QUATERNION_TOLERANCE
from crosshead_ros.errors import InputError as MessageError

MODEL = load_robot()
SPECS = {s.name: s for s in parameter_specs(MODEL)}
DEFAULTS = {name: s.default for name, s in SPECS.items()}
SQUARE = get_scenario("square")
PROPERTY = settings(max_examples=150, deadline=None)

NASTY = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, 5e-324])
NUMBERS = st.one_of(NASTY, st.floats(allow_nan=True, allow_infinity=True), st.floats(-0.2, 0.2),
                    st.floats(-0.2, 0.2))


def _pose(x, y, z=0.0, q=(0.0, 0.0, 0.0, 1.0)):
    p = PoseStamped()
    p.pose.position.x, p.pose.position.y, p.pose.position.z = float(x), float(y), float(z)
    o = p.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return p


def _yaw(psi):
    return (0.0, 0.0, math.sin(psi / 2.0), math.cos(psi / 2.0))


def _path(poses):
    msg = PathMsg()
    msg.poses = list(poses)
    return msg


QUATERNION = st.one_of(st.floats(-3.0, 3.0).map(_yaw), st.floats(-3.0, 3.0).map(_yaw),
                       st.tuples(NUMBERS, NUMBERS, NUMBERS, NUMBERS),
                       st.sampled_from([(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 2.0), (0.1, 0.0, 0.0, 0.995)]))
POSE = st.builds(_pose, NUMBERS, NUMBERS, st.one_of(st.just(0.0), NUMBERS), QUATERNION)
CLEAN = st.floats(-0.2, 0.2)
GOOD_POSE = st.builds(_pose, CLEAN, CLEAN, st.just(0.0), st.floats(-3.0, 3.0).map(_yaw))
#: mostly near-valid requests (so that both outcomes occur), with every kind of damage
POSES = st.one_of(st.lists(POSE, max_size=5), st.lists(st.one_of(GOOD_POSE, GOOD_POSE, GOOD_POSE, POSE), max_size=5))


@given(poses=POSES)
@PROPERTY
def test_path_requests_are_refused_or_give_finite_waypoints_in_reach(poses):
    try:
        waypoints = waypoints_from_message(_path(poses))
    except InputError:
        return
    assert waypoints.shape == (len(poses), 3)
    assert np.all(np.isfinite(waypoints))
    assert np.all(np.abs(waypoints[:, :2]) <= MAX_POSITION)
    assert np.all(np.abs(waypoints[:, 2]) <= math.pi + 1e-12)


@given(points=st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-3.0, 3.0)),
                       min_size=1, max_size=MAX_WAYPOINTS))
@settings(max_examples=60, deadline=None)
def test_every_well_formed_path_request_is_accepted_as_sent(points):
    waypoints = waypoints_from_message(_path(_pose(x, y, 0.0, _yaw(psi)) for x, y, psi in points))
    np.testing.assert_allclose(waypoints, np.array(points), atol=1e-12)


@pytest.mark.parametrize("pose, reason, words", [
    (_pose(math.nan, 0.0), "not_finite", r"pose 1 must be finite, got position \[nan, 0.0, 0.0\]"),
    (_pose(0.0, math.inf), "not_finite", r"pose 1 must be finite, got position \[0.0, inf, 0.0\]"),
    # 1e308 would overflow the path arithmetic
    (_pose(1e308, 1e308), "out_of_range", r"pose 1 position must be within \+-10 m, got \[1e\+308"),
    (_pose(0.0, 0.0, -1e308), "out_of_range", r"pose 1 position must be within \+-10 m"),
    (_pose(0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0)), "bad_orientation", "must be a unit quaternion .* got norm 0 "),
    (_pose(0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 1.01)), "bad_orientation", "must be a unit quaternion .* got norm 1.01 "),
    (_pose(0.0, 0.0, 0.0, (0.0, 0.1, 0.0, math.sqrt(0.99))), "bad_orientation", "must be a rotation about z"),
])
def test_malformed_poses_are_refused_with_a_reason(pose, reason, words):
    with pytest.raises(InputError, match=words) as refused:
        waypoints_from_message(_path([_pose(0.01, 0.0), pose]))
    # the reason key of the shared pose check, and catchable as the plumbing's InputError
    assert refused.value.reason == reason
    assert isinstance(refused.value, MessageError) and isinstance(refused.value, PlannerError)


def test_an_empty_or_too_long_request_is_refused_with_its_reason():
    with pytest.raises(InputError, match="path_request has no poses") as refused:
        waypoints_from_message(_path([]))
    assert refused.value.reason == "no_poses"
    with pytest.raises(InputError, match="101 poses, more than the limit of 100") as refused:
        waypoints_from_message(_path([_pose(0.01, 0.0)] * 101))
    assert refused.value.reason == "too_many_poses"


def test_a_yaw_beyond_pi_is_read_as_the_same_rotation_within_pi():
    # q and -q are one rotation: psi = 3.5 rad comes out as 3.5 - 2 pi
    waypoints = waypoints_from_message(_path([_pose(0.01, 0.0, 0.0, _yaw(3.5))]))
    assert waypoints[0, 2] == pytest.approx(3.5 - 2.0 * math.pi, abs=1e-12)


def test_a_slightly_imperfect_quaternion_within_the_tolerance_is_accepted():
    tilt = 0.5 * QUATERNION_TOLERANCE
    q = np.array([tilt, 0.0, math.sin(0.2), math.cos(0.2)])
    waypoints = waypoints_from_message(_path([_pose(0.01, 0.0, 0.0, q * (1 + 0.5 * QUATERNION_TOLERANCE))]))
    assert waypoints[0, 2] == pytest.approx(0.4, abs=1e-9)


def test_the_pose_limit_is_checked_before_any_pose_is_read():
    msg = _path([_pose(0.01, 0.0)] * 10_000)
    with pytest.raises(InputError, match="10000 poses, more than the limit of 100 .parameter max_waypoints"):
        waypoints_from_message(msg)
    assert waypoints_from_message(msg, max_poses=10_000).shape == (10_000, 3)


POINT = st.one_of(st.tuples(CLEAN, CLEAN, CLEAN), st.tuples(CLEAN, CLEAN, CLEAN),
                  st.tuples(NUMBERS, NUMBERS, NUMBERS))


@given(start=POINT, waypoints=st.one_of(st.lists(POINT, max_size=4), st.lists(st.tuples(CLEAN, CLEAN, CLEAN),
                                                                               min_size=1, max_size=4)),
       radius=st.one_of(st.floats(0.0, 0.05), NUMBERS))
@PROPERTY
def test_waypoint_paths_are_refused_with_path_errors_or_finite(start, waypoints, radius):
    try:
        path = waypoint_path(np.array(start), np.array(waypoints).reshape(-1, 3), radius)
    except PathError:
        return
    assert math.isfinite(path.length) and path.length > 0.0
    q, dq, ddq = path.evaluate(np.linspace(0.0, path.length, 7))
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq)) and np.all(np.isfinite(ddq))


def test_huge_waypoints_are_refused_before_any_arithmetic():
    with pytest.raises(PathError, match="beyond"):
        waypoint_path(np.zeros(3), np.array([[1e308, 1e308, 0.0]]), 0.02)


def test_a_plan_longer_than_max_knots_is_refused_before_its_knots_are_made():
    path = waypoint_path(np.zeros(3), np.array([[0.03, 0.0, 0.0]]), 0.02)
    with pytest.raises(PlanningError, match=f"more than the limit of {MAX_KNOTS} knots .parameter max_knots"):
        plan_path(path, SQUARE.limits, MODEL, hold=3600.0)
    with pytest.raises(PlanningError, match="more than the limit of 100 knots"):
        plan_path(path, SQUARE.limits, MODEL, max_knots=100)
    assert plan_path(path, SQUARE.limits, MODEL, max_knots=1000).trajectory.num_knots <= 1000
    # a spliced continuation is bounded as a whole
    running = plan_path(waypoint_path(np.zeros(3), np.array([[0.05, 0.0, 0.0]]), 0.0), SQUARE.limits, MODEL)
    moving = 0.5 * running.trajectory.duration
    with pytest.raises(PlanningError, match="max_knots"):
        plan_continuation(running, moving, lambda q: waypoint_path(q, np.array([[0.0, 0.0, 0.0]]), 0.0),
                          SQUARE.limits, MODEL, max_knots=50)


# -- parameters ------------------------------------------------------------------------------------
ANY_VALUE = st.one_of(NUMBERS, st.integers(-10**9, 10**9), st.booleans(), st.text(max_size=6),
                      st.lists(NUMBERS, max_size=5), st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
                      st.lists(st.integers(-3, 3), max_size=4))


@st.composite
def changes(draw):
    names = draw(st.lists(st.sampled_from(sorted(SPECS)), min_size=1, max_size=4, unique=True))
    out = {}
    for name in names:
        spec = SPECS[name]
        default = spec.default
        if draw(st.booleans()) and isinstance(default, float) and spec.low is not None:
            out[name] = draw(st.floats(spec.low, spec.high))
        elif isinstance(default, list) and draw(st.booleans()):
            out[name] = [v + draw(st.floats(-1e-3, 1e-3)) for v in default]
        else:
            out[name] = draw(ANY_VALUE)
    return out


@given(change=changes())
@PROPERTY
def test_parameter_values_are_refused_with_planner_errors_or_make_finite_settings(change):
    try:
        check_changes(SPECS, change)
        values = {**DEFAULTS, **change}
        planner_settings = settings_from_values(values, SQUARE)
        limits = limits_from_values(values, SQUARE)
        model = model_from_values(MODEL, values)
    except PlannerError:
        return
    assert isinstance(planner_settings, PlannerSettings)
    assert 0.0 < planner_settings.period <= 1.0 and math.isfinite(planner_settings.knot_period)
    assert 0.0 < planner_settings.torque_fraction <= 1.0
    assert all(MIN_LIMIT <= v < math.inf for v in limits.as_dict().values())
    assert np.all(np.isfinite(model.geometry.to_vector()))


def _bad_values(spec):
    d = spec.default
    if isinstance(d, bool):
        return ["true", 1, 0.0]
    if isinstance(d, int):
        return [float(d), "3", True, [d], int(spec.low) - 1, int(spec.high) + 1]
    if isinstance(d, float):
        return ["0.1", 1, False, [d], math.nan, math.inf, -math.inf, spec.low - 1.0, spec.high * 10.0 + 1.0]
    if isinstance(d, str):
        return [1.0, True, [d]]
    return ["x", 1.0, [1] * len(d), d[:-1], d + [0.0], [math.nan] + d[1:], [math.inf] + d[1:]]


@pytest.mark.parametrize("name", sorted(SPECS))
def test_every_parameter_refuses_a_wrong_type_and_an_out_of_range_value_by_name(name):
    spec = SPECS[name]
    for value in _bad_values(spec):
        with pytest.raises(InputError, match=f"parameter '{name}'"):
            check_changes(SPECS, {name: value}, running=False)
    if spec.read_only:
        with pytest.raises(InputError, match=f"parameter '{name}' is read-only"):
            check_changes(SPECS, {name: spec.default})


@pytest.mark.parametrize("name", ["v_max", "a_max", "j_max", "omega_max", "alpha_max"])
def test_a_limit_too_small_to_plan_with_is_refused(name):
    with pytest.raises(InputError, match=f"parameter '{name}': expected 0 .the scenario's. or at least 0.001"):
        limits_from_values({**DEFAULTS, name: 1e-300}, SQUARE)
    assert getattr(limits_from_values({**DEFAULTS, name: MIN_LIMIT}, SQUARE), name) == MIN_LIMIT


def test_a_geometry_must_reach_home():
    values = {**DEFAULTS, "geometry.base_x": [-2.0, 0.35, 0.35, -0.35]}
    with pytest.raises(InputError, match="home pose is unreachable"):
        model_from_values(MODEL, values)
    with pytest.raises(InputError, match="outer_length must be positive"):
        model_from_values(MODEL, {**DEFAULTS, "geometry.outer_length": [0.3, -0.3, 0.3, 0.3]})
    with pytest.raises(InputError, match="home pose is unreachable"):
        model_from_values(MODEL, {**DEFAULTS, "geometry.inner_length": [1e308, 0.35, 0.35, 0.35]})
