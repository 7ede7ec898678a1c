"""From solve batches to estimates and adoption decisions, one batch after the other (no ROS).

``CalibrationPipeline.process`` is everything a solve decides: add the batch's samples,
re-estimate warm-started from the last estimate, compare estimate and current model on the
held-out samples, update the convergence monitor and decide whether the estimate is
adopted, and becomes the current model of later comparisons. It is when it is converged and
better than the current model: its held-out error at least ``apply_min_improvement`` below
the current model's, or, no worse there, its stds at least ``apply_min_improvement`` smaller
(RMS over the free parameters in the estimator's scaled units; the start model's is the
prior, the manufacturing tolerance). The second way keeps a long calibration improving the
robot: once the held-out error is down to the encoders' quantization, more samples still
halve the error for four times the information, which the held-out error no longer shows.
It
depends only on the batches processed before, in order, so the node may run it in a worker
thread or a child process (``solver_process``): the results are the same however long a
solve takes.

A batch without new samples is solved only while that can still change the outcome: a
few times (``monitor.required`` + 1 in a row) to let the convergence check settle, and
never once converged or before any sample came. The final batch is always solved.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .collector import Batch
from .estimator import CalibrationEstimator, CalibrationResult, ConvergenceMonitor

INSUFFICIENT, ESTIMATING, CONVERGED = "insufficient excitation", "estimating", "converged"
#: The settings ``configure`` changes, with their types.
TUNABLE = {"apply_min_improvement": float, "min_samples": int, "change_threshold": float,
           "holdout_tolerance": float, "required": int}


@dataclass(frozen=True)
class SolveOutcome:
    """What one solve found and decided.

    Attributes:
        batch: the batch solved.
        result: the estimator's result.
        holdout: held-out RMS error [rad] of (the estimate, the current model before it).
        converged: the monitor's verdict after this solve.
        state: INSUFFICIENT, ESTIMATING or CONVERGED.
        adopted: the estimate became the current model.
        added: samples of the batch the estimator accepted.
        spread: the estimate's RMS std over the free parameters, scaled units [m].
        solve_s: wall time the solve took [s] (reporting only).
        rejected: input samples the estimator has rejected so far.
        last_change: the monitor's RMS parameter change of this solve [stds].
    """

    batch: Batch
    result: CalibrationResult
    holdout: tuple[float, float]
    converged: bool
    state: str
    adopted: bool
    added: int
    solve_s: float
    rejected: int = 0
    last_change: float = float("nan")
    spread: float = float("nan")


class CalibrationPipeline:
    """Sequential solves over batches (see the module docstring).

    Args:
        estimator: accumulates the samples and solves.
        monitor: decides convergence.
        current_parameters: (28,) the model the targets run at the start.
        apply_min_improvement: relative held-out improvement needed to adopt, in [0, 1).

    Attributes:
        current_parameters: (28,) the last adopted estimate (or the start model).
        current_spread: its RMS std over the free parameters, scaled units [m] (the start
            model's: the prior).
        converged: the monitor's verdict after the last solve.
    """

    def __init__(self, estimator: CalibrationEstimator, monitor: ConvergenceMonitor, current_parameters,
                 *, apply_min_improvement: float):
        self.estimator = estimator
        self.monitor = monitor
        self.current_parameters = np.array(current_parameters, dtype=float)
        self.current_spread = float(estimator.settings.prior_sigma)
        self.apply_min_improvement = float(apply_min_improvement)
        self.converged = False
        self._idle_solves = 0
        self._pending: dict[str, float] = {}

    def configure(self, **settings: float) -> None:
        """Change ``apply_min_improvement`` or the monitor's ``min_samples``,
        ``change_threshold``, ``holdout_tolerance``, ``required``; taken up at the start of
        the next solve, so that a solve under way runs with one set of settings."""
        unknown = set(settings) - set(TUNABLE)
        if unknown:
            raise ValueError(f"not a pipeline setting: {', '.join(sorted(unknown))}")
        self._pending.update(settings)

    def settings(self) -> dict[str, float]:
        """The settings of ``configure`` the next solve runs with."""
        now = {name: getattr(self._owner(name), name) for name in TUNABLE}
        return {**now, **{name: TUNABLE[name](value) for name, value in self._pending.items()}}

    def _owner(self, setting: str):
        return self if setting == "apply_min_improvement" else self.monitor

    def _take_settings(self) -> None:
        for name, value in self._pending.items():
            setattr(self._owner(name), name, TUNABLE[name](value))
        self._pending.clear()

    def process(self, batch: Batch) -> SolveOutcome | None:
        """Solve with the batch added; None when an empty batch is not worth a solve."""
        self._take_settings()
        if len(batch.angles) == 0 and not batch.final:
            if self.estimator.fit_count == 0 or self.converged or self._idle_solves > self.monitor.required:
                return None
            self._idle_solves += 1
        else:
            self._idle_solves = 0
        start = time.perf_counter()
        added = self.estimator.add_samples(batch.angles, batch.poses) if len(batch.angles) else 0
        result = self.estimator.solve()
        holdout = tuple(self.estimator.holdout_error(result.parameters, self.current_parameters))
        self.converged = self.monitor.update(result, holdout[0])
        if not result.sufficient_excitation:
            state = INSUFFICIENT
        elif not self.converged:
            state = ESTIMATING
        else:
            state = CONVERGED
        spread = self._spread(result)
        keep = 1.0 - self.apply_min_improvement
        adopted = (state == CONVERGED and np.isfinite(holdout[0]) and np.isfinite(holdout[1])
                   and (holdout[0] < keep * holdout[1]
                        or (holdout[0] <= holdout[1] and spread < keep * self.current_spread)))
        if adopted:
            self.current_parameters = result.parameters.copy()
            self.current_spread = spread
        return SolveOutcome(batch=batch, result=result, holdout=holdout, converged=self.converged, state=state,
                            adopted=bool(adopted), added=int(added), solve_s=time.perf_counter() - start,
                            rejected=int(self.estimator.rejected_input), last_change=float(self.monitor.last_change),
                            spread=spread)

    def _spread(self, result: CalibrationResult) -> float:
        """RMS std of the free parameters in the estimator's scaled units [m]."""
        free = self.estimator.free
        return float(np.sqrt(np.mean((result.std[free] * self.estimator.scale[free]) ** 2)))
