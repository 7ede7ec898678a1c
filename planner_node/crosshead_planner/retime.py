"""Re-timing the rest of a running trajectory for the drives left after a drive fault.

The path stays (so do its workspace margins); only its clock changes. From the switch time
t_s on, the new reference is the old one read on a slower clock tau(t):

    q(t) = q_old(tau),   q_dot = q_dot_old(tau) tau',   q_ddot = q_ddot_old(tau) tau'^2 + q_dot_old(tau) tau''.

The rate tau' falls from 1 at t_s to the scale g over the transition T along a half cosine,
so tau'' is zero at both ends of it: position, velocity and acceleration are continuous at
the switch, and the old trajectory's knots up to t_s stay as they were. After the
transition tau' = g: velocities scale with g and inertial efforts with g^2, the same family
as the planner's own time scaling. The efforts are those of the drives still in use (the
failed ones commanded zero; with three drives on three coordinates, the one solution).

g is the largest scale at which the drives in use stay within ``torque_fraction`` of their
limits after the transition; T is the one of ``TRANSITIONS`` that asks the least beyond
the limits during it, then the lowest peak (its first instants still need what the old
timing needed: a fault does not wait for a slow section). When no scale down to
``MIN_SCALE`` fits, the same law with g = 0 stops the platform on its path and holds there
(the re-timing is refused, the robot stays put).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from crosshead_model.mechanism import mechanism_of
from crosshead_model.trajectory import Trajectory

from .errors import PlanningError
from .feasibility import torque_check

#: Transition lengths tried [s]: a short one slows down before the fast sections, a long one
#: needs little force for the slowing itself.
TRANSITIONS = (0.02, 0.035, 0.05, 0.1, 0.2)
#: Below this scale the re-timing is refused and the platform stops on its path.
MIN_SCALE = 0.05
#: Scale search: relative width at which the bisection stops.
SCALE_TOLERANCE = 0.01
#: Samples of the old trajectory per control period in the scale search.
OVERSAMPLE = 2
#: Exact checks of the result that may still lower the scale.
REFINE = 3


@dataclass(frozen=True)
class RetimeResult:
    """The rest of a trajectory re-timed for the drives in use.

    Attributes:
        trajectory: starts at ``switch_time`` (a knot of the old one), same knot period.
        switch_time: where the new timing takes over [s].
        time_scale: g after the transition (0: a stop on the path).
        transition: T [s].
        stopped: no scale fitted: the trajectory stops on its path and holds.
        peak_fraction: largest effort / limit of the drives in use after the transition.
        transition_fraction: largest effort / limit during the transition.
        old_fraction: largest effort / limit the old timing would need from the switch on
            with the same drives.
        in_use: the drives that carry the platform (n,) bool.
    """

    trajectory: Trajectory
    switch_time: float
    time_scale: float
    transition: float
    stopped: bool
    peak_fraction: float
    transition_fraction: float
    old_fraction: float
    in_use: np.ndarray

    def summary(self) -> str:
        drives = ", ".join(str(i + 1) for i in np.flatnonzero(self.in_use))
        how = (f"stopped on the path (no time scale down to {MIN_SCALE} fits)" if self.stopped
               else f"time-scaled x{1.0 / self.time_scale:.2f} slower")
        return (f"re-timed from t = {self.switch_time:.3f} s for drives {drives}: {how} after a "
                f"{1e3 * self.transition:.0f} ms transition; peak effort {100 * self.peak_fraction:.0f}% "
                f"of the limit (transition {100 * self.transition_fraction:.0f}%, the old timing "
                f"{100 * self.old_fraction:.0f}%), ends at {self.trajectory.end_time:.3f} s")


def _transition_span(g: float, big_t: float) -> float:
    """Old time that passes over the transition [s]."""
    return g * big_t + 0.5 * (1.0 - g) * big_t


def _old_elapsed(u, g: float, big_t: float):
    """Old time passed ``u`` seconds into the transition (the integral of its rate)."""
    return g * u + (1.0 - g) * (0.5 * u + big_t / (2.0 * math.pi) * np.sin(math.pi * u / big_t))


def warp(old: Trajectory, switch_time: float, scale: float, transition: float) -> Trajectory:
    """The old trajectory from ``switch_time`` on, on the clock of the module docstring."""
    h = old.knot_period
    g, big_t = float(scale), float(transition)
    # path time left from the switch; after the transition the clock runs at g
    left = max(old.end_time - switch_time, 0.0)
    during = _transition_span(g, big_t)
    if g > 0.0:
        total = big_t + max(left - during, 0.0) / g
    else:
        total = big_t
    n = int(math.ceil(total / h - 1e-9)) + 1
    u = h * np.arange(n)
    inside = u < big_t
    phase = np.where(inside, math.pi * u / big_t, math.pi)
    rate = g + (1.0 - g) * 0.5 * (1.0 + np.cos(phase))
    rate_dot = np.where(inside, -(1.0 - g) * math.pi / (2.0 * big_t) * np.sin(phase), 0.0)
    elapsed = np.where(inside, _old_elapsed(u, g, big_t), during + g * (u - big_t))
    q, qd, qdd = old.sample_many(switch_time + elapsed)
    vel = qd * rate[:, None]
    acc = qdd * (rate ** 2)[:, None] + qd * rate_dot[:, None]
    return Trajectory(switch_time, h, q, vel, acc)


def new_time(old_time: float, switch_time: float, scale: float, transition: float) -> float:
    """When the re-timed reference reaches the point the old one reached at ``old_time`` [s]
    (the inverse of tau; a point beyond where a stop ends maps to the stop's end)."""
    passed = old_time - switch_time
    if passed <= 0.0:
        return old_time
    g, big_t = float(scale), float(transition)
    during = _transition_span(g, big_t)
    if passed >= during:
        return switch_time + big_t + ((passed - during) / g if g > 0.0 else 0.0)
    lo, hi = 0.0, big_t       # tau - t_s grows monotonically over the transition
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _old_elapsed(mid, g, big_t) < passed:
            lo = mid
        else:
            hi = mid
    return switch_time + 0.5 * (lo + hi)


def retime(old: Trajectory, model: Any, in_use, switch_time: float, *, period: float,
           torque_fraction: float) -> RetimeResult:
    """Re-time ``old`` from ``switch_time`` for the drives ``in_use`` (see the module docstring).

    Raises:
        PlanningError: the drives in use cannot carry the platform, the switch time is not on
            the trajectory's knot grid, or a pose of the rest is unreachable (it was reachable
            when planned: a changed model).
    """
    use = np.asarray(in_use, dtype=bool)
    mech = mechanism_of(model)
    if use.shape != (mech.num_drives,) or use.sum() < mech.num_task:
        raise PlanningError(f"{int(use.sum())} drives in use of {mech.num_drives} cannot carry the platform's "
                            f"{mech.num_task} coordinates")
    k = (switch_time - old.start_time) / old.knot_period
    if abs(k - round(k)) > 1e-6:
        raise PlanningError(f"switch time {switch_time} s is not a knot of the running trajectory")
    h = old.knot_period

    def part(traj: Trajectory, first: int, last: int | None = None) -> Trajectory:
        return Trajectory(traj.start_time + first * h, h, traj.positions[first:last],
                          traj.velocities[first:last], traj.accelerations[first:last])

    def fraction(traj: Trajectory) -> float:
        return torque_check(model, traj, period, in_use=use).peak_fraction

    rest = part(old, int(round(k))) if k < old.num_knots - 1 else Trajectory.hold(old.positions[-1], switch_time, h)
    old_fraction = fraction(rest)
    # a transition T passes T (1 + g) / 2 of old time; the steady part from T_min / 2 on
    # covers the path of every transition and scale
    scale = _largest_scale(model, rest, use, period, torque_fraction, skip=0.5 * TRANSITIONS[0])
    stopped = scale is None
    g = 0.0 if stopped else scale
    best = None
    for big_t in TRANSITIONS:
        traj = warp(old, switch_time, g, big_t)
        n = min(int(math.ceil(big_t / h - 1e-9)) + 1, traj.num_knots)
        # the first instants need what the old timing needed; the transition that asks the
        # least beyond the limits (then the lowest peak) slows down best
        frac = np.abs(mech.inverse_dynamics_batch(model, traj.positions[:n], traj.velocities[:n],
                                                  traj.accelerations[:n], in_use=use)) / mech.effort_limit(model)
        if not np.all(np.isfinite(frac)):
            raise PlanningError("a pose of the rest of the trajectory is unreachable")
        score = (float(np.maximum(frac.max(axis=1) - 1.0, 0.0).sum()), float(frac.max()))
        if best is None or score < best[0]:
            best = (score, big_t, traj, n)
    assert best is not None
    (_, peak_during), big_t, traj, n = best
    after = 0.0 if stopped or n >= traj.num_knots else fraction(part(traj, n - 1))
    for _ in range(REFINE):
        # the search's samples can miss a peak between them: the efforts grow about like g^2
        if stopped or after <= torque_fraction * (1.0 + 1e-3) or g <= MIN_SCALE:
            break
        g = max(MIN_SCALE, g * math.sqrt(torque_fraction / after) * (1.0 - SCALE_TOLERANCE))
        traj = warp(old, switch_time, g, big_t)
        peak_during = fraction(part(traj, 0, n))
        after = fraction(part(traj, n - 1))
    return RetimeResult(trajectory=traj, switch_time=float(switch_time), time_scale=float(g),
                        transition=float(big_t), stopped=stopped, peak_fraction=float(after),
                        transition_fraction=float(peak_during), old_fraction=float(old_fraction), in_use=use)


def _largest_scale(model: Any, rest: Trajectory, use: np.ndarray, period: float, allowed: float,
                   skip: float) -> float | None:
    """Largest g in [MIN_SCALE, 1] at which the rest of the path, read at the steady rate g
    (from ``skip`` seconds of old time on), keeps the drives in use within ``allowed`` of their
    limits; None when not even MIN_SCALE does.

    At a point of the path read at rate g the efforts are g^2 A + B + f: A from the inertial
    and velocity terms (M q_ddot + c, both quadratic in the rate), B from gravity, f the
    friction, odd in the rates (c is even: the two are told apart by reversing the rates) and
    shrinking with the speed, so |f| at rate 1 bounds it. Solved per sample by bisection.
    """
    mech = mechanism_of(model)
    # read slower, the control instants fall between the old ones, where the interpolation
    # between knots can reach further than at them: sample the old time finer
    step = period / OVERSAMPLE
    times = rest.start_time + step * np.arange(int(math.floor(rest.duration / step + 1e-9)) + 1)
    times = times[times >= rest.start_time + skip - 1e-12]
    if times.size == 0:
        return 1.0
    q, qd, qdd = rest.sample_many(times)
    zero = np.zeros_like(qd)
    gravity = mech.inverse_dynamics_batch(model, q, zero, zero, in_use=use)
    forward = mech.inverse_dynamics_batch(model, q, qd, zero, in_use=use)
    backward = mech.inverse_dynamics_batch(model, q, -qd, zero, in_use=use)
    inertial = mech.inverse_dynamics_batch(model, q, zero, qdd, in_use=use) - gravity
    if not (np.all(np.isfinite(forward)) and np.all(np.isfinite(inertial))):
        raise PlanningError("a pose of the rest of the trajectory is unreachable")
    quadratic = inertial + 0.5 * (forward + backward) - gravity
    friction = np.abs(0.5 * (forward - backward))
    limit = allowed * mech.effort_limit(model)[use]
    a, b, f = quadratic[:, use], gravity[:, use], friction[:, use]

    def fits(g: float) -> bool:
        return bool(np.all(np.abs(g * g * a + b) + f <= limit))

    if fits(1.0):
        return 1.0
    if not fits(MIN_SCALE):
        return None
    lo, hi = MIN_SCALE, 1.0
    while hi - lo > SCALE_TOLERANCE * hi:
        mid = math.sqrt(lo * hi)
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo


def switch_knot(old: Trajectory, earliest: float) -> float:
    """The first knot time of ``old`` at or after ``earliest`` (its start when earlier)."""
    k = max(0, math.ceil((earliest - old.start_time) / old.knot_period - 1e-9))
    return old.start_time + k * old.knot_period


#: Drive fault kinds after which the rest is re-timed (the drive is commanded zero and the
#: platform still moves freely; a locked drive stops it instead).
RETIMED_KINDS = ("torque_loss", "torque_gain")
#: Default time from the state that showed a drive fault to the switch [s]: the new
#: trajectory must reach the controller before it (the switch lands on the next knot). The
#: controller reports a drive at the step it commands it zero: the switch comes at most
#: 42 ms after the detection.
DEFAULT_LEAD = 0.04
#: Default share of the drive limits the re-timed rest may use.
DEFAULT_FRACTION = 0.8


def retime_after_fault(running: Trajectory, model: Any, in_use, now: float, *, period: float,
                       lead: float = DEFAULT_LEAD, torque_fraction: float = DEFAULT_FRACTION) -> RetimeResult | None:
    """Re-time ``running`` for the drives ``in_use`` after a drive fault learnt of at ``now``
    [s]: from its first knot ``lead`` seconds later on. None when it has ended by then (it
    holds its last knot, at rest)."""
    switch = switch_knot(running, now + lead)
    if switch >= running.end_time - 1e-12:
        return None
    return retime(running, model, in_use, switch, period=period, torque_fraction=torque_fraction)
