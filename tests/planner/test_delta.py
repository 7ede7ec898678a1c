"""The planner with the linear Delta 3-PRS: its presets, its margins, its path files and
waypoints, and a planner node that takes its robot from a Delta robot file.

The Delta's third task coordinate is the height z [m], so the limits bind the motion in
space: speeds and accelerations here are 3-D norms. Forces are checked against the
mechanism's own DAE (``delta_3prs.forward_dynamics_dae``, Lagrange multipliers in slider and
platform coordinates), which shares nothing with the task-space inverse dynamics the
planner uses.
"""
import math
from pathlib import Path

import numpy as np
import pytest

import crosshead_model
from crosshead_model.mechanism import get_mechanism
from crosshead_planner.errors import LimitsError, PathError, PathFileError, PlanningError
from crosshead_planner.feasibility import MarginSettings, check_reachable
from crosshead_planner.path_file import parse_path_text
from crosshead_planner.planner import PlannerSettings, plan_path, waypoint_path
from crosshead_planner.scenarios import (
    PRESET_MECHANISMS,
    SCENARIOS,
    default_scenario,
    get_scenario,
    plan_scenario,
    scenario_names,
)
from crosshead_planner.segments import PathBuilder, Ramp, RampTo

DELTA = get_mechanism("delta_3prs")
CROSSHEAD = get_mechanism("crosshead")
DELTA_ROBOT_FILE = Path(crosshead_model.__file__).parent / "config" / "delta_3prs_robot.yaml"
PRESETS = ("delta_square", "delta_helix")
PERIOD = 0.002
TOL = 1e-6
FORCE_LIMIT = 50.0


@pytest.fixture(scope="module")
def model():
    return DELTA.default_robot()


_plans = {}


def planned(name):
    if name not in _plans:
        _plans[name] = plan_scenario(name, period=PERIOD, start_time=0.5)
    return _plans[name]


def _dae_forces(model, q, qd, qdd):
    """Drive forces (N, 3) [N] that give the accelerations qdd, from the DAE's forward
    dynamics (affine in the forces: three unit pushes and one without)."""
    from crosshead_model.delta_3prs import forward_dynamics_dae

    out = np.empty((q.shape[0], 3))
    for k in range(q.shape[0]):
        free = forward_dynamics_dae(model, q[k], qd[k], np.zeros(3))
        gain = np.column_stack([forward_dynamics_dae(model, q[k], qd[k], e) - free for e in np.eye(3)])
        out[k] = np.linalg.solve(gain, qdd[k] - free)
    return out


# -- presets ---------------------------------------------------------------------------------------
def test_the_delta_presets_belong_to_the_delta():
    assert scenario_names("delta_3prs") == PRESETS
    assert default_scenario("delta_3prs") == "delta_square"
    # the Crosshead's presets are untouched and listed by default
    assert scenario_names() == scenario_names("crosshead") == (
        "stadium", "stadium_fast", "paper", "calibration", "calibration_legacy", "circle", "square",
        "figure_eight", "hold")
    for name in SCENARIOS:
        assert get_scenario(name).mechanism == PRESET_MECHANISMS.get(name, "crosshead"), name


@pytest.mark.parametrize("name", PRESETS)
def test_delta_presets_plan_within_the_limits(name, model):
    sc, res = get_scenario(name), planned(name)
    assert res.mechanism == "delta_3prs"
    assert sc.limits.v_max == 0.3 and sc.limits.a_max == 3.0 and sc.torque_fraction == 0.8
    traj = res.trajectory
    lim = sc.limits.scaled(res.time_scale)
    speed = np.linalg.norm(traj.velocities, axis=1)
    total = np.linalg.norm(traj.accelerations, axis=1)
    assert speed.max() <= 0.3 * (1 + TOL) and speed.max() <= lim.v_max * (1 + TOL)
    assert total.max() <= 3.0 * (1 + TOL) and total.max() <= lim.a_max * (1 + TOL)
    # not needlessly slow: the speed or the acceleration limit is reached
    assert max(speed.max() / lim.v_max, total.max() / lim.a_max) > 0.95
    # the exact law, 20 times finer than the knots: the 3-D figures and the z limits hold
    law = res.time_law
    s, sd, sdd, sddd = law.evaluate(np.arange(0.0, law.motion_end, PERIOD / 20))
    _, dq, ddq = res.path.evaluate(s)
    vel = dq * sd[:, None]
    acc = ddq * (sd * sd)[:, None] + dq * sdd[:, None]
    assert np.linalg.norm(vel, axis=1).max() <= lim.v_max * (1 + TOL)
    assert np.linalg.norm(acc, axis=1).max() <= lim.a_max * (1 + TOL)
    assert np.abs(vel[:, 2]).max() <= lim.omega_max * (1 + TOL)
    assert np.abs(acc[:, 2]).max() <= lim.alpha_max * (1 + TOL)
    assert np.abs(sddd).max() <= lim.j_max * (1 + TOL)
    # the plan stays in the Delta's workspace box
    q = traj.positions
    assert np.abs(q[:, :2]).max() <= 0.06 and q[:, 2].min() >= 0.0 and q[:, 2].max() <= 0.15


