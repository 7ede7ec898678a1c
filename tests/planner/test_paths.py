"""Segments, joins, path files, waypoint paths, reachability refusals, continuation."""
import math
from pathlib import Path as FilePath

import numpy as np
import pytest

from crosshead_model.geometry import load_robot
from crosshead_planner.errors import PathError, PathFileError, PlanningError
from crosshead_planner.feasibility import MarginSettings, check_reachable
from crosshead_planner.path_file import load_path_file, parse_path_text
from crosshead_planner.planner import PlannerSettings, plan_continuation, plan_path, waypoint_path
from crosshead_planner.scenarios import get_scenario
from crosshead_planner.segments import ArcSegment, LineSegment, Path, PathBuilder, PsiBlend, Sine, circumcentre
from crosshead_planner.time_law import Limits

CONFIG = FilePath(__file__).resolve().parents[2] / "planner_node" / "config"
LIMITS = Limits(0.3, 3.0, 100.0, 3.0, 30.0)


@pytest.fixture(scope="module")
def model():
    return load_robot()


# -- segments -----------------------------------------------------------------------------------
def test_arc_length_parameterisation_and_derivatives():
    path = PathBuilder((0.0, 0.0, 0.0)).line_to(0.05, 0.0, 0.1) \
        .arc((0.05, 0.03), math.pi / 2, Sine(0.2, 0.1, mean=0.1)).build()
    s = np.linspace(0.0, path.length, 4001)
    q, dq, ddq = path.evaluate(s)
    # unit speed in the plane: s is arc length
    np.testing.assert_allclose(np.hypot(dq[:, 0], dq[:, 1]), 1.0, atol=1e-12)
    ds = s[1] - s[0]
    inner = np.abs(s - path.offsets[1]) > 2 * ds     # psi' and the curvature step at the join
    np.testing.assert_allclose(np.gradient(q, ds, axis=0)[inner][2:-2], dq[inner][2:-2], atol=1e-3)
    np.testing.assert_allclose(np.gradient(dq, ds, axis=0)[inner][2:-2], ddq[inner][2:-2], atol=1e-2)
    assert path.length == pytest.approx(0.05 + 0.03 * math.pi / 2, abs=1e-15)
    np.testing.assert_allclose(path.end[:2], (0.08, 0.03), atol=1e-15)


def test_arc_through_a_point():
    b = PathBuilder((0.0, 0.0, 0.0)).arc_through((0.05, 0.05), (0.1, 0.0))
    arc = b.segments[0]
    np.testing.assert_allclose(arc.centre, (0.05, 0.0), atol=1e-15)
    assert arc.radius == pytest.approx(0.05) and arc.sweep == pytest.approx(-math.pi)
    np.testing.assert_allclose(b.pose, (0.1, 0.0, 0.0), atol=1e-15)
    # it passes through the via point
    s = np.linspace(0, arc.length, 10001)
    p, _, _ = arc.evaluate(s)
    assert np.min(np.hypot(*(p - (0.05, 0.05)).T)) < 1e-5
    with pytest.raises(PathError, match="collinear"):
        circumcentre((0, 0), (1, 1), (2, 2))


def test_segments_that_do_not_join_name_the_segment():
    psi = PsiBlend(0.0, 0.0, 0.1)
    first = LineSegment((0.0, 0.0), (0.1, 0.0), psi)
    second = LineSegment((0.1, 0.002), (0.2, 0.0), PsiBlend(0.0, 0.0, 0.1))
    third = ArcSegment((0.2, 0.05), 0.05, -math.pi / 2, math.pi, PsiBlend(0.0, 0.0, 0.05 * math.pi))
    with pytest.raises(PathError, match=r"segment 1 \(line\) starts at .* segment 0 ends .* gap 0.002 m") as info:
        Path((0.0, 0.0, 0.0), [first, second, third])
    assert info.value.segment == 1
    with pytest.raises(PathError, match="segment 0 .* the start pose") as info:
        Path((0.01, 0.0, 0.0), [first])
    assert info.value.segment == 0
    turned = LineSegment((0.1, 0.0), (0.2, 0.0), PsiBlend(0.3, 0.3, 0.1))
    with pytest.raises(PathError, match="segment 1 .* psi 0.3"):
        Path((0.0, 0.0, 0.0), [first, turned])
    # joined: fine, with a curvature step and no corner
    ok = Path((0.0, 0.0, 0.0), [first, LineSegment((0.1, 0.0), (0.2, 0.0), PsiBlend(0.0, 0.0, 0.1)),
                                 ArcSegment((0.2, 0.05), 0.05, -math.pi / 2, math.pi,
                                            PsiBlend(0.0, 0.0, 0.05 * math.pi))])
    assert [j.corner for j in ok.joins] == [False, False]
    assert ok.joins[1].curvature_step == pytest.approx(20.0)
    np.testing.assert_allclose(ok.stops, (0.0, ok.length))


