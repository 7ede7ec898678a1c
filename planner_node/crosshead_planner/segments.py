"""Path segments (line, arc), profiles of the third task coordinate, the arc-length path.

A path is a chain of segments in the (x, y) plane, each parameterised by its own arc length
s in [0, length] [m], together with a profile psi(s) of the mechanism's third task
coordinate. In this module "psi" names that coordinate whatever the mechanism: the
platform's orientation psi [rad] on the Crosshead, the height z [m] on the Delta 3-PRS (a
helix is an arc with a :class:`Ramp`). The pose along the path is q(s) = (x(s), y(s),
psi(s)); its first and second derivatives with respect to s feed the time law
(time_law.py): q_dot = q'(s) s_dot and q_ddot = q''(s) s_dot^2 + q'(s) s_ddot.

Where two segments meet, positions and psi must agree (checked, the error names the
segment). Curvature may step there (a line meeting an arc, DESIGN §9). Where the tangent
direction or the psi slope psi'(s) jumps, the path has a *corner*: a finite acceleration is
only possible if the platform stops there, so the path reports those joins as stops.

Error messages name the third coordinate by the :class:`Coordinate` a path is given
(``third``; psi [rad] unless told otherwise).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from crosshead_model.mechanism import Coordinate

from .errors import PathError

#: Positions closer than this join [m]; psi values closer than this agree [rad or m].
JOIN_TOLERANCE = 1e-6
#: A tangent turning more than this at a join is a corner [rad].
CORNER_ANGLE = 1e-6
#: A psi slope jumping more than this at a join is a corner [rad/m or m/m].
PSI_SLOPE_JUMP = 1e-6
#: Shortest segment [m].
MIN_LENGTH = 1e-6
#: The third coordinate when a path is not told otherwise (the Crosshead's).
PSI = Coordinate("psi", "rad")


# -- profiles of the third coordinate ----------------------------------------------------------
class PsiProfile(Protocol):
    """The third task coordinate along one segment as a function of the segment's arc length."""

    def evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """psi, dpsi/ds, d2psi/ds2 at local arc lengths s (N,) [m] -> three (N,) arrays."""


@dataclass(frozen=True)
class PsiBlend:
    """psi moves from ``start`` to ``end`` [rad or m] along a quintic smoothstep.

    The slope and curvature of the smoothstep vanish at both ends, so psi'(s) is
    continuous (zero) where this segment meets another: no angular-rate step at the join.
    """

    start: float
    end: float
    length: float

    def evaluate(self, s):
        u = np.clip(np.asarray(s, dtype=float) / self.length, 0.0, 1.0)
        d = self.end - self.start
        psi = self.start + d * u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)
        dpsi = d * 30.0 * u * u * (1.0 - u) ** 2 / self.length
        ddpsi = d * 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / self.length ** 2
        return psi, dpsi, ddpsi


@dataclass(frozen=True)
class PsiSine:
    """psi = mean + amplitude sin(2 pi (offset + s) / wavelength).

    ``offset`` [m] is where the segment starts along the sine, e.g. the arc length within
    the lap for the stadium's psi = 0.3 sin(2 pi s / L).
    """

    amplitude: float
    wavelength: float
    offset: float = 0.0
    mean: float = 0.0

    def evaluate(self, s):
        w = 2.0 * np.pi / self.wavelength
        arg = w * (self.offset + np.asarray(s, dtype=float))
        return (self.mean + self.amplitude * np.sin(arg), self.amplitude * w * np.cos(arg),
                -self.amplitude * w * w * np.sin(arg))


@dataclass(frozen=True)
class Ramp:
    """psi rises linearly from ``start`` to ``end`` [rad or m] over ``length`` [m].

    The slope (end - start) / length is constant, so it steps where the segment meets one
    of another slope: the path reports such a join as a corner (a stop). Two ramps of the
    same slope join smoothly (the turns of a helix).
    """

    start: float
    end: float
    length: float

    def evaluate(self, s):
        s = np.asarray(s, dtype=float)
        slope = (self.end - self.start) / self.length
        u = np.clip(s / self.length, 0.0, 1.0)
        return self.start + (self.end - self.start) * u, np.full(s.shape, slope), np.zeros(s.shape)


@dataclass(frozen=True)
class Sine:
    """A psi sine to be placed on a path by :class:`PathBuilder` (its offset follows).

    psi = mean + amplitude sin(2 pi s / wavelength + phase), s counted from the last
    :meth:`PathBuilder.mark` (the lap start).
    """

    amplitude: float
    wavelength: float
    phase: float = 0.0
    mean: float = 0.0


