"""Feasibility checks before anything moves: reachability with margins, and torques.

Reachability: every sample of the path (at most ``spacing`` apart, segment ends included)
must be reachable by inverse kinematics and keep clear of the two kinds of singularity
(crosshead_model.workspace): each leg's |sin| between outer and inner arm at least
``leg_margin`` (stretched or folded legs), the platform constraint matrix's inverse
condition at least ``platform_margin``, and the scaled Jacobian's inverse condition at
least ``inverse_condition``. The first failing sample is named: segment, arc length within
the segment, pose, which figure and its value.

Torques: the nominal inverse dynamics (minimum-norm torques, friction included) of the
reference as the controller will sample it (the quintic Hermite interpolation of the
knots at every control period) against ``torque_fraction`` times each drive's limit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crosshead_model.dynamics import inverse_dynamics_batch
from crosshead_model.errors import UnreachablePoseError
from crosshead_model.geometry import Geometry, RobotModel
from crosshead_model.kinematics import drive_angles_batch, inverse_kinematics
from crosshead_model.trajectory import Trajectory
from crosshead_model.workspace import pose_conditioning

from .errors import LimitsError, PlanningError
from .segments import Path


@dataclass(frozen=True)
class MarginSettings:
    """Thresholds of the reachability check.

    Attributes:
        leg_margin: smallest |sin| of the angle between outer and inner arm (0..1).
        platform_margin: smallest inverse condition of the platform constraint matrix (0..1).
        inverse_condition: smallest inverse condition of J diag(1, 1, 1/r) (0..1).
        spacing: largest arc length between checked samples [m].
    """

    leg_margin: float = 0.2
    platform_margin: float = 0.15
    inverse_condition: float = 0.15
    spacing: float = 2e-3

    def __post_init__(self):
        for name in ("leg_margin", "platform_margin", "inverse_condition"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value < 1.0):
                raise LimitsError(f"{name} must be in [0, 1), got {value}")
        if not (math.isfinite(self.spacing) and self.spacing > 0.0):
            raise LimitsError(f"spacing must be positive, got {self.spacing}")


@dataclass(frozen=True)
class MarginReport:
    """Smallest margins met along a path (over the checked samples)."""

    leg_margin: float
    platform_margin: float
    inverse_condition: float
    samples: int


def _describe(path: Path, seg: int, local: float, pose: np.ndarray) -> str:
    kind = path.segments[seg].kind if path.segments else "start"
    return (f"segment {seg} ({kind}) at s = {local:.4f} m of {path.segments[seg].length:.4f} m, pose "
            f"({pose[0]:.4f} m, {pose[1]:.4f} m, {pose[2]:.4f} rad)" if path.segments
            else f"the start pose ({pose[0]:.4f} m, {pose[1]:.4f} m, {pose[2]:.4f} rad)")


def check_reachable(path: Path, geometry: Geometry, margins: MarginSettings) -> MarginReport:
    """Check every sample of the path; return the smallest margins.

    Segments that occur more than once (laps) are checked once.

    Raises:
        PlanningError: the first sample that is unreachable or inside a margin, with
            ``segment``, ``s`` (within the segment) and ``point`` set.
    """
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
    _, ok = drive_angles_batch(geometry, poses)
    # the first bad sample in path order wins, whether unreachable or inside a margin
    first_unreachable = int(np.argmin(ok)) if not np.all(ok) else poses.shape[0]
    worst = [1.0, 1.0, 1.0]
    for n, pose in enumerate(poses[:first_unreachable]):
        c = pose_conditioning(geometry, pose)
        leg = int(np.argmin(c.leg_margin))
        problems = []
        if c.leg_margin[leg] < margins.leg_margin:
            problems.append(f"leg {leg + 1} is near stretched or folded (margin {c.leg_margin[leg]:.3f} "
                            f"< leg_margin {margins.leg_margin})")
        if c.platform_margin < margins.platform_margin:
            problems.append(f"the platform is near a singularity (platform margin {c.platform_margin:.3f} "
                            f"< platform_margin {margins.platform_margin})")
        if c.inverse_condition < margins.inverse_condition:
            problems.append(f"the Jacobian is ill-conditioned (inverse condition {c.inverse_condition:.3f} "
                            f"< inverse_condition {margins.inverse_condition})")
        if problems:
            raise PlanningError(f"{_describe(path, int(seg_idx[n]), float(local[n]), pose)}: "
                                + "; ".join(problems),
                                segment=int(seg_idx[n]), s=float(local[n]), point=pose.copy())
        worst = [min(worst[0], float(c.leg_margin[leg])), min(worst[1], c.platform_margin),
                 min(worst[2], c.inverse_condition)]
    if first_unreachable < poses.shape[0]:
        n = first_unreachable
        try:
            inverse_kinematics(geometry, poses[n])
            why = "it is unreachable"
        except UnreachablePoseError as exc:
            why = exc.reason
        raise PlanningError(f"{_describe(path, int(seg_idx[n]), float(local[n]), poses[n])}: {why}",
                            segment=int(seg_idx[n]), s=float(local[n]), point=poses[n].copy())
    return MarginReport(worst[0], worst[1], worst[2], int(poses.shape[0]))


@dataclass(frozen=True)
class TorqueReport:
    """Nominal torques of a trajectory sampled at the control period.

    Attributes:
        peak: largest |u| per drive (4,) [N m].
        peak_fraction: max over drives of peak / torque limit.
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


def torque_check(model: RobotModel, trajectory: Trajectory, period: float) -> TorqueReport:
    """Nominal inverse dynamics torques of the reference at every control period.

    Raises:
        PlanningError: a sample is unreachable (the torques are undefined there).
    """
    times = sample_times(trajectory, period)
    q, qd, qdd = trajectory.sample_many(times)
    u = inverse_dynamics_batch(model, q, qd, qdd, packed=model.packed)
    bad = ~np.all(np.isfinite(u), axis=1)
    if np.any(bad):
        n = int(np.argmax(bad))
        raise PlanningError(f"the reference at t = {times[n]:.4f} s, pose {np.round(q[n], 5).tolist()}, "
                            "is unreachable", point=q[n].copy())
    frac = np.abs(u) / model.drives.torque_limit
    n = int(np.argmax(frac.max(axis=1)))
    return TorqueReport(np.abs(u).max(axis=0), float(frac[n].max()), float(times[n]), int(times.size))