def test_corners_and_psi_slope_jumps_are_stops():
    corner = PathBuilder((0, 0, 0)).line_to(0.05, 0.0).line_to(0.05, 0.05).build()
    assert corner.joins[0].corner and corner.joins[0].turn == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(corner.stops, (0.0, 0.05, 0.1))
    slope = PathBuilder((0, 0, 0)).line_to(0.05, 0.0).line_to(0.1, 0.0, Sine(0.2, 0.05)).build()
    assert slope.joins[0].corner and slope.joins[0].turn == 0.0


def test_builder_refuses_degenerate_segments():
    with pytest.raises(PathError, match="segment 1: line to .* zero length"):
        PathBuilder((0, 0, 0)).line_to(0.1, 0.0).line_to(0.1, 0.0)
    with pytest.raises(PathError, match="segment 0: .* zero radius"):
        PathBuilder((0, 0, 0)).arc((0.0, 0.0), 1.0)
    with pytest.raises(PathError, match="segment 1: the psi sine starts at 0.200000 rad but the path is at 0"):
        PathBuilder((0, 0, 0)).line_to(0.1, 0.0).line_to(0.2, 0.0, Sine(0.2, 0.1, phase=math.pi / 2))


# -- path files -----------------------------------------------------------------------------------
def test_stadium_file_is_the_stadium_preset():
    from_file = load_path_file(CONFIG / "stadium_path.yaml")
    preset = get_scenario("stadium")
    a, b = from_file.path(), preset.path()
    s = np.linspace(0.0, a.length, 2001)
    assert a.length == pytest.approx(b.length, abs=1e-12)
    for x, y in zip(a.evaluate(s), b.evaluate(s)):
        np.testing.assert_allclose(x, y, atol=1e-12)
    assert from_file.limits == preset.limits and from_file.laps == 2 and from_file.hold == 0.5


def test_every_example_file_loads_and_plans(model):
    files = sorted(CONFIG.glob("*_path.yaml")) + [CONFIG / "rounded_triangle.yaml"]
    assert len(files) >= 2
    for f in files:
        sc = load_path_file(f)
        res = plan_path(sc.path(), sc.limits, model, hold=sc.hold)
        assert res.duration > sc.hold


GOOD_LINE = "  - line: {to: [0.05, 0.0]}\n"