@pytest.mark.parametrize("name", PRESETS)
def test_delta_forces_stay_within_the_allowance(name, model):
    """The planner's peak force against the DAE's at every knot (the planner's own samples
    at knots every control period), and within 80 % of the 50 N limit."""
    res = planned(name)
    traj = res.trajectory
    assert traj.knot_period == PERIOD
    u = _dae_forces(model, traj.positions, traj.velocities, traj.accelerations)
    peak = np.abs(u).max(axis=0)
    np.testing.assert_allclose(res.peak_torque, peak, rtol=1e-9)
    assert np.all(DELTA.effort_limit(model) == FORCE_LIMIT)
    assert peak.max() <= 0.8 * FORCE_LIMIT
    assert res.peak_torque_fraction == pytest.approx(peak.max() / FORCE_LIMIT, rel=1e-9)
    # gravity alone holds the platform: the forces are never near zero
    assert np.abs(u).min() > 1.0


def test_the_square_is_flat_at_z_0_10_and_stops_at_its_corners():
    res = planned("delta_square")
    q = res.trajectory.positions
    np.testing.assert_array_equal(q[:, 2], 0.10)
    lap = res.path.segments[1:]
    corners = np.array([seg.start for seg in lap])
    np.testing.assert_allclose(np.abs(corners), 0.04, atol=1e-15)
    assert [seg.length for seg in lap] == pytest.approx([0.08] * 4, abs=1e-15)
    assert sum(j.corner for j in res.path.joins) == 4
    np.testing.assert_allclose(q[0], (0.0, 0.0, 0.10), atol=0)
    np.testing.assert_allclose(q[-1], (-0.04, -0.04, 0.10), atol=1e-12)


def test_the_helix_rises_from_0_08_to_0_13_in_two_turns_of_radius_0_04():
    sc, res = get_scenario("delta_helix"), planned("delta_helix")
    assert sc.laps == 1 and sc.start == (0.0, 0.0, 0.10)
    path = res.path
    approach = path.segments[0].length
    s = np.linspace(approach, path.length, 4001)
    q, dq, _ = path.evaluate(s)
    np.testing.assert_allclose(np.hypot(q[:, 0], q[:, 1]), 0.04, atol=1e-12)
    turned = np.unwrap(np.arctan2(q[:, 1], q[:, 0]))
    assert turned[-1] - turned[0] == pytest.approx(4 * math.pi, abs=1e-9)       # two turns, counter-clockwise
    assert np.all(np.diff(turned) > 0)
    # z rises linearly with the angle from 0.08 to 0.13
    np.testing.assert_allclose(q[:, 2], 0.08 + 0.05 * (turned - turned[0]) / (4 * math.pi), atol=1e-12)
    np.testing.assert_allclose(dq[:, 2], 0.05 / (path.length - approach), rtol=1e-12)
    # the trajectory goes from home to the top of the helix
    traj = res.trajectory.positions
    np.testing.assert_allclose(traj[0], (0.0, 0.0, 0.10), atol=0)
    np.testing.assert_allclose(traj[-1], (0.04, 0.0, 0.13), atol=1e-12)
    assert traj[:, 2].min() == pytest.approx(0.08, abs=1e-12) and traj[:, 2].max() == pytest.approx(0.13, abs=1e-12)
    # one stop where the approach meets the helix, none between the turns
    assert [j.corner for j in path.joins] == [True, False]
    with pytest.raises(PathError, match="starts with z 0.080000 m but segment 2 ends with z 0.130000 m"):
        sc.path(laps=2)


