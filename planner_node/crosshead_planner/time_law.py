"""Jerk-limited time law s(t) along a path, within speed, acceleration and angular limits.

s is the arc length of the path in the (x, y) plane; "psi" is the third task coordinate
(segments.py), and omega_max, alpha_max limit its rate and acceleration (psi [rad/s,
rad/s^2] on the Crosshead, z [m/s, m/s^2] on the Delta 3-PRS).

The path splits at its stops (start, corners, end) into *sections* that run from rest to
rest. Each section is timed in two stages:

1. A velocity-limit curve over a fine arc-length grid, then a forward and a backward pass
   (the classical time-optimal construction in the (s, s_dot^2) plane) with a tangential
   acceleration bound per cell. This gives a profile of piecewise constant tangential
   acceleration a(t).
2. A moving average of width T over time (a box filter) of that profile. The filtered
   acceleration is a difference quotient of the velocity, so it is continuous, and the
   jerk is (a(t) - a(t - T)) / T, at most 2 a_max / T; T = 2 a_max / j_max makes that the
   jerk limit. A box filter keeps rest-to-rest sections at rest at both ends and covers
   the same distance, so the section ends exactly at the stop.

Why the limits hold after filtering: over a window of width T the path parameter moves
at most Delta = v_max T, so stage 1 uses limits *eroded* over +-Delta (the smallest speed
limit and the smallest acceleration bound within that distance). Every value the filter
averages then respects the limit at the filtered position.

How the limits combine: the speed limit V(s) is the smallest of v_max,
sqrt(c a_max / |kappa|) (c = ``centripetal_share``), omega_max / |psi'| and
sqrt(c_psi alpha_max / |psi''|). At speed V the centripetal part C = V^2 |kappa| is at most
c a_max and the psi'' part D = |psi''| V^2 at most c_psi alpha_max, so the tangential bound
is the smaller of sqrt(a_max^2 - C^2) (total acceleration sqrt(a_t^2 + (v^2 kappa)^2) <=
a_max) and (alpha_max - D) / |psi'| (alpha = psi'' v^2 + psi' a_t), with C, D and |psi'|
taken at their largest within +-Delta. On a line away from arcs the full a_max is
available. The jerk limit applies along the path (the third derivative of s), as DESIGN §9
asks; the centripetal acceleration may step where the curvature steps, and psi_ddot where
psi'' steps.

Spatial paths (``spatial=True``, for a third coordinate that is a length, the Delta's z):
v_max and a_max bind the motion in space, not only its (x, y) part. The path point moves
at s_dot w with w = sqrt(1 + psi'^2), and its acceleration s_ddot (p', psi') +
s_dot^2 (p'', psi'') has the normal part |(p'', psi'')| = sqrt(kappa^2 + psi''^2) =: K and a
cross term s_ddot s_dot^2 psi' psi''. The speed limit becomes v_max / w and K takes the
place of kappa; with C = s_dot^2 K and X = s_dot^2 |psi' psi''| taken at their largest
within +-Delta, |a|^2 <= w^2 s_ddot^2 + 2 X |s_ddot| + C^2 gives the tangential bound
(sqrt(X^2 + w^2 (a_max^2 - C^2)) - X) / w^2 (which is sqrt(a_max^2 - C^2) when psi' = 0).

Time scaling: the profile of limits (v, a, j, omega, alpha) scaled by (g, g^2, g^3, g, g^2)
is exactly the profile s(g t) (same shape, time stretched by 1/g). :meth:`BaseTimeLaw.timed`
applies such a scale, which is how the planner slows a path until the torques fit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from .errors import LimitsError
from .segments import Path


@dataclass(frozen=True)
class Limits:
    """Limits of the time law.

    Attributes:
        v_max: path speed [m/s]. a_max: total acceleration of the platform point
            (tangential and centripetal together) [m/s^2]. j_max: jerk along the path
            [m/s^3]. omega_max: |psi_dot|, the rate of the third task coordinate [rad/s or
            m/s]. alpha_max: |psi_ddot| [rad/s^2 or m/s^2].
    """

    v_max: float
    a_max: float
    j_max: float
    omega_max: float
    alpha_max: float

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise LimitsError(f"limit {f.name} must be a number, got {value!r}") from None
            if not math.isfinite(value) or value <= 0.0:
                raise LimitsError(f"limit {f.name} must be positive and finite, got {value}")
            object.__setattr__(self, f.name, value)

    def scaled(self, gamma: float) -> Limits:
        """Limits of the same law run 1/gamma times slower."""
        return Limits(self.v_max * gamma, self.a_max * gamma ** 2, self.j_max * gamma ** 3,
                      self.omega_max * gamma, self.alpha_max * gamma ** 2)

    def with_overrides(self, **values) -> Limits:
        """A copy with some limits replaced; None or 0 keeps the current value."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise LimitsError(f"unknown limit {unknown[0]} (expected one of {', '.join(sorted(names))})")
        return replace(self, **{k: v for k, v in values.items() if v not in (None, 0, 0.0)})

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class TimeLawSettings:
    """How the time law is built.

    Attributes:
        grid_spacing: arc-length cell of the velocity-limit grid [m].
        centripetal_share: c, the share of a_max the centripetal part may take (0..1).
        angular_share: share of alpha_max taken by psi'' v^2 (0..1).
        max_cells: cap on the grid size per section (a long section gets coarser cells).
    """

    grid_spacing: float = 5e-4
    centripetal_share: float = 0.7
    angular_share: float = 0.7
    max_cells: int = 20000

    def __post_init__(self):
        if not (math.isfinite(self.grid_spacing) and self.grid_spacing > 0):
            raise LimitsError(f"grid_spacing must be positive, got {self.grid_spacing}")
        for name in ("centripetal_share", "angular_share"):
            value = getattr(self, name)
            if not (0.0 < value < 1.0):
                raise LimitsError(f"{name} must be in (0, 1), got {value}")
        if self.max_cells < 8:
            raise LimitsError(f"max_cells must be at least 8, got {self.max_cells}")


