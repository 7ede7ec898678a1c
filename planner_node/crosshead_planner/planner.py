"""The planner: path + limits + robot model -> a feasible trajectory (no rclpy here).

The model may be of any mechanism (``crosshead_model.mechanism``): reachability, margins,
dynamics and effort limits are the mechanism's; the path's third coordinate is the
mechanism's third task coordinate (psi on the Crosshead, z on the Delta 3-PRS).

Steps of :func:`plan_path`:

1. Reachability of every path sample with margins (feasibility.check_reachable); an
   unreachable or near-singular path is refused with a :class:`PlanningError` that names
   the first bad segment and point.
2. The time law at scale 1 (time_law.build_time_law): jerk-limited, within the speed,
   total acceleration and third-coordinate limits, at rest at every stop. When the third
   coordinate is a length (z), speed and acceleration are those of the point in space.
3. Knots every ``knot_period`` (a multiple of the control period) with poses, velocities
   and accelerations computed from the law and the path (so they agree exactly), then a
   hold at the end.
4. Nominal drive efforts of the reference as the controller samples it (every control
   period) against ``torque_fraction`` of the drive limits. If they exceed it the law is slowed by
   a time scale g < 1 (limits scaled by g, g^2, g^3: exactly s(g t)) until the peak torque
   fraction lies in [``touch``, 1] of the allowance: the scaled plan touches the limit.
   With a fixed ``duration`` the scale is set by the duration and a torque excess is
   refused instead.

:func:`plan_continuation` starts a new path from the reference state of a running plan.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from crosshead_model.mechanism import DEFAULT_MECHANISM, Mechanism, get_mechanism, mechanism_of
from crosshead_model.trajectory import Trajectory

from .errors import LimitsError, PathError, PlanningError
from .feasibility import MarginReport, MarginSettings, TorqueReport, check_reachable, torque_check
from .segments import MIN_LENGTH, Path, PathBuilder
from .time_law import BaseTimeLaw, Limits, TimeLaw, TimeLawSettings, build_time_law

#: Knot velocities/accelerations below this are a rest [m/s, m/s^2, and rad/s, rad/s^2].
REST_TOLERANCE = 1e-9
#: Largest |coordinate| of a waypoint [m]: far outside any reachable workspace, small enough
#: that no length, square or ratio of the path arithmetic overflows.
POSITION_LIMIT = 10.0
#: What a drive's effort is called, by drive kind (in messages).
EFFORT_WORDS = {"rotary": "torque", "prismatic": "force"}
#: Default of ``max_knots``: most knots a plan may have (400 s at 2 ms, the controller's
#: default ``max_trajectory_points``); a plan that would need more is refused before its knots
#: are made.
MAX_KNOTS = 200_000


@dataclass(frozen=True)
class PlannerSettings:
    """Settings of the planner.

    Attributes:
        period: control period Ts [s]; the torque check samples at this period.
        knot_period: time between knots [s], a whole multiple of ``period``.
        torque_fraction: allowed share of each drive's effort limit (0..1].
        touch: a time-scaled plan ends with its peak torque within [touch, 1] of the
            allowance (so it touches the limit rather than crawling).
        max_iterations: time-scaling iterations before giving up.
        margins: reachability thresholds. time_law: grid and limit split.
        in_use: the drives that carry the platform (None: all); the others are commanded
            zero after a drive fault, and the effort check counts without them.
    """

    period: float = 0.002
    knot_period: float = 0.002
    torque_fraction: float = 0.8
    touch: float = 0.97
    max_iterations: int = 40
    margins: MarginSettings = field(default_factory=MarginSettings)
    time_law: TimeLawSettings = field(default_factory=TimeLawSettings)
    in_use: tuple[bool, ...] | None = None

    def __post_init__(self):
        if not (math.isfinite(self.period) and self.period > 0):
            raise LimitsError(f"period must be positive [s], got {self.period}")
        ratio = self.knot_period / self.period
        if not (math.isfinite(ratio) and ratio >= 1.0 - 1e-9 and abs(ratio - round(ratio)) < 1e-6):
            raise LimitsError(f"knot_period must be a whole multiple of period {self.period} s, "
                              f"got {self.knot_period} s")
        if not (0.0 < self.torque_fraction <= 1.0):
            raise LimitsError(f"torque_fraction must be in (0, 1], got {self.torque_fraction}")
        if not (0.5 <= self.touch < 1.0):
            raise LimitsError(f"touch must be in [0.5, 1), got {self.touch}")
        if self.max_iterations < 1:
            raise LimitsError(f"max_iterations must be at least 1, got {self.max_iterations}")


@dataclass(frozen=True)
class PlanResult:
    """A planned trajectory and what it took.

    Attributes:
        trajectory: the knots for the controller.
        path: the path (arc length from its start). time_law: the timed law (relative time;
            trajectory.start_time + t is absolute), None for a spliced prefix.
        limits: the limits at scale 1.
        time_scaled: the torque check (or a fixed duration) slowed the law.
        time_scale: g in (0, 1]; the law runs 1/g times slower than the limits allow.
        peak_torque: largest nominal |u| per drive (n,) [N m or N].
        peak_torque_fraction: max over drives of peak effort / effort limit.
        torque_fraction: the allowance used.
        margins: smallest margin figures along the path.
        duration: trajectory duration including the hold [s]. hold: final hold [s].
        rest_times: absolute times where the reference is at rest (stops, end) [s].
        iterations: torque checks run.
        mechanism: the mechanism the plan was made for (``crosshead_model.mechanism``).
    """

    trajectory: Trajectory
    path: Path
    time_law: TimeLaw | None
    limits: Limits
    time_scaled: bool
    time_scale: float
    peak_torque: np.ndarray
    peak_torque_fraction: float
    torque_fraction: float
    margins: MarginReport
    duration: float
    hold: float
    rest_times: np.ndarray
    iterations: int
    mechanism: str = DEFAULT_MECHANISM

    @property
    def start_time(self) -> float:
        return self.trajectory.start_time

    def summary(self) -> str:
        scaled = f"time-scaled x{1.0 / self.time_scale:.3f} slower" if self.time_scaled else "not time-scaled"
        figures = "".join(f", min {name.replace('_', ' ')} {value:.3f}" for name, value in self.margins.minimum.items())
        return (f"{self.trajectory.num_knots} knots, {self.duration:.3f} s, path {self.path.length:.4f} m, "
                f"{scaled}, peak {_effort_word(get_mechanism(self.mechanism))} "
                f"{100 * self.peak_torque_fraction:.1f}% of the limit "
                f"(allowed {100 * self.torque_fraction:.0f}%){figures}")


def knots_from_law(path: Path, law: TimeLaw, hold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Knot poses, velocities, accelerations (N, 3) of a law on a path, and the rest knots.

    The hold is rounded up to whole knots. At the law's rest times the velocity and
    acceleration are set to exactly zero (they are zero up to rounding).
    """
    h = law.knot_period
    n = int(round(law.motion_end / h)) + int(math.ceil(hold / h - 1e-9))   # checked by _check_knots
    t = h * np.arange(n + 1)
    s, sd, sdd, _ = law.evaluate(t)
    q, dq, ddq = path.evaluate(s)
    vel = dq * sd[:, None]
    acc = ddq * (sd * sd)[:, None] + dq * sdd[:, None]
    rest = np.unique(np.clip(np.round(law.rest_times / h).astype(int), 0, n))
    after = int(round(law.motion_end / h))
    vel[rest], acc[rest] = 0.0, 0.0
    vel[after:], acc[after:] = 0.0, 0.0
    return q, vel, acc, rest