# -- one mechanism's scenario, another's robot ---------------------------------------------------
def test_a_scenario_of_another_mechanism_is_refused_naming_both(model):
    with pytest.raises(PlanningError, match="scenario 'stadium' is made for the crosshead mechanism, but the robot "
                                            "model is a delta_3prs") as refused:
        plan_scenario("stadium", model=model)
    assert "delta_square, delta_helix" in str(refused.value)
    with pytest.raises(PlanningError, match="'delta_helix' is made for the delta_3prs mechanism, but the robot model "
                                            "is a crosshead"):
        plan_scenario("delta_helix", model=CROSSHEAD.default_robot())


# -- margins and reachability through the mechanism --------------------------------------------
def test_reachability_uses_the_delta_figures_and_units(model):
    path = PathBuilder((0.0, 0.0, 0.10), third=DELTA.task[2]).line_to(0.0, 0.3).build()
    with pytest.raises(PlanningError, match=r"segment 0 \(line\) at s = 0\.\d+ m of 0\.3000 m, pose "
                                            r"\(0\.0000 m, 0\.\d+ m, 0\.1000 m\): bar \d is near horizontal "
                                            r"\(bar margin 0\.1\d\d < bar_margin 0\.2\)"):
        plan_path(path, get_scenario("delta_square").limits, model)
    # with the bar margin relaxed, the refusal comes where the bar cannot reach at all
    loose = PlannerSettings(margins=MarginSettings(bar_margin=0.0, inverse_condition=0.0))
    with pytest.raises(PlanningError, match=r"pose \(0\.0000 m, 0\.\d+ m, 0\.1000 m\): pose .* is unreachable: "
                                            r"bar \d would need a horizontal reach"):
        plan_path(path, get_scenario("delta_square").limits, model, settings=loose)
    report = check_reachable(get_scenario("delta_helix").path(), model, MarginSettings())
    assert set(report.minimum) == {"bar_margin", "inverse_condition"}
    assert report.bar_margin > 0.2 and report.inverse_condition > 0.15
    # a Crosshead threshold means nothing to the Delta
    with pytest.raises(LimitsError, match="leg_margin is not a margin figure of the delta_3prs mechanism "
                                          r"\(its figures: bar_margin, inverse_condition\)"):
        check_reachable(get_scenario("delta_square").path(), model, MarginSettings(leg_margin=0.2))


# -- the ramp profile ---------------------------------------------------------------------------------
def test_a_ramp_rises_linearly_and_its_slope_steps_are_corners():
    ramp = Ramp(0.08, 0.13, 0.5)
    z, dz, ddz = ramp.evaluate(np.array([0.0, 0.25, 0.5]))
    np.testing.assert_allclose(z, [0.08, 0.105, 0.13], atol=1e-15)
    np.testing.assert_allclose(dz, 0.1, rtol=1e-12)
    assert np.all(ddz == 0.0)
    third = DELTA.task[2]
    # a flat line, then a ramp: the slope steps, so the platform stops there
    stepped = PathBuilder((0.0, 0.0, 0.1), third=third).line_to(0.02, 0.0).line_to(0.04, 0.0, RampTo(0.11)).build()
    assert [j.corner for j in stepped.joins] == [True]
    assert stepped.joins[0].psi_slope_jump == pytest.approx(0.5)
    # two ramps of one slope along a line: no stop
    smooth = PathBuilder((0.0, 0.0, 0.1), third=third).line_to(0.02, 0.0, RampTo(0.11)) \
        .line_to(0.04, 0.0, RampTo(0.12)).build()
    assert [j.corner for j in smooth.joins] == [False]
    with pytest.raises(PathError, match="segment 0: the z ramp must end at a finite value"):
        PathBuilder((0.0, 0.0, 0.1), third=third).line_to(0.02, 0.0, RampTo(math.nan))


# -- path files and waypoints -----------------------------------------------------------------------
HELIX_FILE = """\
name: small_helix
mechanism: delta_3prs
approach:
  - line: {to: [0.03, 0.0], z: 0.09}
segments:
  - arc: {centre: [0.0, 0.0], angle: 6.283185307179586, z: {ramp: {to: 0.11}}}
limits: {v_max: 0.2, a_max: 2.0, omega_max: 0.2, alpha_max: 2.0}
"""


