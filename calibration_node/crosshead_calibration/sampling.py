"""Kinematic sampling for identification tests and benchmarks (no dynamics, no ROS).

``excitation_poses`` is a smooth Lissajous motion covering the calibration box of DESIGN §9
(|x|, |y| <= 0.1 m, |psi| <= 0.5 rad): one sine per coordinate at pairwise incommensurate
frequencies, so the path fills the box instead of retracing one curve, and dwells near the
box edges where the identification Jacobian is most informative (of the designs compared in
the calibration README it gave the largest minimum singular value per sample).
``poses_from_trajectory`` samples any
``crosshead_model.trajectory.Trajectory`` (e.g. the planner's ``calibration`` scenario) the
same way. ``encoder_samples`` turns true poses into what the plant's encoders report.

Any mechanism: ``workspace_excitation`` runs the same Lissajous motion through the central
part of the mechanism's workspace box, and ``plant_readings`` gives its plant's readings.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from crosshead_model.kinematics import inverse_kinematics
from crosshead_model.mechanism import Mechanism, mechanism_of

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


def workspace_excitation(mechanism: Mechanism, model: Any, count: int, *, duration: float = 60.0,
                         fill: float = 0.85) -> np.ndarray:
    """Poses (k, 3), k <= count, along the Lissajous path of :func:`excitation_poses` through
    the central ``fill`` of the mechanism's soft workspace box (``Mechanism.soft_limits``),
    those inside the workspace of ``model`` (``workspace_margin`` > 0), in path order.

    For the Delta 3-PRS: |x|, |y| <= 55 mm and z in 7 .. 143 mm, every coordinate excited.
    """
    lower, upper = (np.asarray(b, dtype=float) for b in mechanism.soft_limits)
    if lower.shape != (len(_FREQ),):
        raise ValueError(f"workspace_excitation needs {len(_FREQ)} task coordinates, {mechanism.name} has "
                         f"{lower.size}")
    poses = 0.5 * (lower + upper) + excitation_poses(count, duration=duration, box=0.5 * fill * (upper - lower))
    inside = np.array([mechanism.workspace_margin(model, q)[0] > 0.0 for q in poses], dtype=bool)
    return poses[inside]


def plant_readings(plant, poses: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """The drive readings (N, n) a plant of any mechanism reports at true poses (N, m).

    The Crosshead's through :func:`encoder_samples`; another mechanism's are the exact
    readings of its true model (``inverse_kinematics``, offsets included) plus the plant's
    ``noise_sigma`` (with ``rng``), rounded to whole counts when the plant ``quantize``-s.
    """
    mech = mechanism_of(plant.model)
    if mech.name == "crosshead":
        return encoder_samples(plant, poses, rng)
    res = mech.encoder_resolution(plant.model)
    noise = float(getattr(plant, "noise_sigma", 0.0))
    out = []
    for q in np.asarray(poses, dtype=float):
        reading = mech.inverse_kinematics(plant.model, q)
        if noise > 0.0 and rng is not None:
            reading = reading + rng.normal(0.0, noise, mech.num_drives)
        if getattr(plant, "quantize", True):
            reading = np.rint(reading / res) * res
        out.append(reading)
    return np.array(out).reshape(-1, mech.num_drives)


#: Kept readings a DistinctSampleFilter remembers to tell repeats (about 100 MB at most).
MAX_REMEMBERED = 1_000_000


class DistinctSampleFilter:
    """Skips near-duplicate samples: keeps a reading only when some drive moved at least
    ``min_step`` [rad, or m for linear drives] since the last kept one.

    Readings at rest (holds, stops, slow corners) repeat the same quantization error, so
    counting them as independent would make the covariance overconfident; this keeps the
    information and drops the repetition.

    With ``drop_repeats`` a reading equal in every drive to one kept before is skipped as
    well (``repeats`` counts them): a motion repeated on the same time grid reads almost
    the same counts again, and they would add nothing but false confidence. The first
    ``MAX_REMEMBERED`` kept readings are remembered for that.
    """

    def __init__(self, min_step: float, *, drop_repeats: bool = False) -> None:
        if not (np.isfinite(min_step) and min_step >= 0.0):
            raise ValueError(f"min_step must be >= 0 [rad], got {min_step!r}")
        self.min_step = float(min_step)
        self.drop_repeats = bool(drop_repeats)
        self.repeats = 0
        self._last: np.ndarray | None = None
        self._seen: set[bytes] = set()

    def accept(self, angles: np.ndarray) -> bool:
        """True (and remembered) when ``angles`` (4,) is far enough from the last kept one
        (and, with ``drop_repeats``, no repeat of a kept one)."""
        angles = np.asarray(angles, dtype=float)
        if self._last is not None and np.max(np.abs(angles - self._last)) < self.min_step:
            return False
        if self.drop_repeats:
            key = angles.tobytes()
            if key in self._seen:
                self.repeats += 1
                return False
            if len(self._seen) < MAX_REMEMBERED:
                self._seen.add(key)
        self._last = np.array(angles, dtype=float)
        return True

    def select(self, angles: np.ndarray) -> np.ndarray:
        """Indices of the kept rows of (N, 4) readings, in order."""
        return np.array([k for k, a in enumerate(np.asarray(angles, dtype=float)) if self.accept(a)], dtype=int)
