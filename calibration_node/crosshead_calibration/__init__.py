"""Crosshead self-calibration: identification model, estimator, scoring and the node.

The algorithms (``identification``, ``estimator``, ``scoring``, ``sampling``) and the node's
logic (``inputs``: message checks; ``collector``: samples to batches by stamps;
``pipeline``: batches to estimates and adoption; ``settings``: the parameter table;
``guard``: the callbacks' last resort) are plain numpy/scipy and import without rclpy;
``calibration_node`` is the ROS 2 shell.
"""

from .estimator import (CalibrationError, CalibrationEstimator, CalibrationResult, ConvergenceMonitor,
                        EstimatorSettings)

__all__ = ["CalibrationError", "CalibrationEstimator", "CalibrationResult", "ConvergenceMonitor",
           "EstimatorSettings"]