def test_a_delta_path_file_names_z_and_starts_at_home(model):
    sc = parse_path_text(HELIX_FILE, model=model)
    assert sc.mechanism == "delta_3prs" and sc.start == (0.0, 0.0, 0.10)
    res = plan_path(sc.path(), sc.limits, model, hold=sc.hold)
    np.testing.assert_allclose(res.trajectory.positions[-1], (0.03, 0.0, 0.11), atol=1e-12)
    # the mechanism comes from the file when no robot is given
    assert parse_path_text(HELIX_FILE).mechanism == "delta_3prs"
    with pytest.raises(PathFileError, match="<path>:2: mechanism: the path file is for the delta_3prs mechanism, "
                                            "but the robot is a crosshead"):
        parse_path_text(HELIX_FILE, model=CROSSHEAD.default_robot())
    # psi is not a coordinate of the Delta
    with pytest.raises(PathFileError, match=r"segments\[0\]\.line\.psi: unknown key \(expected one of to, from, z\)"):
        parse_path_text("segments:\n  - line: {to: [0.02, 0.0], psi: 0.1}\n", model=model)
    with pytest.raises(PathFileError, match="start: expected a list of 3 numbers .m, m, m."):
        parse_path_text("start: [0, 0]\nsegments:\n  - line: {to: [0.02, 0.0]}\n", model=model)


def test_the_example_delta_path_file_plans(model):
    from crosshead_planner.path_file import load_path_file

    sc = load_path_file(Path(__file__).resolve().parents[2] / "planner_node" / "config" / "delta_helix.yaml")
    assert sc.mechanism == "delta_3prs"
    res = plan_path(sc.path(), sc.limits, model, hold=sc.hold)
    np.testing.assert_allclose(res.trajectory.positions[-1], (0.03, 0.0, 0.12), atol=1e-12)
    assert np.linalg.norm(res.trajectory.velocities, axis=1).max() <= 0.3 * (1 + TOL)


def test_delta_waypoints_move_in_z_and_name_it(model):
    start = DELTA.home_pose(model)
    path = waypoint_path(start, np.array([[0.03, 0.0, 0.12], [0.03, 0.03, 0.12]]), 0.01, mechanism=DELTA)
    res = plan_path(path, get_scenario("delta_square").limits, model)
    np.testing.assert_allclose(res.trajectory.positions[-1], (0.03, 0.03, 0.12), atol=1e-12)
    assert np.linalg.norm(res.trajectory.velocities, axis=1).max() <= 0.3 * (1 + TOL)
    with pytest.raises(PathError, match="waypoint 0 only moves z from 0.1000 to 0.1200 m at the same position: "
                                        "pure z motions are not supported"):
        waypoint_path(start, np.array([[0.0, 0.0, 0.12]]), 0.01, mechanism=DELTA)
    with pytest.raises(PathError, match=r"beyond \+-10 \(m\)"):
        waypoint_path(start, np.array([[20.0, 0.0, 0.12]]), 0.01, mechanism=DELTA)


def test_path_request_poses_become_delta_waypoints():
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg

    from crosshead_planner.errors import InputError
    from crosshead_planner.messages import turns, waypoints_from_message

    assert turns(CROSSHEAD) and not turns(DELTA)
    msg = PathMsg()
    for x, y, z, yaw in ((0.01, 0.02, 0.11, 0.0), (0.03, -0.01, 0.09, 0.0)):
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y, p.pose.position.z = x, y, z
        p.pose.orientation.z, p.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        msg.poses.append(p)
    np.testing.assert_array_equal(waypoints_from_message(msg, mechanism=DELTA), [[0.01, 0.02, 0.11],
                                                                                 [0.03, -0.01, 0.09]])
    # the Crosshead reads the same poses as (x, y, yaw), z ignored
    np.testing.assert_array_equal(waypoints_from_message(msg), [[0.01, 0.02, 0.0], [0.03, -0.01, 0.0]])
    msg.poses[1].pose.orientation.z, msg.poses[1].pose.orientation.w = math.sin(0.1), math.cos(0.1)
    with pytest.raises(InputError, match="path_request pose 1 orientation must be the identity: the delta_3prs "
                                         "platform does not turn") as refused:
        waypoints_from_message(msg, mechanism=DELTA)
    assert refused.value.reason == "bad_orientation"


# -- the node ------------------------------------------------------------------------------------------
@pytest.fixture
def context():
    from ros_helpers import next_domain_id, ros_context

    with ros_context(next_domain_id()) as ctx:
        yield ctx