def _check_knots(law: TimeLaw, hold: float, max_knots: int | None) -> None:
    """Refuse a law whose knots (as ``knots_from_law`` makes them) would exceed ``max_knots``;
    an absurdly long law is refused before its knot count is formed as an integer."""
    h = law.knot_period
    motion, rest = law.motion_end / h, hold / h
    limit = 1e15 if max_knots is None else max_knots
    count = (int(round(motion)) + int(math.ceil(rest - 1e-9)) + 1
             if math.isfinite(motion + rest) and motion + rest < 1e15 else math.inf)
    if count > limit:
        raise PlanningError(f"the plan would last {law.motion_end + hold:.6g} s, {count:.6g} knots at "
                            f"{h:g} s, more than the limit of {max_knots} knots (parameter max_knots)")


def _trajectory(path: Path, law: TimeLaw, start_time: float, hold: float) -> tuple[Trajectory, np.ndarray]:
    q, vel, acc, rest = knots_from_law(path, law, hold)
    traj = Trajectory(float(start_time), law.knot_period, q, vel, acc)
    rest_times = start_time + law.knot_period * rest
    return traj, rest_times


def _effort_word(mechanism: Mechanism) -> str:
    return EFFORT_WORDS.get(mechanism.drive_kind, "effort")


def spatial(mechanism: Mechanism) -> bool:
    """True when the mechanism's third task coordinate is a length like x (the Delta's z):
    then the time law's speed and acceleration limits bind the motion in space."""
    return mechanism.task[2].unit == mechanism.task[0].unit