@pytest.mark.parametrize("text, line, field, words", [
    ("segments: []\n", 1, "segments", "at least one segment"),
    ("segments:\n  - line: {to: [0.1]}\n", 2, "segments[0].line.to", "list of 2 numbers"),
    ("segments:\n  - line: {to: [0.1, abc]}\n", 2, "segments[0].line.to[1]", "finite number, got 'abc'"),
    ("segments:\n" + GOOD_LINE + "  - arc: {centre: [0.05, 0.0], angle: 1.0}\n", 3, "segments[1].arc",
     "zero radius"),
    ("segments:\n" + GOOD_LINE + "  - arc: {centre: [0.0, 0.0]}\n", 3, "segments[1].arc.angle", "missing"),
    ("segments:\n" + GOOD_LINE + "  - line:\n      to: [0.1, 0.0]\n      psi: {sine: {amplitude: 0.3}}\n", 5,
     "segments[1].line.psi.sine.wavelength", "missing"),
    ("segments:\n" + GOOD_LINE + "  - line: {from: [0.06, 0.0], to: [0.1, 0.0]}\n", 3, "segments[1].line.from",
     "segment 1 starts at .* gap 0.01 m"),
    ("segments:\n" + GOOD_LINE + "speed: 3\n", 3, "speed", "unknown key"),
    ("segments:\n  - circle: {radius: 1}\n", 2, "segments[0].circle", "unknown segment type"),
    ("segments:\n" + GOOD_LINE + "limits:\n  v_max: -1\n", 4, "limits.v_max", "positive number"),
    ("segments:\n" + GOOD_LINE + "limits: {speed: 1}\n", 3, "limits.speed", "unknown key"),
    ("segments:\n" + GOOD_LINE + "laps: 2\n", 3, "laps", "closed lap"),
    ("segments:\n" + GOOD_LINE + "laps: two\n", 3, "laps", "integer"),
    ("start: [0, 0]\nsegments:\n" + GOOD_LINE, 1, "start", "list of 3 numbers"),
    ("segments:\n" + GOOD_LINE + "torque_fraction: 1.5\n", 3, "torque_fraction", r"\(0, 1\]"),
])
def test_path_file_errors_name_line_and_field(text, line, field, words, tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(PathFileError, match=f"bad.yaml:{line}: {field.replace('[', '.').replace(']', '.')}: "
                                            f".*{words}") as info:
        load_path_file(f)
    assert info.value.line == line and info.value.field == field


def test_path_file_syntax_and_missing_file(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("segments:\n  - line: {to: [0.1, 0.0]\n")
    with pytest.raises(PathFileError, match="broken.yaml:3: not valid YAML"):
        load_path_file(f)
    with pytest.raises(PathFileError, match="cannot read"):
        load_path_file(tmp_path / "missing.yaml")
    with pytest.raises(PathFileError, match="segments: missing"):
        parse_path_text("laps: 1\n")


# -- reachability -----------------------------------------------------------------------------------
def test_unreachable_path_refused_naming_segment_and_point(model):
    path = PathBuilder((0, 0, 0)).line_to(0.05, 0.0).line_to(0.05, 0.3).build()
    no_margins = PlannerSettings(margins=MarginSettings(leg_margin=0.0, platform_margin=0.0, inverse_condition=0.0))
    with pytest.raises(PlanningError, match=r"segment 1 \(line\) at s = 0\.\d+ m .* leg \d would be stretched") as info:
        plan_path(path, LIMITS, model, settings=no_margins)
    err = info.value
    assert err.segment == 1 and 0.0 < err.s < 0.3
    assert err.point[0] == pytest.approx(0.05) and err.point[1] == pytest.approx(err.s)
    # the point before the refused one was fine: the refusal is the first bad sample
    check_reachable(PathBuilder((0, 0, 0)).line_to(0.05, 0.0).line_to(0.05, err.s - 0.003).build(),
                    model, no_margins.margins)
    # with the default margins the same path is refused earlier, where the leg nears stretched
    with pytest.raises(PlanningError, match=r"segment 1 .* leg \d is near stretched or folded") as near:
        plan_path(path, LIMITS, model)
    assert near.value.segment == 1 and near.value.s < err.s


def test_near_singular_path_refused_by_margins(model):
    # turning the platform far makes the Jacobian ill-conditioned (inverse condition < 0.15)
    path = PathBuilder((0, 0, 0)).line_to(0.02, 0.0, 1.5).build()
    with pytest.raises(PlanningError, match=r"segment 0 \(line\) .* ill-conditioned \(inverse condition 0\.0"):
        plan_path(path, LIMITS, model)
    # a path close to a stretched leg trips the leg margin first
    stretch = PathBuilder((0, 0, 0)).line_to(0.2, 0.2).build()
    with pytest.raises(PlanningError, match="leg 1 is near stretched or folded") as info:
        plan_path(stretch, LIMITS, model)
    assert info.value.segment == 0
    # with looser margins the same path is accepted up to where the legs still reach
    report = check_reachable(PathBuilder((0, 0, 0)).line_to(0.1, 0.1).build(), model, MarginSettings())
    assert report.leg_margin > 0.2 and report.inverse_condition > 0.15


# -- waypoints ------------------------------------------------------------------------------------
def test_waypoint_path_blends_corners():
    wps = np.array([[0.05, 0.0, 0.1], [0.05, 0.05, 0.0], [0.0, 0.05, -0.1]])
    path = waypoint_path((0.0, 0.0, 0.0), wps, 0.01)
    kinds = [seg.kind for seg in path.segments]
    assert kinds == ["line", "arc", "line", "arc", "line"]
    assert not any(j.corner for j in path.joins)          # tangent-continuous
    assert path.segments[1].radius == pytest.approx(0.01)
    np.testing.assert_allclose(path.end, wps[-1], atol=1e-12)
    # waypoint psi is reached at the start of its blend
    np.testing.assert_allclose(path.evaluate([path.offsets[1]])[0][0, 2], 0.1, atol=1e-12)
    # zero radius: stops at the corners
    sharp = waypoint_path((0.0, 0.0, 0.0), wps, 0.0)
    assert [j.corner for j in sharp.joins] == [True, True]
    # a blend shrinks where the lines are short
    short = waypoint_path((0.0, 0.0, 0.0), np.array([[0.01, 0.0, 0.0], [0.01, 0.01, 0.0]]), 0.05)
    assert short.segments[1].radius == pytest.approx(0.0045)


@pytest.mark.parametrize("wps, words", [
    (np.zeros((0, 3)), "non-empty"),
    (np.array([[0.1, np.nan, 0.0]]), "waypoint 0 is not finite"),
    (np.array([[0.0, 0.0, 0.3]]), "pure rotations"),
    (np.array([[0.0, 0.0, 0.0]]), "nothing to do"),
])
def test_waypoint_path_refusals(wps, words):
    with pytest.raises(PathError, match=words):
        waypoint_path((0.0, 0.0, 0.0), wps, 0.01)


# -- continuation ------------------------------------------------------------------------------------
def test_continuation_at_rest_starts_from_the_reference(model):
    old = plan_path(get_scenario("square").path(), LIMITS, model, start_time=0.5, hold=0.5)
    now = old.trajectory.end_time + 0.0031
    new = plan_continuation(old, now, lambda p: waypoint_path(p, np.array([[0.03, 0.02, 0.1]]), 0.0),
                            LIMITS, model, hold=0.2)
    traj = new.trajectory
    h = traj.knot_period
    assert now - h < traj.start_time <= now
    assert (traj.start_time - old.start_time) / h == pytest.approx(round((traj.start_time - old.start_time) / h))
    np.testing.assert_allclose(traj.positions[0], old.trajectory.positions[-1], atol=1e-15)
    assert np.all(traj.velocities[0] == 0.0)
    np.testing.assert_allclose(traj.positions[-1], (0.03, 0.02, 0.1), atol=1e-12)


def test_continuation_while_moving_keeps_the_running_knots_until_the_next_stop(model):
    old = plan_path(get_scenario("square").path(), LIMITS, model, start_time=0.5, hold=0.5)
    ot = old.trajectory
    stops = old.rest_times
    now = 0.5 * (stops[1] + stops[2]) + 0.0007      # mid-way along the first side of the square
    new = plan_continuation(old, now, lambda p: waypoint_path(p, np.array([[0.0, 0.0, 0.0]]), 0.0),
                            LIMITS, model, hold=0.2)
    nt = new.trajectory
    k0 = int(round((nt.start_time - ot.start_time) / ot.knot_period))
    assert nt.start_time <= now < nt.start_time + ot.knot_period
    assert np.abs(ot.velocities[k0]).max() > 0.01                  # really moving
    kr = int(round((stops[2] - ot.start_time) / ot.knot_period))
    n = kr - k0
    # identical knots until the next stop: position, velocity and acceleration continuous
    np.testing.assert_array_equal(nt.positions[:n + 1], ot.positions[k0:kr + 1])
    np.testing.assert_array_equal(nt.velocities[:n + 1], ot.velocities[k0:kr + 1])
    np.testing.assert_array_equal(nt.accelerations[:n + 1], ot.accelerations[k0:kr + 1])
    np.testing.assert_allclose(nt.positions[-1], (0.0, 0.0, 0.0), atol=1e-12)
    # the reference sampled across the switch is the same as the old one
    t = np.linspace(now, stops[2], 50)
    for x, y in zip(ot.sample_many(t), nt.sample_many(t)):
        np.testing.assert_allclose(x, y, atol=1e-9)


def test_continuation_refused_leaves_the_old_plan(model):
    old = plan_path(get_scenario("square").path(), LIMITS, model, start_time=0.5, hold=0.5)
    before = old.trajectory.positions.copy()
    with pytest.raises(PlanningError, match="unreachable|stretched"):
        plan_continuation(old, 100.0, lambda p: waypoint_path(p, np.array([[0.4, 0.0, 0.0]]), 0.01), LIMITS, model)
    np.testing.assert_array_equal(old.trajectory.positions, before)


def test_settings_validation():
    with pytest.raises(ValueError, match="knot_period must be a whole multiple of period 0.002"):
        PlannerSettings(period=0.002, knot_period=0.003)
    with pytest.raises(ValueError, match="torque_fraction must be in"):
        PlannerSettings(torque_fraction=1.5)
    with pytest.raises(ValueError, match="limit a_max must be positive"):
        Limits(1.0, -1.0, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="unknown limit speed"):
        LIMITS.with_overrides(speed=1.0)
