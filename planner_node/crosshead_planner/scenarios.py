"""The scenarios of DESIGN §9: a path, its time law limits and the planner's run settings.

Each preset is a function returning a :class:`Scenario`; :func:`get_scenario` finds one by
name. The control period (e.g. the paper's Ts = 10 ms) is a run setting, not part of a
scenario's path.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .errors import PathError
from .segments import Path, PathBuilder, Segment, Sine
from .time_law import Limits

HOME = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Scenario:
    """A named motion.

    Attributes:
        name: scenario name. description: one line for users.
        start: start pose (3,) [m, m, rad].
        approach: segments from the start to where the laps begin.
        segments: one lap (repeated ``laps`` times; a lap must end where it starts when
            repeated).
        limits: time-law limits. torque_fraction: the planner's torque allowance.
        laps: how many times the lap runs. hold: rest at the end [s].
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

    def path(self, laps: int | None = None) -> Path:
        """The full path: approach then the lap ``laps`` times (default: the scenario's).

        Raises:
            PathError: laps < 1 for a scenario with a lap, or a lap that does not close.
        """
        n = self.laps if laps is None else int(laps)
        if self.segments and n < 1:
            raise PathError(f"laps must be at least 1, got {n}")
        return Path(self.start, tuple(self.approach) + tuple(self.segments) * (n if self.segments else 0))

    def with_overrides(self, *, laps: int | None = None, hold: float | None = None,
                       torque_fraction: float | None = None, limits: Limits | None = None) -> Scenario:
        changes = {k: v for k, v in dict(laps=laps, hold=hold, torque_fraction=torque_fraction,
                                         limits=limits).items() if v is not None}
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


def calibration() -> Scenario:
    """Covers |x|, |y| <= 0.1 m and |psi| <= 0.5 rad: a circle with psi waves, the square's
    edges with psi swinging end to end, and a small circle turning the other way."""
    b = PathBuilder(HOME)
    b.line_to(0.1, 0.0, 0.5).mark()
    big = 2 * math.pi * 0.1
    b.arc((0.0, 0.0), 2 * math.pi, Sine(0.5, big / 3, phase=math.pi / 2))
    b.line_to(0.1, 0.1, -0.5).line_to(-0.1, 0.1, 0.5).line_to(-0.1, -0.1, -0.5).line_to(0.1, -0.1, 0.5)
    b.line_to(0.05, 0.0, 0.0).mark()
    small = 2 * math.pi * 0.05
    b.arc((0.0, 0.0), -2 * math.pi, Sine(0.5, small / 2))
    b.line_to(0.0, 0.0, 0.0)
    return Scenario("calibration", "excites every identifiable parameter over |x|, |y| <= 0.1 m, |psi| <= 0.5 rad",
                    HOME, (), tuple(b.segments), Limits(0.25, 3.0, 100.0, 3.0, 30.0),
                    torque_fraction=0.8, laps=1, hold=0.5)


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


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "stadium": stadium, "stadium_fast": stadium_fast, "paper": paper, "calibration": calibration,
    "circle": circle, "square": square, "figure_eight": figure_eight, "hold": hold,
}

DEFAULT_SCENARIO = "stadium"


def scenario_names() -> tuple[str, ...]:
    return tuple(SCENARIOS)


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
    p = Path(scenario.start, scenario.approach + scenario.segments)
    first = Path(scenario.start, scenario.approach).end
    return bool(np.allclose(p.end, first, atol=1e-6))


def plan_scenario(scenario: str | Scenario = DEFAULT_SCENARIO, *, model=None, period: float = 0.002,
                  knot_period: float | None = None, start_time: float = 0.5, laps: int | None = None,
                  torque_fraction: float | None = None, limits: Limits | None = None):
    """Plan a preset (or a Scenario) as the planner node does with the same parameters.

    Args:
        scenario: a preset name or a :class:`Scenario`.
        model: the nominal robot (default: the default robot of DESIGN §4).
        period: control period Ts [s]. knot_period: knot spacing [s] (default Ts).
        start_time: absolute sim time of the first knot [s].
        laps, torque_fraction, limits: overrides (None: the scenario's).

    Returns:
        planner.PlanResult.

    Raises:
        KeyError: unknown preset name. PlanningError, LimitsError: as planner.plan_path.
    """
    from crosshead_model.geometry import load_robot

    from .planner import PlannerSettings, plan_path

    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    settings = PlannerSettings(period=period, knot_period=knot_period or period,
                               torque_fraction=torque_fraction or sc.torque_fraction)
    return plan_path(sc.path(laps), limits or sc.limits, model or load_robot(), settings=settings,
                     start_time=start_time, hold=sc.hold)