@dataclass(frozen=True)
class SectionProfile:
    """One rest-to-rest section: the unfiltered profile and the filter width.

    Attributes:
        s_start, s_end: path arc lengths of the two stops [m].
        t: (n+1,) cell start times of the unfiltered profile [s].
        s: (n+1,) arc length relative to s_start at those times [m].
        v: (n+1,) path speed there [m/s]. a: (n,) constant acceleration per cell [m/s^2].
        p: (n+1,) integral of s over time from 0 [m s].
        window: width T of the box filter [s].
    """

    s_start: float
    s_end: float
    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    p: np.ndarray
    window: float

    @property
    def duration(self) -> float:
        """Filtered duration [s] (unfiltered plus the window)."""
        return float(self.t[-1] + self.window)

    def _raw(self, x: np.ndarray):
        """Unfiltered s, v, a and the integral of s at times x (M,)."""
        t, n = self.t, self.a.size
        length, t_end = self.s[-1], self.t[-1]
        i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, n - 1)
        tau = np.clip(x, 0.0, t_end) - t[i]
        s = self.s[i] + self.v[i] * tau + 0.5 * self.a[i] * tau * tau
        v = self.v[i] + self.a[i] * tau
        a = self.a[i].copy()
        p = self.p[i] + self.s[i] * tau + 0.5 * self.v[i] * tau * tau + self.a[i] * tau ** 3 / 6.0
        before, after = x < 0.0, x > t_end
        s[before], v[before], a[before], p[before] = 0.0, 0.0, 0.0, 0.0
        s[after], v[after], a[after] = length, 0.0, 0.0
        p[after] = self.p[-1] + length * (x[after] - t_end)
        return s, v, a, p

    def evaluate(self, u) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Filtered s (absolute path arc length), s_dot, s_ddot, s_dddot at times u (M,) [s].

        u counts from the section's start; outside [0, duration] the section is at rest.
        """
        u = np.asarray(u, dtype=float)
        w = self.window
        s1, v1, a1, p1 = self._raw(u)
        s0, v0, a0, p0 = self._raw(u - w)
        return self.s_start + (p1 - p0) / w, (s1 - s0) / w, (v1 - v0) / w, (a1 - a0) / w


@dataclass(frozen=True)
class TimeLaw:
    """A timed law: sections placed on a knot grid at a time scale.

    Attributes:
        sections: the section profiles (base time). scale: g, the time-scaling factor
            (1 = as fast as the limits allow, < 1 slower). starts: (K,) start time of each
            section relative to the law's start [s], multiples of ``knot_period``.
        knot_period: grid the sections start on [s]. motion_end: when the last section
            ends [s] (a multiple of ``knot_period``).
    """

    sections: tuple[SectionProfile, ...]
    scale: float
    starts: np.ndarray
    knot_period: float
    motion_end: float
    path_length: float

    @property
    def rest_times(self) -> np.ndarray:
        """Times [s] (relative) where the law is at rest: each section's start and the end."""
        return np.concatenate([self.starts, [self.motion_end]])

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """s, s_dot, s_ddot, s_dddot at times t (M,) relative to the law's start."""
        t = np.asarray(t, dtype=float).reshape(-1)
        s, sd, sdd, sddd = (np.zeros(t.size) for _ in range(4))
        if not self.sections:
            return s, sd, sdd, sddd
        g = self.scale
        k = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.sections) - 1)
        for i in np.unique(k):
            sel = k == i
            sec = self.sections[i]
            u = np.clip(g * (t[sel] - self.starts[i]), 0.0, sec.duration)
            a, b, c, d = sec.evaluate(u)
            s[sel], sd[sel], sdd[sel], sddd[sel] = a, b * g, c * g * g, d * g ** 3
        before = t < 0.0
        s[before], sd[before], sdd[before], sddd[before] = 0.0, 0.0, 0.0, 0.0
        return s, sd, sdd, sddd