@dataclass(frozen=True)
class RampTo:
    """A :class:`Ramp` to ``end`` [rad or m] to be placed on a path by :class:`PathBuilder`
    (it starts at the current value and spans the new segment)."""

    end: float


PsiSpec = None | float | Sine | RampTo


# -- segments --------------------------------------------------------------------------------
@dataclass(frozen=True)
class LineSegment:
    """A straight segment from ``start`` to ``end`` (2,) [m] with a profile of the third coordinate."""

    start: np.ndarray
    end: np.ndarray
    psi: PsiProfile
    kind: str = field(default="line", init=False)

    def __post_init__(self):
        object.__setattr__(self, "start", _point(self.start, "line start"))
        object.__setattr__(self, "end", _point(self.end, "line end"))
        if self.length < MIN_LENGTH:
            raise PathError(f"line from {self.start.tolist()} to {self.end.tolist()} is shorter than "
                            f"{MIN_LENGTH} m")

    @property
    def length(self) -> float:
        return float(np.hypot(*(self.end - self.start)))

    @property
    def direction(self) -> np.ndarray:
        return (self.end - self.start) / self.length

    def evaluate(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, dp/ds, d2p/ds2 at local arc lengths s (N,) -> three (N, 2) arrays."""
        s = np.asarray(s, dtype=float)
        u = self.direction
        p = self.start + s[:, None] * u
        return p, np.broadcast_to(u, p.shape).copy(), np.zeros_like(p)

    def curvature(self, s) -> np.ndarray:
        """Signed curvature (N,) [1/m] (positive turning left)."""
        return np.zeros(np.shape(s))


@dataclass(frozen=True)
class ArcSegment:
    """A circular arc about ``centre`` (2,) [m] of ``radius`` [m].

    It starts at polar angle ``start_angle`` [rad] about the centre and turns through
    ``sweep`` [rad] (positive counter-clockwise); |sweep| <= 2 pi.
    """

    centre: np.ndarray
    radius: float
    start_angle: float
    sweep: float
    psi: PsiProfile
    kind: str = field(default="arc", init=False)

    def __post_init__(self):
        object.__setattr__(self, "centre", _point(self.centre, "arc centre"))
        for name in ("radius", "start_angle", "sweep"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise PathError(f"arc {name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.radius < MIN_LENGTH:
            raise PathError(f"arc radius must be at least {MIN_LENGTH} m, got {self.radius}")
        if abs(self.sweep) > 2.0 * np.pi + 1e-12:
            raise PathError(f"arc sweep must be within +-2 pi rad, got {self.sweep}")
        if self.length < MIN_LENGTH:
            raise PathError(f"arc of radius {self.radius} m through {self.sweep} rad is shorter "
                            f"than {MIN_LENGTH} m")

    @property
    def length(self) -> float:
        return self.radius * abs(self.sweep)

    @property
    def turn(self) -> float:
        """+1 counter-clockwise, -1 clockwise."""
        return 1.0 if self.sweep > 0 else -1.0

    @property
    def start(self) -> np.ndarray:
        return self.evaluate(np.zeros(1))[0][0]

    @property
    def end(self) -> np.ndarray:
        return self.evaluate(np.array([self.length]))[0][0]

    def evaluate(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, dp/ds, d2p/ds2 at local arc lengths s (N,) -> three (N, 2) arrays."""
        s = np.asarray(s, dtype=float)
        theta = self.start_angle + self.turn * s / self.radius
        c, sn = np.cos(theta), np.sin(theta)
        p = self.centre + self.radius * np.column_stack([c, sn])
        dp = self.turn * np.column_stack([-sn, c])
        ddp = -np.column_stack([c, sn]) / self.radius
        return p, dp, ddp

    def curvature(self, s) -> np.ndarray:
        return np.full(np.shape(s), self.turn / self.radius)


Segment = LineSegment | ArcSegment


def _point(value, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=float)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise PathError(f"{name} must be 2 finite numbers [m], got {value!r}")
    return p


def _angle_between(u: np.ndarray, v: np.ndarray) -> float:
    return float(abs(np.arctan2(u[0] * v[1] - u[1] * v[0], u @ v)))


# -- the path --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Join:
    """Where segment ``index - 1`` meets segment ``index``.

    Attributes:
        index: index of the later segment. s: path arc length of the join [m].
        turn: tangent direction change [rad]. psi_slope_jump: jump of psi'(s) [rad/m or m/m].
        curvature_step: signed curvature after minus before [1/m].
        corner: the platform must stop here (turn or psi slope jump).
    """

    index: int
    s: float
    turn: float
    psi_slope_jump: float
    curvature_step: float
    corner: bool


class Path:
    """A chain of joined segments from a start pose, parameterised by arc length.

    Args:
        start: start pose (3,) [m, m, and the third coordinate's unit].
        segments: the segments in order; each must start where the previous ends, with
            the same psi (the first where ``start`` is).
        third: name and unit of the third coordinate, for messages.

    Raises:
        PathError: a segment does not join its predecessor; ``segment`` is its index.
    """

    def __init__(self, start, segments: Sequence[Segment] = (), *, third: Coordinate = PSI):
        self.third = third
        q0 = np.asarray(start, dtype=float)
        if q0.shape != (3,) or not np.all(np.isfinite(q0)):
            raise PathError(f"start pose must be 3 finite numbers (x, y, {third.name}), got {start!r}")
        self.start = q0
        self.segments = tuple(segments)
        lengths = np.array([seg.length for seg in self.segments], dtype=float)
        self.offsets = np.concatenate([[0.0], np.cumsum(lengths)])
        self.joins = self._check_joins()

    @property
    def length(self) -> float:
        return float(self.offsets[-1])

    @property
    def end(self) -> np.ndarray:
        """End pose (3,)."""
        if not self.segments:
            return self.start.copy()
        return self.evaluate(np.array([self.length]))[0][0]

    def _segment_ends(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Pose and its s-derivative at the start and end of a segment, (2, 3) each."""
        seg = self.segments[index]
        s = np.array([0.0, seg.length])
        p, dp, _ = seg.evaluate(s)
        psi, dpsi, _ = seg.psi.evaluate(s)
        return np.column_stack([p, psi]), np.column_stack([dp, dpsi])

    def _check_joins(self) -> tuple[Join, ...]:
        joins = []
        prev_q, prev_dq, prev_kappa = self.start, None, 0.0
        for i, seg in enumerate(self.segments):
            q, dq = self._segment_ends(i)
            gap = float(np.hypot(*(q[0, :2] - prev_q[:2])))
            where = "the start pose" if i == 0 else f"segment {i - 1} ends"
            if gap > JOIN_TOLERANCE:
                raise PathError(f"segment {i} ({seg.kind}) starts at ({q[0, 0]:.6f}, {q[0, 1]:.6f}) m but "
                                f"{where} at ({prev_q[0]:.6f}, {prev_q[1]:.6f}) m: gap {gap:.3g} m",
                                segment=i)
            if abs(q[0, 2] - prev_q[2]) > JOIN_TOLERANCE:
                name, unit = self.third.name, self.third.unit
                raise PathError(f"segment {i} ({seg.kind}) starts with {name} {q[0, 2]:.6f} {unit} but {where} "
                                f"with {name} {prev_q[2]:.6f} {unit}", segment=i)
            kappa = seg.curvature(np.zeros(1))[0]
            if prev_dq is not None:
                turn = _angle_between(prev_dq[:2], dq[0, :2])
                jump = float(dq[0, 2] - prev_dq[2])
                joins.append(Join(i, float(self.offsets[i]), turn, jump, float(kappa - prev_kappa),
                                  turn > CORNER_ANGLE or abs(jump) > PSI_SLOPE_JUMP))
            prev_q, prev_dq = q[1], dq[1]
            prev_kappa = seg.curvature(np.array([seg.length]))[0]
        return tuple(joins)

    @property
    def stops(self) -> np.ndarray:
        """Path arc lengths where the platform must be at rest: start, corners, end [m]."""
        inner = [j.s for j in self.joins if j.corner]
        return np.array([0.0, *inner, self.length]) if self.segments else np.zeros(1)

    def segment_index(self, s) -> np.ndarray:
        """Index of the segment holding each path arc length s (N,) (a join goes to the later)."""
        idx = np.searchsorted(self.offsets, np.asarray(s, dtype=float), side="right") - 1
        return np.clip(idx, 0, max(len(self.segments) - 1, 0))

    def evaluate(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose q, q'(s), q''(s) at path arc lengths s (N,) [m] -> three (N, 3) arrays."""
        s = np.clip(np.asarray(s, dtype=float).reshape(-1), 0.0, self.length)
        q = np.empty((s.size, 3))
        dq, ddq = np.empty_like(q), np.empty_like(q)
        if not self.segments:
            q[:] = self.start
            dq[:] = 0.0
            ddq[:] = 0.0
            return q, dq, ddq
        idx = self.segment_index(s)
        for i in np.unique(idx):
            sel = idx == i
            seg = self.segments[i]
            local = s[sel] - self.offsets[i]
            p, dp, ddp = seg.evaluate(local)
            psi, dpsi, ddpsi = seg.psi.evaluate(local)
            q[sel, :2], q[sel, 2] = p, psi
            dq[sel, :2], dq[sel, 2] = dp, dpsi
            ddq[sel, :2], ddq[sel, 2] = ddp, ddpsi
        return q, dq, ddq

    def curvature(self, s) -> np.ndarray:
        """Signed curvature at path arc lengths s (N,) [1/m]."""
        s = np.asarray(s, dtype=float).reshape(-1)
        out = np.zeros(s.size)
        if not self.segments:
            return out
        idx = self.segment_index(s)
        for i in np.unique(idx):
            sel = idx == i
            out[sel] = self.segments[i].curvature(s[sel] - self.offsets[i])
        return out

    def sample_points(self, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Path arc lengths at most ``spacing`` apart including every segment's ends.

        Returns:
            s (M,) [m], segment index (M,), local arc length within the segment (M,) [m].
        """
        ss, idx, local = [], [], []
        for i, seg in enumerate(self.segments):
            n = max(1, int(np.ceil(seg.length / spacing)))
            loc = np.linspace(0.0, seg.length, n + 1)
            ss.append(self.offsets[i] + loc)
            idx.append(np.full(loc.size, i))
            local.append(loc)
        if not ss:
            return np.zeros(1), np.zeros(1, dtype=int), np.zeros(1)
        return np.concatenate(ss), np.concatenate(idx), np.concatenate(local)


# -- building paths ---------------------------------------------------------------------------
class PathBuilder:
    """Builds a joined path segment by segment from a start pose.

    Each method appends a segment starting where the path is. ``psi`` is the third task
    coordinate along the new segment: None keeps its current value, a number is the end
    value reached along a smoothstep, a :class:`Sine` is a sine in the arc length since the
    last :meth:`mark`, a :class:`RampTo` rises linearly to its end value. ``third`` names the
    coordinate in messages.

    Raises:
        PathError: a segment is degenerate or its psi profile does not start at the
            current psi; ``segment`` is the index it would have had.
    """

    def __init__(self, start, *, third: Coordinate = PSI):
        self.third = third
        q = np.asarray(start, dtype=float)
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            raise PathError(f"start pose must be 3 finite numbers (x, y, {third.name}), got {start!r}")
        self.start = q
        self.segments: list[Segment] = []
        self._pose = q.copy()
        self._mark_s = 0.0
        self._s = 0.0

    @property
    def pose(self) -> np.ndarray:
        return self._pose.copy()

    def mark(self) -> PathBuilder:
        """Restart the arc length that :class:`Sine` profiles count (e.g. at a lap start)."""
        self._mark_s = self._s
        return self

    def _profile(self, psi: PsiSpec, length: float) -> PsiProfile:
        index = len(self.segments)
        name, unit = self.third.name, self.third.unit
        if psi is None:
            return PsiBlend(float(self._pose[2]), float(self._pose[2]), length)
        if isinstance(psi, RampTo):
            end = float(psi.end)
            if not np.isfinite(end):
                raise PathError(f"segment {index}: the {name} ramp must end at a finite value, got {psi.end!r}",
                                segment=index)
            return Ramp(float(self._pose[2]), end, length)
        if isinstance(psi, Sine):
            if psi.wavelength <= 0 or not np.isfinite(psi.wavelength):
                raise PathError(f"segment {index}: sine wavelength must be positive, got {psi.wavelength}",
                                segment=index)
            offset = self._s - self._mark_s + psi.phase * psi.wavelength / (2.0 * np.pi)
            prof = PsiSine(float(psi.amplitude), float(psi.wavelength), float(offset), float(psi.mean))
            first = float(prof.evaluate(np.zeros(1))[0][0])
            if abs(first - self._pose[2]) > JOIN_TOLERANCE:
                raise PathError(f"segment {index}: the {name} sine starts at {first:.6f} {unit} but the path is at "
                                f"{self._pose[2]:.6f} {unit}", segment=index)
            return prof
        value = float(psi)
        if not np.isfinite(value):
            raise PathError(f"segment {index}: {name} must be finite, got {psi!r}", segment=index)
        return PsiBlend(float(self._pose[2]), value, length)

    def _append(self, seg: Segment) -> PathBuilder:
        self.segments.append(seg)
        self._s += seg.length
        p, _, _ = seg.evaluate(np.array([seg.length]))
        psi, _, _ = seg.psi.evaluate(np.array([seg.length]))
        self._pose = np.array([p[0, 0], p[0, 1], psi[0]])
        return self

    def _guard(self, make):
        index = len(self.segments)
        try:
            return make()
        except PathError as exc:
            if exc.segment is None:
                raise PathError(f"segment {index}: {exc}", segment=index) from None
            raise

    def line_to(self, x: float, y: float, psi: PsiSpec = None) -> PathBuilder:
        """A line to (x, y) [m]."""
        def make():
            end = _point((x, y), "line end")
            length = float(np.hypot(*(end - self._pose[:2])))
            if length < MIN_LENGTH:
                raise PathError(f"line to ({x}, {y}) has zero length (the path is already there)")
            return LineSegment(self._pose[:2].copy(), end, self._profile(psi, length))
        return self._append(self._guard(make))

    def arc(self, centre, angle: float, psi: PsiSpec = None) -> PathBuilder:
        """An arc about ``centre`` (2,) [m] through ``angle`` [rad] (positive counter-clockwise)."""
        def make():
            c = _point(centre, "arc centre")
            rel = self._pose[:2] - c
            radius = float(np.hypot(*rel))
            if radius < MIN_LENGTH:
                raise PathError(f"arc centre {c.tolist()} is where the path is: zero radius")
            if not np.isfinite(angle) or angle == 0.0:
                raise PathError(f"arc angle must be finite and nonzero, got {angle}")
            length = radius * abs(angle)
            return ArcSegment(c, radius, float(np.arctan2(rel[1], rel[0])), float(angle),
                              self._profile(psi, length))
        return self._append(self._guard(make))

    def arc_through(self, via, end, psi: PsiSpec = None) -> PathBuilder:
        """The circular arc from the current point through ``via`` to ``end`` (2,) each [m]."""
        def make():
            p0, p1, p2 = self._pose[:2], _point(via, "arc via"), _point(end, "arc end")
            centre = circumcentre(p0, p1, p2)
            radius = float(np.hypot(*(p0 - centre)))
            a0, a2 = (np.arctan2(*(p - centre)[::-1]) for p in (p0, p2))
            ccw = (p1 - p0)[0] * (p2 - p1)[1] - (p1 - p0)[1] * (p2 - p1)[0] > 0
            sweep = (a2 - a0) % (2 * np.pi) if ccw else -((a0 - a2) % (2 * np.pi))
            if abs(sweep) < 1e-12:
                sweep = 2 * np.pi if ccw else -2 * np.pi
            return ArcSegment(centre, radius, float(a0), float(sweep),
                              self._profile(psi, radius * abs(sweep)))
        return self._append(self._guard(make))

    def extend(self, segments: Sequence[Segment]) -> PathBuilder:
        """Append already built segments (e.g. a lap again); they must join (checked by Path)."""
        for seg in segments:
            self._append(seg)
        return self

    def build(self) -> Path:
        return Path(self.start, self.segments, third=self.third)


def circumcentre(p0, p1, p2) -> np.ndarray:
    """Centre of the circle through three points (2,) each [m].

    Raises:
        PathError: the points are (nearly) collinear or coincide.
    """
    a, b, c = (np.asarray(p, dtype=float) for p in (p0, p1, p2))
    d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
    scale = max(np.hypot(*(b - a)), np.hypot(*(c - b)), np.hypot(*(c - a)), 1e-300) ** 2
    if abs(d) < 1e-9 * scale:
        raise PathError(f"arc points {a.tolist()}, {b.tolist()}, {c.tolist()} are collinear or coincide")
    na, nb, nc = a @ a, b @ b, c @ c
    ux = (na * (b[1] - c[1]) + nb * (c[1] - a[1]) + nc * (a[1] - b[1])) / d
    uy = (na * (c[0] - b[0]) + nb * (a[0] - c[0]) + nc * (b[0] - a[0])) / d
    return np.array([ux, uy])