def plan_path(path: Path, limits: Limits, model: Any, *, settings: PlannerSettings | None = None,
              start_time: float = 0.0, hold: float = 0.0, duration: float | None = None,
              max_knots: int | None = MAX_KNOTS) -> PlanResult:
    """Plan a feasible trajectory along a path.

    Args:
        path: the path (at rest at its start, corners and end).
        limits: time-law limits at scale 1.
        model: the nominal robot of any mechanism (its kinematics and margins for
            reachability, its dynamics and effort limits for the effort check).
        settings: planner settings (defaults if None).
        start_time: absolute sim time of the first knot [s].
        hold: rest at the end pose after the motion [s].
        duration: if given, the total duration [s] (motion plus hold, rounded to knots):
            the law is slowed to fill it, and a torque excess is refused.
        max_knots: most knots the trajectory may have (None: no limit).

    Raises:
        PlanningError: unreachable or near-singular path (segment and point named),
            a fixed duration that the limits or efforts cannot meet, more knots than
            ``max_knots``.
        LimitsError: invalid settings (a margin threshold the mechanism does not have).
    """
    settings = settings or PlannerSettings()
    if not (math.isfinite(hold) and hold >= 0.0):
        raise LimitsError(f"hold must be non-negative [s], got {hold}")
    if not math.isfinite(start_time):
        raise LimitsError(f"start_time must be finite [s], got {start_time}")
    margins = check_reachable(path, model, settings.margins)
    try:
        with np.errstate(all="ignore"):
            return _plan_reachable(path, limits, model, settings, start_time, hold, duration, max_knots, margins)
    except (OverflowError, ZeroDivisionError) as exc:
        # limits so small (or a scale so low) that the law's times leave the floating point range
        raise PlanningError(f"the time law cannot be formed with these limits ({limits.as_dict()}): {exc}") from None


def _plan_reachable(path: Path, limits: Limits, model: Any, settings: PlannerSettings, start_time: float,
                    hold: float, duration: float | None, max_knots: int | None, margins: MarginReport) -> PlanResult:
    """:func:`plan_path` after the reachability check."""
    mech = mechanism_of(model)
    efforts = f"{_effort_word(mech)}s"
    base = build_time_law(path, limits, settings.time_law, spatial=spatial(mech))
    h = settings.knot_period
    allowed = settings.torque_fraction

    def attempt(scale: float) -> tuple[TimeLaw, Trajectory, np.ndarray, TorqueReport]:
        law = base.timed(scale, h)
        _check_knots(law, hold_for(law), max_knots)
        traj, rest = _trajectory(path, law, start_time, hold_for(law))
        return law, traj, rest, torque_check(model, traj, settings.period, in_use=settings.in_use)

    if duration is None:
        def hold_for(law: TimeLaw) -> float:
            return hold
        scale, iterations, found = _scale_for_torque(attempt, allowed, settings, efforts)
    else:
        motion = _fixed_duration_motion(duration, hold, h)
        scale = _scale_for_duration(base, motion, h)

        def hold_for(law: TimeLaw) -> float:
            return max(0.0, duration - law.motion_end)
        found = attempt(scale)
        iterations = 1
        if found[3].peak_fraction > allowed * (1.0 + 1e-9):
            raise PlanningError(
                f"in the requested duration {duration:.3f} s the nominal {efforts} reach "
                f"{100 * found[3].peak_fraction:.1f}% of the drive limit at t = {found[3].peak_time:.3f} s, "
                f"more than the allowed {100 * allowed:.0f}%; ask for a longer duration")
    law, traj, rest, torque = found
    return PlanResult(
        trajectory=traj, path=path, time_law=law, limits=limits, time_scaled=scale < 1.0,
        time_scale=float(scale), peak_torque=torque.peak, peak_torque_fraction=torque.peak_fraction,
        torque_fraction=allowed, margins=margins, duration=traj.duration, hold=traj.duration - law.motion_end,
        rest_times=rest, iterations=iterations, mechanism=mech.name)