@dataclass(frozen=True)
class BaseTimeLaw:
    """Section profiles at scale 1; :meth:`timed` places them on a knot grid at a scale."""

    sections: tuple[SectionProfile, ...]
    limits: Limits
    path_length: float

    @property
    def duration(self) -> float:
        """Sum of the section durations at scale 1 (no knot alignment) [s]."""
        return float(sum(sec.duration for sec in self.sections))

    def timed(self, scale: float, knot_period: float) -> TimeLaw:
        """The law run 1/scale times slower, each section starting on the knot grid.

        A stop lasts until the next knot (at most one knot period), so every rest point
        is a knot.
        """
        if not (0.0 < scale <= 1.0 + 1e-12):
            raise LimitsError(f"time scale must be in (0, 1], got {scale}")
        starts, t = [], 0.0
        for sec in self.sections:
            starts.append(t)
            t = knot_period * math.ceil((t + sec.duration / scale) / knot_period - 1e-9)
        return TimeLaw(self.sections, float(scale), np.array(starts, dtype=float), float(knot_period),
                       float(t), self.path_length)


def _grid(path: Path, s_start: float, s_end: float, spacing: float, max_cells: int):
    """Cell edges over [s_start, s_end] with every segment end on an edge, and per-cell
    worst |kappa|, |psi'|, |psi''| (each evaluated inside the cell's own segment)."""
    first = int(path.segment_index(np.array([s_start + 1e-12]))[0])
    last = int(path.segment_index(np.array([s_end - 1e-12]))[0])
    total = s_end - s_start
    spacing = max(spacing, total / max_cells)
    edges, kappa, dpsi, ddpsi = [np.zeros(1) + s_start], [], [], []
    for i in range(first, last + 1):
        seg = path.segments[i]
        n = max(2, int(math.ceil(seg.length / spacing)))
        local = np.linspace(0.0, seg.length, n + 1)
        edges.append(path.offsets[i] + local[1:])
        pts = np.concatenate([local[:-1], 0.5 * (local[:-1] + local[1:]), local[1:]])
        k = np.abs(seg.curvature(pts)).reshape(3, n).max(axis=0)
        _, d1, d2 = seg.psi.evaluate(pts)
        d1, d2 = np.abs(d1).reshape(3, n), np.abs(d2).reshape(3, n)
        # samples are at most a quarter cell from any point of the cell: bound the
        # values between them by the slope (psi'' for psi', sample differences for psi'')
        quarter = 0.25 * seg.length / n
        kappa.append(k)
        dpsi.append(d1.max(axis=0) + 1.5 * quarter * d2.max(axis=0))
        ddpsi.append(d2.max(axis=0) + np.abs(np.diff(d2, axis=0)).max(axis=0))
    return (np.concatenate(edges), np.concatenate(kappa), np.concatenate(dpsi), np.concatenate(ddpsi))


def _sliding(values: np.ndarray, half: int, op) -> np.ndarray:
    """np.minimum or np.maximum over a window of +-half cells (edges replicated), O(n)."""
    if half <= 0:
        return values.copy()
    size = 2 * min(half, values.size) + 1
    filt = minimum_filter1d if op is np.minimum else maximum_filter1d
    return filt(values, size=size, mode="nearest")


