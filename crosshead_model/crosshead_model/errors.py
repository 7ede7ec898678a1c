"""Errors of the model library.

Each error also subclasses the built-in error a caller would naturally catch, so code that
only knows ``ValueError`` still handles them.
"""


class CrossheadError(Exception):
    """Base of every error raised by ``crosshead_model``."""


class GeometryError(CrossheadError, ValueError):
    """A geometry or model file/parameter set is malformed; the message names the field."""


class UnreachablePoseError(CrossheadError, ValueError):
    """A platform pose cannot be assembled with the robot's legs; ``reason`` says why."""

    def __init__(self, reason: str, leg: int | None = None):
        super().__init__(reason)
        self.reason = reason
        self.leg = leg


class ForwardKinematicsError(CrossheadError, RuntimeError):
    """Forward kinematics found no pose consistent with the drive angles."""
