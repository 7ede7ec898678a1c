"""Crosshead self-calibration: identification model, estimator, scoring and the node.

The algorithms (``identification``, ``estimator``, ``scoring``, ``sampling``) are plain
numpy/scipy and import without rclpy; ``calibration_node`` is the ROS 2 shell.
"""

from .estimator import (CalibrationError, CalibrationEstimator, CalibrationResult, ConvergenceMonitor,
                        EstimatorSettings)

__all__ = ["CalibrationError", "CalibrationEstimator", "CalibrationResult", "ConvergenceMonitor",
           "EstimatorSettings"]