def _section(path: Path, s_start: float, s_end: float, limits: Limits,
             settings: TimeLawSettings, spatial: bool = False) -> SectionProfile:
    edges, kappa, dpsi, ddpsi = _grid(path, s_start, s_end, settings.grid_spacing, settings.max_cells)
    ds = np.diff(edges)
    c_a, c_w = settings.centripetal_share, settings.angular_share
    stretch = np.sqrt(1.0 + dpsi * dpsi)
    if spatial:
        # speed and normal acceleration of the point in space (module docstring)
        speed, bend = limits.v_max / stretch, np.hypot(kappa, ddpsi)
    else:
        speed, bend = np.full(ds.size, limits.v_max), kappa
    with np.errstate(divide="ignore"):
        v_raw = np.minimum.reduce([
            speed,
            np.sqrt(c_a * limits.a_max / bend),
            limits.omega_max / dpsi,
            np.sqrt(c_w * limits.alpha_max / ddpsi),
        ])
    # centripetal and psi'' v^2 parts the speed limit allows (at most c a_max, c_psi alpha_max)
    centripetal = np.minimum(v_raw ** 2 * bend, c_a * limits.a_max)
    angular = np.minimum(v_raw ** 2 * ddpsi, c_w * limits.alpha_max)
    window = 2.0 * limits.a_max / limits.j_max
    # the filter mixes values up to v_max * window apart along the path: erode over that
    half = int(math.ceil(limits.v_max * window / ds.min())) + 1
    v_cell = _sliding(v_raw, half, np.minimum)
    if spatial:
        w_top = _sliding(stretch, half, np.maximum)
        cross = _sliding(v_raw ** 2 * dpsi * ddpsi, half, np.maximum)
        room = limits.a_max ** 2 - _sliding(centripetal, half, np.maximum) ** 2
        a_circle = (np.sqrt(cross * cross + w_top * w_top * room) - cross) / (w_top * w_top)
    else:
        a_circle = np.sqrt(limits.a_max ** 2 - _sliding(centripetal, half, np.maximum) ** 2)
    with np.errstate(divide="ignore"):
        a_psi = (limits.alpha_max - _sliding(angular, half, np.maximum)) / _sliding(dpsi, half, np.maximum)
    a_cell = np.minimum(a_circle, a_psi)
    w_lim = np.empty(edges.size)
    w_lim[1:-1] = np.minimum(v_cell[:-1], v_cell[1:]) ** 2
    w_lim[0] = w_lim[-1] = 0.0
    w = _passes(w_lim, a_cell, ds)
    v = np.sqrt(w)
    a = (w[1:] - w[:-1]) / (2.0 * ds)
    dt = 2.0 * ds / (v[:-1] + v[1:])
    t = np.concatenate([[0.0], np.cumsum(dt)])
    s_rel = edges - s_start
    p = np.concatenate([[0.0], np.cumsum(s_rel[:-1] * dt + 0.5 * v[:-1] * dt ** 2 + a * dt ** 3 / 6.0)])
    return SectionProfile(float(s_start), float(s_end), t, s_rel, v, a, p, float(window))


def _passes(w_lim: np.ndarray, a_cell: np.ndarray, ds: np.ndarray) -> np.ndarray:
    """Forward and backward passes on squared speed: |w[i+1] - w[i]| <= 2 a_cell[i] ds[i]."""
    w = w_lim.tolist()
    step = (2.0 * a_cell * ds).tolist()
    n = len(w)
    for i in range(n - 1):
        reach = w[i] + step[i]
        if reach < w[i + 1]:
            w[i + 1] = reach
    for i in range(n - 2, -1, -1):
        reach = w[i + 1] + step[i]
        if reach < w[i]:
            w[i] = reach
    return np.array(w)


def build_time_law(path: Path, limits: Limits, settings: TimeLawSettings | None = None, *,
                   spatial: bool = False) -> BaseTimeLaw:
    """Time every rest-to-rest section of a path at scale 1.

    Args:
        path: the path; its stops (start, corners, end) are where the law is at rest.
        limits: the limits of the time law.
        settings: grid and limit split (defaults if None).
        spatial: the third coordinate is a length (a height z): v_max and a_max bind the
            motion in space (module docstring); False for an angle (the Crosshead's psi).
    """
    settings = settings or TimeLawSettings()
    stops = path.stops
    sections = tuple(_section(path, float(a), float(b), limits, settings, spatial)
                     for a, b in zip(stops[:-1], stops[1:]) if b - a > 0.0)
    return BaseTimeLaw(sections, limits, path.length)
