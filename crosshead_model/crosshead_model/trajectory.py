"""The trajectory that travels from the planner to the controller (DESIGN §3 ``trajectory``).

Knots of platform pose, velocity and acceleration at a fixed knot period (a multiple of Ts),
starting at an absolute sim time. Between knots the reference is the quintic Hermite
polynomial that matches position, velocity and acceleration at both ends, so the controller's
reference is C2-continuous and agrees with the knots exactly. Before the start the first knot
is held (at rest if the trajectory starts at rest); after the end the last knot is held with
zero velocity and acceleration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import CrossheadError


class TrajectoryError(CrossheadError, ValueError):
    """A trajectory's arrays are inconsistent (shape, NaN, period)."""


@dataclass(frozen=True)
class Trajectory:
    """Timed platform reference.

    Attributes:
        start_time: absolute sim time of the first knot [s].
        knot_period: time between knots [s].
        positions, velocities, accelerations: (N, 3) each [m, m, rad and their rates].
    """

    start_time: float
    knot_period: float
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray

    def __post_init__(self) -> None:
        if not np.isfinite(self.start_time):
            raise TrajectoryError(f"start_time must be finite, got {self.start_time}")
        if not np.isfinite(self.knot_period) or self.knot_period <= 0:
            raise TrajectoryError(f"knot_period must be positive, got {self.knot_period}")
        shape = None
        for name in ("positions", "velocities", "accelerations"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 1:
                raise TrajectoryError(f"{name} must have shape (N, 3) with N >= 1, got {arr.shape}")
            if shape is not None and arr.shape != shape:
                raise TrajectoryError(f"{name} has shape {arr.shape}, positions have {shape}")
            if not np.all(np.isfinite(arr)):
                raise TrajectoryError(f"{name} must be finite")
            shape = arr.shape
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def num_knots(self) -> int:
        return self.positions.shape[0]

    @property
    def duration(self) -> float:
        """Time from the first to the last knot [s]."""
        return (self.num_knots - 1) * self.knot_period

    @property
    def end_time(self) -> float:
        return self.start_time + self.duration

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (pose, velocity, acceleration), each (3,), at absolute time t."""
        q, qd, qdd = self.sample_many(np.array([t], dtype=float))
        return q[0], qd[0], qdd[0]

    def sample_many(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference at many absolute times (M,) -> three (M, 3) arrays (compiled loop)."""
        t = np.ascontiguousarray(times, dtype=float).reshape(-1)
        pos, vel, acc = np.empty((t.size, 3)), np.empty((t.size, 3)), np.empty((t.size, 3))
        _hermite(self.positions, self.velocities, self.accelerations, float(self.start_time),
                 float(self.knot_period), t, pos, vel, acc)
        return pos, vel, acc

    def preview(self, t: float, steps: int, step_period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """References at t + k step_period for k = 1..steps, three (steps, 3) arrays."""
        return self.sample_many(t + step_period * np.arange(1, steps + 1))

    @classmethod
    def hold(cls, pose, start_time: float = 0.0, knot_period: float = 0.01) -> Trajectory:
        """A one-knot trajectory that holds a pose."""
        q = np.asarray(pose, dtype=float).reshape(1, 3)
        return cls(start_time, knot_period, q, np.zeros((1, 3)), np.zeros((1, 3)))


@njit(cache=True, error_model="numpy")
def _hermite(positions, velocities, accelerations, start, h, times, pos, vel, acc):
    """Quintic Hermite between knots (position, velocity, acceleration matched at both ends).

    Compiled: the controller samples its reference and preview every step, where numpy's
    per-call overhead on (M, 3) arrays cost ~0.3 ms. Before the start the first knot is held,
    after the end the last one, both at rest (1e-9 knot periods of slack at either end).
    """
    last = positions.shape[0] - 1
    for m in range(times.size):
        rel = (times[m] - start) / h
        if rel < -1e-9 or rel > last + 1e-9 or last == 0:
            k = 0 if rel < -1e-9 else last
            for c in range(3):
                pos[m, c] = positions[k, c]
                vel[m, c] = 0.0
                acc[m, c] = 0.0
            continue
        i = min(max(int(math.floor(rel)), 0), last - 1)
        s = min(max(rel - i, 0.0), 1.0)
        s2 = s * s
        s3 = s2 * s
        s4 = s3 * s
        s5 = s4 * s
        # basis (h..), first (d..) and second (e..) derivatives in the normalised time s
        h00 = 1 - 10 * s3 + 15 * s4 - 6 * s5
        h10 = s - 6 * s3 + 8 * s4 - 3 * s5
        h20 = 0.5 * s2 - 1.5 * s3 + 1.5 * s4 - 0.5 * s5
        h01 = 10 * s3 - 15 * s4 + 6 * s5
        h11 = -4 * s3 + 7 * s4 - 3 * s5
        h21 = 0.5 * s3 - s4 + 0.5 * s5
        d00 = -30 * s2 + 60 * s3 - 30 * s4
        d10 = 1 - 18 * s2 + 32 * s3 - 15 * s4
        d20 = s - 4.5 * s2 + 6 * s3 - 2.5 * s4
        d11 = -12 * s2 + 28 * s3 - 15 * s4
        d21 = 1.5 * s2 - 4 * s3 + 2.5 * s4
        e00 = -60 * s + 180 * s2 - 120 * s3
        e10 = -36 * s + 96 * s2 - 60 * s3
        e20 = 1 - 9 * s + 18 * s2 - 10 * s3
        e11 = -24 * s + 84 * s2 - 60 * s3
        e21 = 3 * s - 12 * s2 + 10 * s3
        for c in range(3):
            p0, p1 = positions[i, c], positions[i + 1, c]
            v0, v1 = velocities[i, c] * h, velocities[i + 1, c] * h
            a0, a1 = accelerations[i, c] * h * h, accelerations[i + 1, c] * h * h
            pos[m, c] = h00 * p0 + h10 * v0 + h20 * a0 + h01 * p1 + h11 * v1 + h21 * a1
            vel[m, c] = (d00 * (p0 - p1) + d10 * v0 + d20 * a0 + d11 * v1 + d21 * a1) / h
            acc[m, c] = (e00 * (p0 - p1) + e10 * v0 + e20 * a0 + e11 * v1 + e21 * a1) / (h * h)