def _fixed_duration_motion(duration: float, hold: float, h: float) -> float:
    if not (math.isfinite(duration) and duration > 0.0):
        raise LimitsError(f"duration must be positive [s], got {duration}")
    motion = duration - hold
    if motion <= 0.0:
        raise LimitsError(f"duration {duration} s leaves no time for the motion after the hold {hold} s")
    return motion


def _scale_for_duration(base: BaseTimeLaw, motion: float, h: float) -> float:
    """The smallest scale whose motion still fits in ``motion`` seconds (the slowest law)."""
    fastest = base.timed(1.0, h).motion_end
    if fastest > motion + 1e-9:
        raise PlanningError(f"the limits need at least {fastest:.3f} s for the motion, "
                            f"{motion:.3f} s were asked")
    if not base.sections:
        return 1.0
    lo, hi = 1e-6, 1.0      # motion_end(lo) > motion >= motion_end(hi)
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if base.timed(mid, h).motion_end <= motion + 1e-9:
            hi = mid
        else:
            lo = mid
    return hi


def _scale_for_torque(attempt, allowed: float, settings: PlannerSettings, efforts: str = "torques"):
    """Largest scale (<= 1) whose peak torque fraction fits, aiming at [touch, 1] x allowed."""
    found = attempt(1.0)
    f = found[3].peak_fraction / allowed
    iterations = 1
    if f <= 1.0:
        return 1.0, iterations, found
    lo, best = 0.0, None                # feasible bracket end
    hi = 1.0                            # infeasible bracket end
    scale, exponent = 1.0, 2.0
    while iterations < settings.max_iterations:
        # torque grows about like scale^2 (inertia); aim a little inside the limit
        target = 0.5 * (1.0 + settings.touch)
        guess = scale * (target / f) ** (1.0 / exponent)
        if not (lo < guess < hi):
            guess = 0.5 * (lo + hi) if lo > 0.0 else 0.5 * hi
        prev_scale, prev_f = scale, f
        scale = guess
        trial = attempt(scale)
        iterations += 1
        f = trial[3].peak_fraction / allowed
        if f > 1.0:
            hi = scale
        else:
            lo, best = scale, trial
            if f >= settings.touch:
                return scale, iterations, trial
        if f > 0 and prev_f > 0 and abs(math.log(scale / prev_scale)) > 1e-9:
            exponent = min(4.0, max(0.5, math.log(f / prev_f) / math.log(scale / prev_scale)))
        if hi - lo < 1e-6 * hi and best is not None:
            break
    if best is None:
        raise PlanningError(f"no time scale down to {scale:.3g} brings the nominal {efforts} within "
                            f"{100 * allowed:.0f}% of the drive limit (last peak {100 * f * allowed:.1f}%)")
    return lo, iterations, best


