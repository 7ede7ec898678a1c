"""The reference the controller follows: trajectories by absolute start time, and holds.

Rules (DESIGN §3):
- A trajectory is active from its absolute ``start_time`` on; the latest-starting trajectory
  whose start has passed wins, so a new plan takes over exactly at its start and a plan
  received late (start already past) takes over at once. At most ``keep`` trajectories are
  held: superseded ones go first, then the latest-starting; the one in force is never dropped
  for one that starts later.
- After its end a trajectory holds its last knot (zero velocity and acceleration).
- Before any trajectory is active the controller holds a pose: the pose it found at
  power-up (or at the last ``hold``).
- Soft workspace limits: a reference outside the box is clamped to it (its rates zeroed
  on the clamped axes) and counted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crosshead_model.trajectory import Trajectory

#: Default soft limits [m, m, rad]: the well-conditioned workspace of DESIGN §4 plus margin.
DEFAULT_LOWER = np.array([-0.12, -0.12, -0.6])
DEFAULT_UPPER = np.array([0.12, 0.12, 0.6])


def sample_one(trajectory: Trajectory, time: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``trajectory.sample(time)``: the reference at one instant (the compiled Hermite of
    ``crosshead_model.trajectory``, a few microseconds per call)."""
    return trajectory.sample(time)


@dataclass(frozen=True)
class Reference:
    """Reference at one instant: pose, velocity, acceleration (3,) each; clamped axes (3,) bool."""

    pose: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    clamped: np.ndarray

    @property
    def was_clamped(self) -> bool:
        return bool(self.clamped.any())


class ReferenceFollower:
    """Chooses and samples the active trajectory.

    Args:
        lower, upper: soft workspace limits, one per task coordinate (the Crosshead's by
            default, [m, m, rad]).
        keep: how many queued trajectories to keep at most (older ones are dropped).
    """

    def __init__(self, lower=DEFAULT_LOWER, upper=DEFAULT_UPPER, *, keep: int = 8):
        self.set_limits(lower, upper)
        self.keep = int(keep)
        self._trajectories: list[Trajectory] = []
        self._hold: np.ndarray | None = None
        self._now: float | None = None
        self.clamped_count = 0

    def set_limits(self, lower, upper) -> None:
        lo, hi = np.asarray(lower, dtype=float).reshape(-1), np.asarray(upper, dtype=float).reshape(-1)
        if not (lo.shape == hi.shape and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"workspace limits need finite lower < upper, got {lo.tolist()} and {hi.tolist()}")
        self.lower, self.upper = lo, hi

    # -- inputs --------------------------------------------------------------------------------
    def add(self, trajectory: Trajectory) -> bool:
        """Queue a trajectory; it becomes active at its start time.

        Returns:
            False when ``keep`` trajectories that start earlier are already held (then
            nothing changes).
        """
        self._trajectories.append(trajectory)
        self._trajectories.sort(key=lambda tr: tr.start_time)
        if self._now is not None:
            self.prune(self._now)
        if len(self._trajectories) > self.keep:
            dropped = self._trajectories.pop()      # the latest-starting one waits longest
            return dropped is not trajectory
        return True

    def hold(self, pose, *, drop_before: float | None = None) -> None:
        """Hold ``pose`` while no trajectory is active; optionally drop trajectories starting
        at or before ``drop_before`` (used after a reset so the robot does not jump back)."""
        self._hold = np.asarray(pose, dtype=float).reshape(self.lower.shape).copy()
        if drop_before is not None:
            self._trajectories = [tr for tr in self._trajectories if tr.start_time > drop_before]

    @property
    def holding_pose(self) -> np.ndarray | None:
        return None if self._hold is None else self._hold.copy()

    def active(self, time: float) -> Trajectory | None:
        """The trajectory in force at ``time`` (None: holding)."""
        current = None
        for tr in self._trajectories:
            if tr.start_time <= time + 1e-12:
                current = tr
        return current

    def prune(self, time: float) -> None:
        """Drop trajectories superseded by one already active at ``time`` (the present)."""
        self._now = float(time)
        current = self.active(time)
        if current is not None:
            self._trajectories = [tr for tr in self._trajectories if tr.start_time >= current.start_time]

    # -- sampling ------------------------------------------------------------------------------
    def _raw(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = vel = acc = None
        # later-starting trajectories overwrite earlier ones from their start on
        for tr in self._trajectories:
            mask = times >= tr.start_time - 1e-12
            if mask.all():
                pos, vel, acc = tr.sample_many(times)      # nothing before it is left
            elif mask.any():
                if pos is None:
                    pos, vel, acc = self._held(times.size)
                p, v, a = tr.sample_many(times[mask])
                pos[mask], vel[mask], acc[mask] = p, v, a
        if pos is None:
            return self._held(times.size)
        return pos, vel, acc

    def _held(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The hold pose (zero before the first) at rest, ``count`` times."""
        m = self.lower.size
        pos = np.empty((count, m))
        pos[:] = np.zeros(m) if self._hold is None else self._hold
        return pos, np.zeros((count, m)), np.zeros((count, m))

    def sample(self, time: float) -> Reference:
        """The (clamped) reference at ``time``; counts a clamp."""
        tr = self.active(time)
        if tr is None:
            m = self.lower.size
            hold = np.zeros(m) if self._hold is None else self._hold
            pos, vel, acc = hold.copy(), np.zeros(m), np.zeros(m)
        else:
            pos, vel, acc = sample_one(tr, float(time))
        ref = self._clamp(pos, vel, acc)
        if ref.was_clamped:
            self.clamped_count += 1
        return ref

    def sample_many(self, times, *, clamp: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """References at many times (M,) -> three (M, 3) arrays, clamped unless ``clamp`` is
        False (then exactly what the trajectories and the hold say); counts nothing."""
        pos, vel, acc = self._raw(np.asarray(times, dtype=float))
        if clamp:
            out = (pos < self.lower) | (pos > self.upper)
            if not out.any():
                return pos, vel, acc
            np.clip(pos, self.lower, self.upper, out=pos)
            vel[out] = 0.0
            acc[out] = 0.0
        return pos, vel, acc

    def preview(self, time: float, steps: int, step_period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """References at time + k step_period, k = 1..steps: three (steps, 3) arrays, clamped."""
        return self.sample_many(float(time) + step_period * np.arange(1, int(steps) + 1))

    def _clamp(self, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> Reference:
        out = (pos < self.lower) | (pos > self.upper)
        if out.any():
            pos = np.clip(pos, self.lower, self.upper)
            vel = np.where(out, 0.0, vel)
            acc = np.where(out, 0.0, acc)
        return Reference(pos, vel, acc, out)
