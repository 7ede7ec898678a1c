"""Kinematic sampling for identification tests and benchmarks (no dynamics, no ROS).

``excitation_poses`` is a smooth Lissajous motion covering the calibration box of DESIGN §9
(|x|, |y| <= 0.1 m, |psi| <= 0.5 rad): one sine per coordinate at pairwise incommensurate
frequencies, so the path fills the box instead of retracing one curve, and dwells near the
box edges where the identification Jacobian is most informative (of the designs compared in
the calibration README it gave the largest minimum singular value per sample).
``poses_from_trajectory`` samples any
``crosshead_model.trajectory.Trajectory`` (e.g. the planner's ``calibration`` scenario) the
same way. ``encoder_samples`` turns true poses into what the plant's encoders report.
"""
from __future__ import annotations

import numpy as np

from crosshead_model.kinematics import inverse_kinematics

#: Calibration box of DESIGN §9 [m, m, rad].
CALIBRATION_BOX = np.array([0.1, 0.1, 0.5])

# Frequencies [Hz] pairwise incommensurate; psi fastest. Phases break the symmetry.
_FREQ = np.array([0.13, 0.07, 0.31])
_PHASE = np.array([0.0, 0.7, 1.9])


def excitation_poses(count: int, *, duration: float = 60.0, box=CALIBRATION_BOX) -> np.ndarray:
    """Poses (count, 3) along the Lissajous path through the box, equally spaced in time.

    Args:
        count: number of poses.
        duration: length of the motion [s]; the samples are spread over it.
        box: half-widths (3,) [m, m, rad].
    """
    t = np.linspace(0.0, duration, int(count), endpoint=False)[:, None]
    return np.asarray(box, dtype=float) * np.sin(2 * np.pi * _FREQ * t + _PHASE)


def poses_from_trajectory(trajectory, count: int) -> np.ndarray:
    """Poses (count, 3) sampled at equal times over a Trajectory's knots."""
    start = trajectory.start_time
    end = trajectory.end_time
    times = np.linspace(start, end, int(count))
    return np.asarray(trajectory.sample_many(times)[0], dtype=float)


def encoder_samples(plant, poses: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """The plant's encoder readings (N, 4) [rad] at true poses (N, 3) (quantized as the plant is)."""
    truth = plant.model.geometry
    return np.array([plant.encoder_readings(inverse_kinematics(truth, q).arm_angles, rng)
                     for q in np.asarray(poses, dtype=float)])


class DistinctSampleFilter:
    """Skips near-duplicate samples: keeps a reading only when some drive moved at least
    ``min_step`` [rad] since the last kept one.

    Readings at rest (holds, stops, slow corners) repeat the same quantization error, so
    counting them as independent would make the covariance overconfident; this keeps the
    information and drops the repetition.
    """

    def __init__(self, min_step: float) -> None:
        if not (np.isfinite(min_step) and min_step >= 0.0):
            raise ValueError(f"min_step must be >= 0 [rad], got {min_step!r}")
        self.min_step = float(min_step)
        self._last: np.ndarray | None = None

    def accept(self, angles: np.ndarray) -> bool:
        """True (and remembered) when ``angles`` (4,) is far enough from the last kept one."""
        if self._last is not None and np.max(np.abs(angles - self._last)) < self.min_step:
            return False
        self._last = np.array(angles, dtype=float)
        return True

    def select(self, angles: np.ndarray) -> np.ndarray:
        """Indices of the kept rows of (N, 4) readings, in order."""
        return np.array([k for k, a in enumerate(np.asarray(angles, dtype=float)) if self.accept(a)], dtype=int)