# -- waypoints (path_request) ---------------------------------------------------------------
def waypoint_path(start, waypoints, blend_radius: float, *, mechanism: Mechanism | None = None) -> Path:
    """Lines through waypoints with circular blends at the inner corners.

    Args:
        start: start pose (3,) in task coordinates (the current reference): [m, m, rad] on
            the Crosshead (x, y, psi), [m, m, m] on the Delta (x, y, z).
        waypoints: (M, 3) poses visited in order; one equal to the start (in position and
            the third coordinate) at the front is skipped.
        blend_radius: radius of the arc replacing each inner corner [m]; 0 = stop at the
            corners. A blend is made smaller where the neighbouring lines are short.
        mechanism: names the task coordinates in messages (default: the Crosshead).

    The third coordinate moves along each line (smoothstep) from the previous waypoint's
    value to the next one's, and stays constant along the blends. A reversal of direction
    is a stop.

    Raises:
        PathError: no waypoint, non-finite values or coordinates beyond ``POSITION_LIMIT``,
            a waypoint that only changes the third coordinate (a pure rotation or lift has
            no arc length), a negative radius.
    """
    mech = mechanism or get_mechanism(DEFAULT_MECHANISM)
    third = mech.task[2]
    units = ", ".join(dict.fromkeys(c.unit for c in mech.task))
    # an angle turns, a length moves
    verb, motion = ("turns", "rotations") if third.unit == "rad" else ("moves", f"{third.name} motions")
    q0 = np.asarray(start, dtype=float).reshape(3)
    pts = np.asarray(waypoints, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise PathError(f"waypoints must be a non-empty (M, 3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = int(np.argmax(~np.all(np.isfinite(pts), axis=1)))
        raise PathError(f"waypoint {bad} is not finite: {pts[bad].tolist()}", segment=bad)
    far = np.abs(pts) > POSITION_LIMIT
    if far.any() or not np.all(np.abs(q0) <= POSITION_LIMIT):
        bad = int(np.argmax(far.any(axis=1))) if far.any() else -1
        what = f"waypoint {bad} {pts[bad].tolist()}" if bad >= 0 else f"start {q0.tolist()}"
        raise PathError(f"{what} lies beyond +-{POSITION_LIMIT:g} ({units}), far outside the workspace",
                        segment=max(bad, 0))
    if not (math.isfinite(blend_radius) and blend_radius >= 0.0):
        raise PathError(f"blend_radius must be non-negative [m], got {blend_radius}")
    chain = [q0]
    for i, p in enumerate(pts):
        if np.hypot(*(p[:2] - chain[-1][:2])) < MIN_LENGTH:
            if abs(p[2] - chain[-1][2]) > 1e-9:
                raise PathError(f"waypoint {i} only {verb} {third.name} from {chain[-1][2]:.4f} to {p[2]:.4f} "
                                f"{third.unit} at the same position: pure {motion} are not supported (paths are "
                                "in arc length)", segment=i)
            continue
        chain.append(p)
    if len(chain) < 2:
        raise PathError("every waypoint is at the start pose: nothing to do")
    nodes = np.array(chain)
    d = np.diff(nodes[:, :2], axis=0)
    lengths = np.hypot(d[:, 0], d[:, 1])
    u = d / lengths[:, None]
    # tangent length of the blend at each inner point
    tangents = np.zeros(len(nodes))
    turns = np.zeros(len(nodes))
    for i in range(1, len(nodes) - 1):
        cross = u[i - 1, 0] * u[i, 1] - u[i - 1, 1] * u[i, 0]
        turn = math.atan2(cross, float(u[i - 1] @ u[i]))
        turns[i] = turn
        if blend_radius > 0.0 and 1e-9 < abs(turn) < math.pi - 1e-3:
            tangents[i] = min(blend_radius * math.tan(abs(turn) / 2.0),
                              0.45 * lengths[i - 1], 0.45 * lengths[i])
    builder = PathBuilder(nodes[0], third=third)
    for i in range(1, len(nodes)):
        end = nodes[i, :2] - u[i - 1] * tangents[i]
        if np.hypot(*(end - builder.pose[:2])) >= MIN_LENGTH:
            builder.line_to(end[0], end[1], float(nodes[i, 2]))
        else:       # the two blends meet: the third coordinate still has to arrive
            if abs(builder.pose[2] - nodes[i, 2]) > 1e-9:
                raise PathError(f"waypoint {i - 1}: no room to change {third.name} between the blends",
                                segment=i - 1)
        if tangents[i] > 0.0:
            turn = turns[i]
            radius = tangents[i] / math.tan(abs(turn) / 2.0)
            side = np.array([-u[i - 1, 1], u[i - 1, 0]]) * math.copysign(1.0, turn)
            builder.arc(end + radius * side, turn)
    return builder.build()


def plan_continuation(previous: PlanResult | None, now: float, make_path: Callable[[np.ndarray], Path],
                      limits: Limits, model: Any, *, settings: PlannerSettings | None = None,
                      hold: float = 0.0, default_pose=None, max_knots: int | None = MAX_KNOTS) -> PlanResult:
    """Plan a new path from the reference state of a running plan at time ``now``.

    The new trajectory starts at the last knot of the running one at or before ``now``, so
    that from ``now`` on (and whenever the message reaches the controller) its reference is
    the running one's until the switch, with positions, velocities and accelerations
    continuous:
    - If the reference rests over that knot interval (before the start, during a stop's
      dwell, after the end), the new path starts at that pose.
    - Otherwise the running trajectory's knots are kept until its next rest knot (a stop
      or its end) and the new path starts there: the platform finishes the current
      section, then follows the new path.

    Args:
        previous: the running plan, or None (then the new path starts at ``default_pose``,
            by default the mechanism's home pose, at ``now``).
        now: the current sim time [s].
        make_path: builds the new path from its start pose (3,).
        limits, model, settings, hold, max_knots: as for :func:`plan_path` (``max_knots``
            bounds the spliced trajectory too).

    Raises:
        PlanningError, PathError: the new path is refused; ``previous`` stays valid.
    """
    settings = settings or PlannerSettings()
    if not math.isfinite(now):
        raise PlanningError(f"the present time must be finite [s], got {now}")
    if previous is None:
        pose = (mechanism_of(model).home_pose(model) if default_pose is None
                else np.asarray(default_pose, dtype=float))
        return plan_path(make_path(pose), limits, model, settings=settings, start_time=now, hold=hold,
                         max_knots=max_knots)
    old = previous.trajectory
    h = old.knot_period
    last = old.num_knots - 1
    k0 = int(math.floor((now - old.start_time) / h + 1e-9))
    t0 = old.start_time + k0 * h
    a, b = min(max(k0, 0), last), min(max(k0 + 1, 0), last)

    def rests(k: int) -> bool:
        return (np.max(np.abs(old.velocities[k])) <= REST_TOLERANCE
                and np.max(np.abs(old.accelerations[k])) <= REST_TOLERANCE)

    at_rest = rests(a) and rests(b) and np.array_equal(old.positions[a], old.positions[b])
    if at_rest:
        return plan_path(make_path(old.positions[a].copy()), limits, model, settings=settings,
                         start_time=t0, hold=hold, max_knots=max_knots)
    if abs(settings.knot_period - h) > 1e-12:
        raise PlanningError(f"knot_period {settings.knot_period} s differs from the running trajectory's "
                            f"{h} s while it moves; wait for a stop")
    rest_idx = np.round((previous.rest_times - old.start_time) / h).astype(int)
    later = rest_idx[rest_idx > k0]
    kr = int(later.min()) if later.size else last
    budget = None if max_knots is None else max_knots - (kr - k0)
    if budget is not None and budget < 1:
        raise PlanningError(f"the running trajectory keeps {kr - k0} knots until its next stop, the limit is "
                            f"{max_knots} knots (parameter max_knots)")
    new = plan_path(make_path(old.positions[kr].copy()), limits, model, settings=settings,
                    start_time=old.start_time + kr * h, hold=hold, max_knots=budget)
    traj = Trajectory(t0, h,
                      np.vstack([old.positions[k0:kr], new.trajectory.positions]),
                      np.vstack([old.velocities[k0:kr], new.trajectory.velocities]),
                      np.vstack([old.accelerations[k0:kr], new.trajectory.accelerations]))
    kept = previous.rest_times[(rest_idx > k0) & (rest_idx < kr)]
    return replace(new, trajectory=traj, duration=traj.duration,
                   rest_times=np.concatenate([kept, new.rest_times]))
