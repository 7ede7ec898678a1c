"""Feasibility checks before anything moves: reachability with margins, and drive efforts.

Everything robot-specific comes from the model's mechanism
(``crosshead_model.mechanism.mechanism_of``), so one check serves every mechanism.

Reachability: every sample of the path (at most ``spacing`` apart, segment ends included)
must be reachable by the mechanism's inverse kinematics, and each of its workspace figures
(``Mechanism.margin_figures``, 0..1 with 1 far from trouble) must stay at or above its
threshold. The thresholds are named like the figures, default to the mechanism's
``margin_thresholds`` and may be overridden (:class:`MarginSettings`). On the Crosshead
the figures are each leg's |sin| between outer and inner arm (``leg_margin``, stretched or
folded legs), the platform constraint matrix's inverse condition (``platform_margin``) and
the scaled Jacobian's inverse condition (``inverse_condition``). The first failing sample
is named: segment, arc length within the segment, pose (in the mechanism's task
coordinates and units), which figure and its value.

Efforts: the nominal inverse dynamics (minimum-norm drive efforts, friction included) of
the reference as the controller will sample it (the quintic Hermite interpolation of the
knots at every control period) against ``torque_fraction`` times each drive's effort limit
(torques [N m] of rotary drives, forces [N] of prismatic ones).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from crosshead_model.errors import UnreachablePoseError
from crosshead_model.mechanism import Mechanism, mechanism_of
from crosshead_model.trajectory import Trajectory

from .errors import LimitsError, PlanningError
from .segments import Path

#: Default largest arc length between checked samples [m].
SPACING = 2e-3


class MarginSettings:
    """Thresholds of the reachability check, by margin figure name.

    Args:
        thresholds: figure name -> smallest value allowed (0..1); figures not given take
            the mechanism's default (``Mechanism.margin_thresholds``).
        spacing: largest arc length between checked samples [m].
        **named: thresholds as keywords, e.g. ``MarginSettings(leg_margin=0.0)``.

    A name the model's mechanism does not have is refused when a path is checked
    (:meth:`thresholds_for`).

    Raises:
        LimitsError: a threshold outside [0, 1) or a non-positive spacing.
    """

    __slots__ = ("_given", "spacing")

    def __init__(self, thresholds: Mapping[str, float] | None = None, *, spacing: float = SPACING,
                 **named: float):
        given = {**dict(thresholds or {}), **named}
        for name, value in given.items():
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                               and 0.0 <= value < 1.0):
                raise LimitsError(f"{name} must be in [0, 1), got {value}")
        if not (math.isfinite(spacing) and spacing > 0.0):
            raise LimitsError(f"spacing must be positive, got {spacing}")
        self._given: Mapping[str, float] = MappingProxyType({k: float(v) for k, v in given.items()})
        self.spacing = float(spacing)

    @property
    def given(self) -> Mapping[str, float]:
        """The thresholds set explicitly (the others are the mechanism's)."""
        return self._given

    def thresholds_for(self, mechanism: Mechanism) -> dict[str, float]:
        """Every figure of ``mechanism`` with its threshold, in the mechanism's order.

        Raises:
            LimitsError: a given name that is not one of the mechanism's figures.
        """
        known = dict(mechanism.margin_thresholds)
        unknown = [name for name in self._given if name not in known]
        if unknown:
            raise LimitsError(f"{unknown[0]} is not a margin figure of the {mechanism.name} mechanism "
                              f"(its figures: {', '.join(known) or 'none'})")
        return {name: self._given.get(name, default) for name, default in known.items()}

    def __getattr__(self, name: str) -> float:
        # a given threshold reads like an attribute (settings.leg_margin)
        given = object.__getattribute__(self, "_given")
        if name in given:
            return given[name]
        raise AttributeError(f"{type(self).__name__} has no threshold {name!r} set")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MarginSettings):
            return NotImplemented
        return dict(self._given) == dict(other._given) and self.spacing == other.spacing

    def __hash__(self) -> int:
        return hash((tuple(sorted(self._given.items())), self.spacing))

    def __repr__(self) -> str:
        items = ", ".join(f"{k}={v!r}" for k, v in self._given.items())
        return f"MarginSettings({items}{', ' if items else ''}spacing={self.spacing!r})"


@dataclass(frozen=True)
class MarginReport:
    """Smallest margin figures met along a path (over the checked samples).

    Attributes:
        minimum: figure name -> smallest value (1.0 when no sample was checked), in the
            mechanism's order; each also reads as an attribute (``report.leg_margin``).
        samples: how many samples were checked.
    """

    minimum: Mapping[str, float]
    samples: int

    def __getattr__(self, name: str) -> float:
        minimum = self.__dict__.get("minimum")
        if minimum is not None and name in minimum:
            return minimum[name]
        raise AttributeError(f"{type(self).__name__} has no figure {name!r}")


def describe_pose(mechanism: Mechanism, pose) -> str:
    """A pose in the mechanism's task units: "(0.1000 m, 0.0000 m, 0.0000 rad)"."""
    return "(" + ", ".join(f"{value:.4f} {c.unit}" for value, c in zip(pose, mechanism.task)) + ")"


