"""The preset scenarios: a path, its time law limits and the planner's run settings.

Each preset is a function returning a :class:`Scenario`; :func:`get_scenario` finds one by
name. A scenario belongs to one mechanism (``crosshead_model.mechanism``): the Crosshead's
are those of DESIGN §9 (stadium, stadium_fast, paper, calibration, circle, square,
figure_eight, hold; ``calibration`` is a tour designed for identification, the first
calibration motion is ``calibration_legacy``), the Delta 3-PRS has delta_square and delta_helix. The control period
(e.g. the paper's Ts = 10 ms) is a run setting, not part of a scenario's path.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from crosshead_model.mechanism import DEFAULT_MECHANISM, get_mechanism, mechanism_of

from .errors import PathError, PlanningError
from .segments import Path, PathBuilder, RampTo, Segment, Sine
from .time_law import Limits

#: The Crosshead's home pose (x, y, psi) [m, m, rad].
HOME = (0.0, 0.0, 0.0)
#: The Delta 3-PRS's home pose (x, y, z) [m], z up.
DELTA_HOME = (0.0, 0.0, 0.10)


@dataclass(frozen=True)
class Scenario:
    """A named motion.

    Attributes:
        name: scenario name. description: one line for users.
        start: start pose (3,) in the mechanism's task coordinates ([m, m, rad] on the
            Crosshead, [m, m, m] on the Delta).
        approach: segments from the start to where the laps begin.
        segments: one lap (repeated ``laps`` times; a lap must end where it starts when
            repeated).
        limits: time-law limits. torque_fraction: the planner's effort allowance.
        laps: how many times the lap runs. hold: rest at the end [s].
        mechanism: the registered mechanism the scenario is made for.
        varied_laps: when laps differ from each other, makes the segments of the first n
            laps (``segments`` is then the first lap); None: every lap is ``segments``.
    """

    name: str
    description: str
    start: tuple[float, float, float]
    approach: tuple[Segment, ...]
    segments: tuple[Segment, ...]
    limits: Limits
    torque_fraction: float = 0.8
    laps: int = 1
    hold: float = 0.5
    mechanism: str = DEFAULT_MECHANISM
    varied_laps: Callable[[int], tuple[Segment, ...]] | None = field(default=None, compare=False, repr=False)

    def path(self, laps: int | None = None) -> Path:
        """The full path: approach then the lap ``laps`` times (default: the scenario's).

        Raises:
            PathError: laps < 1 for a scenario with a lap, or a lap that does not close.
        """
        n = self.laps if laps is None else int(laps)
        if self.segments and n < 1:
            raise PathError(f"laps must be at least 1, got {n}")
        if not self.segments:
            laps_ = ()
        elif self.varied_laps is not None:
            laps_ = tuple(self.varied_laps(n))
        else:
            laps_ = tuple(self.segments) * n
        return Path(self.start, tuple(self.approach) + laps_, third=get_mechanism(self.mechanism).task[2])

    def with_overrides(self, *, laps: int | None = None, hold: float | None = None,
                       torque_fraction: float | None = None, limits: Limits | None = None) -> Scenario:
        given = dict(laps=laps, hold=hold, torque_fraction=torque_fraction, limits=limits)
        changes: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
        return replace(self, **changes)


def _stadium_path(builder: PathBuilder) -> tuple[tuple[Segment, ...], tuple[Segment, ...]]:
    """The stadium of DESIGN §9: approach to (-0.05, -0.05), then one lap with psi = 0.3 sin(2 pi s / L)."""
    lap_length = 2 * 0.1 + 2 * math.pi * 0.05
    psi = Sine(0.3, lap_length)
    builder.line_to(-0.05, -0.05).mark()
    n = len(builder.segments)
    builder.line_to(0.05, -0.05, psi).arc((0.05, 0.0), math.pi, psi) \
        .line_to(-0.05, 0.05, psi).arc((-0.05, 0.0), math.pi, psi)
    return tuple(builder.segments[:n]), tuple(builder.segments[n:])


def stadium() -> Scenario:
    approach, lap = _stadium_path(PathBuilder(HOME))
    return Scenario("stadium", "stadium path, 2 laps at 0.4 m/s, psi = 0.3 sin(2 pi s / L); torques near 3 N m",
                    HOME, approach, lap, Limits(0.4, 4.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=2, hold=0.5)


def stadium_fast() -> Scenario:
    """DESIGN §9 asks v_max 1.2 m/s, a_max 25 m/s^2, jerk 2000 m/s^3 and says the nominal torques
    then exceed the drive limit. With the default robot they peak at 75 % of it, so the limit
    would never bind; the acceleration and jerk limits are doubled and more (50 m/s^2,
    5000 m/s^3) so that the torque check does slow the law until the nominal torques touch the
    drive limit, which is what the scenario is for."""
    approach, lap = _stadium_path(PathBuilder(HOME))
    return Scenario("stadium_fast", "the stadium at 1.2 m/s, 50 m/s^2: the torque check slows it to the drive limit",
                    HOME, approach, lap, Limits(1.2, 50.0, 5000.0, 10.0, 200.0),
                    torque_fraction=1.0, laps=2, hold=0.5)


def paper() -> Scenario:
    base = stadium()
    return replace(base, name="paper",
                   description="the stadium path for the source paper's GPC setting (Ts = 10 ms is a run setting)")


def calibration_legacy() -> Scenario:
    """The first calibration motion, kept for comparison with the designed tour: it covers
    |x|, |y| <= 0.1 m and |psi| <= 0.5 rad with a circle with psi waves, the square's edges
    with psi swinging end to end, and a small circle turning the other way."""
    b = PathBuilder(HOME)
    b.line_to(0.1, 0.0, 0.5).mark()
    big = 2 * math.pi * 0.1
    b.arc((0.0, 0.0), 2 * math.pi, Sine(0.5, big / 3, phase=math.pi / 2))
    b.line_to(0.1, 0.1, -0.5).line_to(-0.1, 0.1, 0.5).line_to(-0.1, -0.1, -0.5).line_to(0.1, -0.1, 0.5)
    b.line_to(0.05, 0.0, 0.0).mark()
    small = 2 * math.pi * 0.05
    b.arc((0.0, 0.0), -2 * math.pi, Sine(0.5, small / 2))
    b.line_to(0.0, 0.0, 0.0)
    return Scenario("calibration_legacy",
                    "the first calibration motion: a circle and a square within |x|, |y| <= 0.1 m, |psi| <= 0.5 rad",
                    HOME, (), tuple(b.segments), Limits(0.25, 3.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=1, hold=0.5)


#: The poses the designed calibration tour visits, in order from home: the 30 that carry most
#: of the weight of the D-optimal design over 0.95 of the soft limits (the extremes of x, y
#: and psi together; ``crosshead_calibration.design``, printed by bench/calibration_design.py).
CALIBRATION_TOUR = (
    (0.0, 0.0, -0.114), (0.0, 0.0, 0.570), (-0.016, 0.114, 0.570), (-0.114, 0.114, 0.570),
    (-0.114, 0.065, 0.114), (-0.114, 0.114, -0.114), (-0.114, 0.114, -0.570), (-0.114, 0.065, -0.570),
    (-0.049, 0.114, -0.570), (0.065, 0.114, -0.570), (0.114, 0.114, -0.570), (0.114, 0.049, -0.570),
    (0.114, 0.114, -0.114), (0.065, 0.114, 0.114), (0.114, 0.114, 0.570), (0.114, 0.016, 0.570),
    (0.114, -0.065, 0.114), (0.114, -0.114, -0.114), (0.114, -0.114, -0.570), (0.114, -0.065, -0.570),
    (0.049, -0.114, -0.570), (-0.065, -0.114, -0.570), (-0.114, -0.114, -0.570), (-0.114, -0.049, -0.570),
    (-0.114, -0.114, -0.114), (-0.065, -0.114, 0.114), (-0.114, -0.114, 0.570), (-0.114, -0.016, 0.570),
    (0.016, -0.114, 0.570), (0.114, -0.114, 0.570),
)
#: Passes of the tour in one lap: every other pass in reverse, and each after the first with
#: its poses moved towards the centre by up to these amounts [m, m, rad] (a fixed seed), so
#: that no pass reads what another read (a repeated pass gives almost the same counts again).
#: Further laps go on drawing new moves: no lap repeats another.
CALIBRATION_PASSES, CALIBRATION_SHIFT = 4, (0.008, 0.008, 0.05)


def calibration_laps(laps: int) -> tuple[Segment, ...]:
    """The segments of ``laps`` laps of the calibration tour from home: straight lines, psi
    ramping to each pose's, stopping at every pose; each lap ``CALIBRATION_PASSES`` passes
    of ``CALIBRATION_TOUR`` that differ, then back to home."""
    rng = np.random.default_rng(7)
    shift = np.asarray(CALIBRATION_SHIFT)
    b = PathBuilder(HOME)
    here = np.zeros(3)
    for k in range(CALIBRATION_PASSES * int(laps)):
        poses = np.array(CALIBRATION_TOUR[::-1] if k % 2 else CALIBRATION_TOUR)
        if k:
            poses -= np.sign(poses) * rng.uniform(0.0, 1.0, poses.shape) * shift
        for q in poses:
            if math.hypot(q[0] - here[0], q[1] - here[1]) < 1e-4:
                q[0] += 2e-3 if q[0] <= 0.0 else -2e-3      # a turn on the spot: a short line with it
            b.line_to(float(q[0]), float(q[1]), RampTo(float(q[2])))
            here = q
        if k % CALIBRATION_PASSES == CALIBRATION_PASSES - 1:
            b.line_to(0.0, 0.0, RampTo(0.0))
            here = np.zeros(3)
    return tuple(b.segments)


def calibration() -> Scenario:
    """The tour of ``CALIBRATION_TOUR`` (see :func:`calibration_laps`); more laps go on to
    new poses near the same extremes."""
    return Scenario("calibration",
                    "a tour of the poses that tell the most about the geometry (D-optimal, 0.95 of the soft "
                    "limits), four passes that differ; further laps differ too", HOME, (), calibration_laps(1),
                    Limits(0.25, 3.0, 100.0, 3.0, 30.0), torque_fraction=0.8, laps=1, hold=0.5,
                    varied_laps=calibration_laps)


def circle() -> Scenario:
    b = PathBuilder(HOME).line_to(0.05, 0.0)
    n = len(b.segments)
    b.arc((0.0, 0.0), 2 * math.pi)
    return Scenario("circle", "circle of radius 0.05 m about home, 2 laps at 0.3 m/s", HOME,
                    tuple(b.segments[:n]), tuple(b.segments[n:]), Limits(0.3, 3.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=2, hold=0.5)


def square() -> Scenario:
    b = PathBuilder(HOME).line_to(-0.05, -0.05)
    n = len(b.segments)
    b.line_to(0.05, -0.05, 0.2).line_to(0.05, 0.05, 0.0).line_to(-0.05, 0.05, -0.2).line_to(-0.05, -0.05, 0.0)
    return Scenario("square", "square of side 0.1 m, stopping at each corner, psi +-0.2 rad", HOME,
                    tuple(b.segments[:n]), tuple(b.segments[n:]), Limits(0.3, 3.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=1, hold=0.5)


def figure_eight() -> Scenario:
    lap_length = 2 * 2 * math.pi * 0.05
    psi = Sine(0.2, lap_length)
    b = PathBuilder(HOME).mark()
    b.arc((0.05, 0.0), 2 * math.pi, psi).arc((-0.05, 0.0), -2 * math.pi, psi)
    return Scenario("figure_eight", "two tangent circles of radius 0.05 m through home, 2 laps, psi = 0.2 sin",
                    HOME, (), tuple(b.segments), Limits(0.3, 3.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=2, hold=0.5)


def hold() -> Scenario:
    return Scenario("hold", "hold the home pose for 2 s", HOME, (), (), Limits(0.4, 4.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=1, hold=2.0)


# -- the Delta 3-PRS: the third coordinate is the height z [m]; omega_max, alpha_max bound z's
# rate [m/s] and acceleration [m/s^2], and v_max, a_max the motion in space
DELTA_LIMITS = Limits(0.3, 3.0, 100.0, 0.3, 3.0)


def _delta_builder() -> PathBuilder:
    return PathBuilder(DELTA_HOME, third=get_mechanism("delta_3prs").task[2])


def delta_square() -> Scenario:
    """A square of side 0.08 m centred on the axis in the plane z = 0.10 m, stopping at the corners."""
    b = _delta_builder().line_to(-0.04, -0.04)
    n = len(b.segments)
    b.line_to(0.04, -0.04).line_to(0.04, 0.04).line_to(-0.04, 0.04).line_to(-0.04, -0.04)
    return Scenario("delta_square", "square of side 0.08 m at z = 0.10 m about the axis, stopping at each corner",
                    DELTA_HOME, tuple(b.segments[:n]), tuple(b.segments[n:]), DELTA_LIMITS,
                    torque_fraction=0.8, laps=1, hold=0.5, mechanism="delta_3prs")


def delta_helix() -> Scenario:
    """Two turns of radius 0.04 m about the axis, z rising linearly from 0.08 to 0.13 m.

    The approach runs from home down a linear ramp to the helix start (0.04, 0, 0.08),
    where the platform stops (the tangent turns); the turns are one arc each with the same
    z slope, so they join without a stop. A helix does not close: one lap only.
    """
    radius, z0, z1 = 0.04, 0.08, 0.13
    b = _delta_builder().line_to(radius, 0.0, RampTo(z0))
    n = len(b.segments)
    b.arc((0.0, 0.0), 2 * math.pi, RampTo(0.5 * (z0 + z1))).arc((0.0, 0.0), 2 * math.pi, RampTo(z1))
    return Scenario("delta_helix", "helix of radius 0.04 m about the axis, two turns, z rising 0.08 -> 0.13 m",
                    DELTA_HOME, tuple(b.segments[:n]), tuple(b.segments[n:]), DELTA_LIMITS,
                    torque_fraction=0.8, laps=1, hold=0.5, mechanism="delta_3prs")


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "stadium": stadium, "stadium_fast": stadium_fast, "paper": paper, "calibration": calibration,
    "calibration_legacy": calibration_legacy,
    "circle": circle, "square": square, "figure_eight": figure_eight, "hold": hold,
    "delta_square": delta_square, "delta_helix": delta_helix,
}
#: The mechanism of each preset that is not the default mechanism's (as its Scenario says;
#: listed so that naming presets builds none).
PRESET_MECHANISMS = {"delta_square": "delta_3prs", "delta_helix": "delta_3prs"}

#: The preset a planner plans when it is given none, by mechanism.
DEFAULT_SCENARIOS = {"crosshead": "stadium", "delta_3prs": "delta_square"}
DEFAULT_SCENARIO = DEFAULT_SCENARIOS[DEFAULT_MECHANISM]


def scenario_names(mechanism: str | None = None) -> tuple[str, ...]:
    """The presets of a mechanism (None: the default mechanism's, the Crosshead's), in order."""
    wanted = mechanism or DEFAULT_MECHANISM
    return tuple(name for name in SCENARIOS if PRESET_MECHANISMS.get(name, DEFAULT_MECHANISM) == wanted)


def all_scenario_names() -> tuple[str, ...]:
    """Every preset of every mechanism."""
    return tuple(SCENARIOS)


def default_scenario(mechanism: str | None = None) -> str:
    """The preset planned when none is named, for a mechanism (None: the default mechanism).

    Raises:
        KeyError: the mechanism has no preset.
    """
    name = mechanism or DEFAULT_MECHANISM
    try:
        return DEFAULT_SCENARIOS[name]
    except KeyError:
        raise KeyError(f"mechanism {name!r} has no preset scenario (presets exist for "
                       f"{', '.join(DEFAULT_SCENARIOS)})") from None


def get_scenario(name: str) -> Scenario:
    """The preset of that name.

    Raises:
        KeyError: unknown name (the message lists the valid ones).
    """
    try:
        return SCENARIOS[name]()
    except KeyError:
        raise KeyError(f"unknown scenario {name!r} (expected one of {', '.join(SCENARIOS)})") from None


def lap_closes(scenario: Scenario) -> bool:
    """True if the lap ends at its start pose (needed for laps > 1)."""
    if not scenario.segments:
        return True
    third = get_mechanism(scenario.mechanism).task[2]
    p = Path(scenario.start, scenario.approach + scenario.segments, third=third)
    first = Path(scenario.start, scenario.approach, third=third).end
    return bool(np.allclose(p.end, first, atol=1e-6))


def check_mechanism(scenario: Scenario, model: Any) -> None:
    """Refuse to plan a scenario of one mechanism with a model of another.

    Raises:
        PlanningError: naming the scenario, its mechanism and the model's.
    """
    robot = mechanism_of(model).name
    if scenario.mechanism != robot:
        raise PlanningError(f"scenario {scenario.name!r} is made for the {scenario.mechanism} mechanism, but the "
                            f"robot model is a {robot}; plan one of its scenarios "
                            f"({', '.join(scenario_names(robot)) or 'none'}) or a path of its own")


def plan_scenario(scenario: str | Scenario = DEFAULT_SCENARIO, *, model=None, period: float = 0.002,
                  knot_period: float | None = None, start_time: float = 0.5, laps: int | None = None,
                  torque_fraction: float | None = None, limits: Limits | None = None):
    """Plan a preset (or a Scenario) as the planner node does with the same parameters.

    Args:
        scenario: a preset name or a :class:`Scenario`.
        model: the nominal robot (default: the default robot of the scenario's mechanism,
            DESIGN §4 for the Crosshead); it must be of the scenario's mechanism.
        period: control period Ts [s]. knot_period: knot spacing [s] (default Ts).
        start_time: absolute sim time of the first knot [s].
        laps, torque_fraction, limits: overrides (None: the scenario's).

    Returns:
        planner.PlanResult.

    Raises:
        KeyError: unknown preset name. PlanningError: a model of another mechanism, and
            as planner.plan_path. LimitsError: as planner.plan_path.
    """
    from .planner import PlannerSettings, plan_path

    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    if model is None:
        model = get_mechanism(sc.mechanism).default_robot()
    check_mechanism(sc, model)
    settings = PlannerSettings(period=period, knot_period=knot_period or period,
                               torque_fraction=torque_fraction or sc.torque_fraction)
    return plan_path(sc.path(laps), limits or sc.limits, model, settings=settings,
                     start_time=start_time, hold=sc.hold)
