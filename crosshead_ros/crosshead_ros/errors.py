"""The errors of the node plumbing (a small hierarchy that also subclasses the built-ins)."""
from __future__ import annotations


class InputError(ValueError):
    """A message cannot be used; ``reason`` is a short key a node counts it under
    ("wrong_names", "not_finite", ...), the message says what was expected and what came."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class StartupError(RuntimeError):
    """A node cannot start; ``field`` names the parameter (or setting) at fault.

    The text is "parameter 'period': expected a double in 0.0001 .. 1.0, got 0.0"; ``main``
    prints it after the node's name and exits with EXIT_STARTUP.
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"parameter '{field}': {message}" if field else message)
        self.field = field
        self.message = message