def _describe(path: Path, seg: int, local: float, pose: np.ndarray, mechanism: Mechanism) -> str:
    where = describe_pose(mechanism, pose)
    if not path.segments:
        return f"the start pose {where}"
    kind = path.segments[seg].kind
    return f"segment {seg} ({kind}) at s = {local:.4f} m of {path.segments[seg].length:.4f} m, pose {where}"


def check_reachable(path: Path, model: Any, margins: MarginSettings) -> MarginReport:
    """Check every sample of the path with the model's mechanism; return the smallest figures.

    Segments that occur more than once (laps) are checked once.

    Args:
        path: the path. model: the robot (any mechanism). margins: the thresholds.

    Raises:
        PlanningError: the first sample that is unreachable or inside a margin, with
            ``segment``, ``s`` (within the segment) and ``point`` set.
        LimitsError: a threshold names a figure the mechanism does not have.
    """
    mech = mechanism_of(model)
    thresholds = margins.thresholds_for(mech)
    s, seg_idx, local = path.sample_points(margins.spacing)
    seen: set[int] = set()
    keep = np.ones(s.size, dtype=bool)
    for i, seg in enumerate(path.segments):
        if id(seg) in seen:
            keep[seg_idx == i] = False
        seen.add(id(seg))
    s, seg_idx, local = s[keep], seg_idx[keep], local[keep]
    if path.segments:
        poses = np.empty((s.size, 3))
        for i in np.unique(seg_idx):
            sel = seg_idx == i
            seg = path.segments[i]
            p, _, _ = seg.evaluate(local[sel])
            psi, _, _ = seg.psi.evaluate(local[sel])
            poses[sel, :2], poses[sel, 2] = p, psi
    else:
        poses = path.start.reshape(1, 3)
    _, ok = mech.inverse_kinematics_batch(model, poses)
    # the first bad sample in path order wins, whether unreachable or inside a margin
    first_unreachable = int(np.argmin(ok)) if not np.all(ok) else poses.shape[0]
    worst = dict.fromkeys(thresholds, 1.0)
    for n, pose in enumerate(poses[:first_unreachable]):
        figures = mech.margin_figures(model, pose)
        problems = []
        for name, threshold in thresholds.items():
            fig = figures[name]
            if fig.value < threshold:
                problems.append(f"{fig.problem} ({fig.label} {fig.value:.3f} < {name} {threshold})")
        if problems:
            raise PlanningError(f"{_describe(path, int(seg_idx[n]), float(local[n]), pose, mech)}: "
                                + "; ".join(problems),
                                segment=int(seg_idx[n]), s=float(local[n]), point=pose.copy())
        for name in worst:
            worst[name] = min(worst[name], float(figures[name].value))
    if first_unreachable < poses.shape[0]:
        n = first_unreachable
        try:
            mech.inverse_kinematics(model, poses[n])
            why = "it is unreachable"
        except UnreachablePoseError as exc:
            why = exc.reason
        raise PlanningError(f"{_describe(path, int(seg_idx[n]), float(local[n]), poses[n], mech)}: {why}",
                            segment=int(seg_idx[n]), s=float(local[n]), point=poses[n].copy())
    return MarginReport(worst, int(poses.shape[0]))


@dataclass(frozen=True)
class TorqueReport:
    """Nominal drive efforts of a trajectory sampled at the control period.

    Attributes:
        peak: largest |u| per drive (n,) [N m or N].
        peak_fraction: max over drives of peak / effort limit.
        peak_time: absolute time of the largest fraction [s].
        samples: how many control periods were checked.
    """

    peak: np.ndarray
    peak_fraction: float
    peak_time: float
    samples: int


def sample_times(trajectory: Trajectory, period: float) -> np.ndarray:
    """The control instants start + k period over the trajectory, end included."""
    n = int(math.floor(trajectory.duration / period + 1e-9))
    return trajectory.start_time + period * np.arange(n + 1)


def torque_check(model: Any, trajectory: Trajectory, period: float, in_use=None) -> TorqueReport:
    """Nominal inverse dynamics efforts of the reference at every control period, against
    the mechanism's effort limits; ``in_use`` (n,) bool: the drives that carry the load
    (default all; the others are commanded zero).

    Raises:
        PlanningError: a sample is unreachable (the efforts are undefined there).
    """
    mech = mechanism_of(model)
    times = sample_times(trajectory, period)
    q, qd, qdd = trajectory.sample_many(times)
    u = mech.inverse_dynamics_batch(model, q, qd, qdd, in_use=in_use)
    bad = ~np.all(np.isfinite(u), axis=1)
    if np.any(bad):
        n = int(np.argmax(bad))
        raise PlanningError(f"the reference at t = {times[n]:.4f} s, pose {np.round(q[n], 5).tolist()}, "
                            "is unreachable", point=q[n].copy())
    frac = np.abs(u) / mech.effort_limit(model)
    n = int(np.argmax(frac.max(axis=1)))
    return TorqueReport(np.abs(u).max(axis=0), float(frac[n].max()), float(times[n]), int(times.size))
