"""Crosshead self-calibration: identification model, estimator, scoring and the node.

The algorithms (``identification``, ``estimator``, ``scoring``, ``sampling``) and the node's
logic (``inputs``: messages to plain values; ``collector``: samples to batches by stamps;
``pipeline``: batches to estimates and adoption; ``session``: everything the node decides,
on plain values; ``settings``: the parameter table) import without rclpy;
``calibration_node`` is the ROS 2 shell.
"""

from .estimator import CalibrationError, CalibrationEstimator, CalibrationResult, ConvergenceMonitor, EstimatorSettings

__all__ = ["CalibrationError", "CalibrationEstimator", "CalibrationResult", "ConvergenceMonitor",
           "EstimatorSettings"]
