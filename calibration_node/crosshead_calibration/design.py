"""Where to move for self-calibration: the information of poses about the Crosshead's geometry.

A sample's information about the identifiable parameters is one row of the reduced
identification system (``identification.reduced_system``): the one loop-closure equation the
fourth encoder adds, differentiated by the 28 parameters, whitened by the encoder noise, the
seven datum parameters left out (``geometry.datum_indices``) and the encoder offsets scaled
to the arm tip (metres, like the lengths). At the nominal model it depends on the pose alone,
so an excitation is a choice of poses and of the share of the samples spent at each.

- ``candidate_poses``: a grid over a fraction of the soft limits, inside the margins;
- ``pose_rows``: the rows of poses;
- ``d_optimal_weights``: the shares that maximise log det of the information (the
  multiplicative algorithm, w_i <- w_i r_i^T M(w)^-1 r_i / p, which increases it every step
  from uniform shares);
- ``information_figures``: the smallest singular value and log det of a set of rows;
- ``tour``: the poses carrying most of the weight in nearest-neighbour order from home.

``bench/calibration_design.py`` prints the design the planner's ``calibration``
scenario visits, and the information of both calibration scenarios.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crosshead_model.geometry import RobotModel, datum_indices

from .identification import evaluate_legs, parameter_scale, reduced_system


def _free() -> np.ndarray:
    return np.setdiff1d(np.arange(28), datum_indices())


def candidate_poses(model: RobotModel, mechanism, *, fraction: float = 0.95,
                    steps: tuple[int, int, int] = (15, 15, 11)) -> np.ndarray:
    """Grid poses (K, 3) over ``fraction`` of the mechanism's soft limits whose margin
    figures all clear the mechanism's thresholds at the model."""
    lower, upper = (fraction * np.asarray(b, dtype=float) for b in mechanism.soft_limits)
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(lower, upper, steps)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    thresholds = mechanism.margin_thresholds
    keep = []
    for q in grid:
        try:
            figures = mechanism.margin_figures(model, q)
        except ValueError:
            continue
        if all(figures[k].value >= v for k, v in thresholds.items()):
            keep.append(q)
    return np.array(keep).reshape(-1, 3)


def pose_rows(model: RobotModel, poses: np.ndarray, encoder_sigma: float) -> np.ndarray:
    """The whitened information rows (N, 21) of samples at exact poses of the model [1/m];
    a pose whose equations do not solve gives no row."""
    g = model.geometry
    p = g.to_vector()
    q = np.asarray(poses, dtype=float).reshape(-1, 3)
    angles = evaluate_legs(p, g.elbow, q, want_parameter_jacobian=False).drive_angles
    system = reduced_system(p, g.elbow, angles, q, encoder_sigma=encoder_sigma)
    scale = parameter_scale(g)
    free = _free()
    return system.jacobian[system.valid][:, 0, :][:, free] / scale[free]


def d_optimal_weights(rows: np.ndarray, iterations: int = 2000) -> np.ndarray:
    """The shares (K,) of the samples at each row's pose that maximise log det of the
    information sum_i w_i r_i r_i^T (rows (K, p), full rank together)."""
    rows = np.asarray(rows, dtype=float)
    k, p = rows.shape
    w = np.full(k, 1.0 / k)
    for _ in range(iterations):
        info = (rows * w[:, None]).T @ rows
        d = np.einsum("ij,jk,ik->i", rows, np.linalg.inv(info), rows)
        w *= d / p
        w /= w.sum()
    return w


@dataclass(frozen=True)
class InformationFigures:
    """smallest_singular_value [1/m]: of the stacked rows (the worst-known parameter
    combination's standard deviation is its inverse); log_det: of the information."""

    smallest_singular_value: float
    log_det: float


def information_figures(rows: np.ndarray, weights: np.ndarray | None = None) -> InformationFigures:
    """Figures of the information of rows (N, p), each row counted ``weights`` times (default once)."""
    rows = np.asarray(rows, dtype=float)
    w = np.ones(len(rows)) if weights is None else np.asarray(weights, dtype=float)
    lam = np.linalg.eigvalsh((rows * w[:, None]).T @ rows)
    return InformationFigures(float(np.sqrt(max(lam[0], 0.0))), float(np.sum(np.log(np.maximum(lam, 1e-300)))))


def tour(poses: np.ndarray, weights: np.ndarray, count: int, scale=(1.0, 1.0, 0.2)) -> np.ndarray:
    """The ``count`` poses of largest weight (K, 3), in nearest-neighbour order from home
    (distances with the axes multiplied by ``scale``: by default a radian of turn counts
    like 0.2 m of travel)."""
    chosen = list(np.asarray(poses, dtype=float)[np.argsort(-np.asarray(weights))[:int(count)]])
    s = np.asarray(scale, dtype=float)
    here, out = np.zeros(3), []
    while chosen:
        k = min(range(len(chosen)), key=lambda i: float(np.sum(((chosen[i] - here) * s) ** 2)))
        here = chosen.pop(k)
        out.append(here)
    return np.array(out)