def _node(context, **params):
    from rclpy.parameter import Parameter

    from crosshead_planner.planner_node import PlannerNode

    return PlannerNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def test_the_node_plans_for_a_delta_robot_file_and_publishes_x_y_z(context):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from trajectory_msgs.msg import JointTrajectory

    from ros_helpers import executor_for, spin_until

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    planner = _node(context, robot_file=str(DELTA_ROBOT_FILE), scenario="delta_helix", start_time=0.2)
    probe = rclpy.create_node("probe", context=context)
    trajectories, paths, diagnostics = [], [], []
    probe.create_subscription(JointTrajectory, "trajectory", trajectories.append, latched)
    probe.create_subscription(PathMsg, "planned_path", paths.append, latched)
    probe.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    requests = probe.create_publisher(PathMsg, "path_request", 10)
    with executor_for(context, planner, probe) as executor:
        assert spin_until(executor, lambda: trajectories and paths and diagnostics, timeout_sec=10.0)
        values = {kv.key: kv.value for d in diagnostics for s in d.status if "planner" in s.name for kv in s.values}
        assert values["mechanism"] == "delta_3prs" and float(values["min_bar_margin"]) > 0.2
        assert "min_leg_margin" not in values
        # a path request in (x, y, z): the wall clock is past the helix, so it starts at its top
        request = PathMsg()
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y, p.pose.position.z = 0.0, 0.02, 0.11
        request.poses.append(p)
        requests.publish(request)
        assert spin_until(executor, lambda: len(trajectories) == 2, timeout_sec=10.0), planner.last_refusal
        moved = np.array([k.positions for k in trajectories[1].points])
        assert list(trajectories[1].joint_names) == ["x", "y", "z"]
        np.testing.assert_allclose(moved[0], (0.04, 0.0, 0.13), atol=1e-12)
        np.testing.assert_allclose(moved[-1], (0.0, 0.02, 0.11), atol=1e-12)
        # the parameters are the Delta's: its margin figures and geometry, no Crosshead ones
        names = set(planner.specs)
        assert {"bar_margin", "inverse_condition", "geometry.bar_length", "geometry.column_x"} <= names
        assert not names & {"leg_margin", "platform_margin", "geometry.outer_length"}
        assert list(planner.get_parameter("geometry.bar_length").value) == [0.25, 0.25, 0.25]
        assert "z rate limit [m/s]" in planner.specs["omega_max"].description
    msg = trajectories[0]
    assert list(msg.joint_names) == ["x", "y", "z"]
    expected = plan_scenario("delta_helix", period=0.002, start_time=0.2).trajectory
    q = np.array([p.positions for p in msg.points])
    np.testing.assert_array_equal(q, expected.positions)
    # planned_path: z is the height of each pose, the orientation stays the identity
    poses = paths[0].poses
    z = np.array([p.pose.position.z for p in poses])
    assert z.min() == pytest.approx(0.08, abs=1e-9) and z.max() == pytest.approx(0.13, abs=1e-9)
    assert all(p.pose.orientation.w == 1.0 and p.pose.orientation.z == 0.0 for p in poses)


def test_the_node_takes_the_mechanism_parameter_and_refuses_a_mismatch(context):
    from crosshead_ros.errors import StartupError

    planner = _node(context, mechanism="delta_3prs")       # no file: the Delta's default robot and preset
    try:
        assert planner.mechanism.name == "delta_3prs" and planner.scenario.name == "delta_square"
        assert planner.model == DELTA.default_robot()
    finally:
        planner.destroy_node()
    crosshead_file = Path(crosshead_model.__file__).parent / "config" / "default_robot.yaml"
    with pytest.raises(StartupError, match=f"parameter 'mechanism': 'delta_3prs' differs from the robot file "
                                           f"{crosshead_file}, which describes a crosshead robot"):
        _node(context, mechanism="delta_3prs", robot_file=str(crosshead_file))
    with pytest.raises(StartupError, match="parameter 'mechanism': unknown mechanism 'scara'"):
        _node(context, mechanism="scara")
    with pytest.raises(StartupError, match="parameter 'scenario': cannot plan 'square': scenario 'square' is made "
                                           "for the crosshead mechanism, but the robot model is a delta_3prs"):
        _node(context, robot_file=str(DELTA_ROBOT_FILE), scenario="square")
