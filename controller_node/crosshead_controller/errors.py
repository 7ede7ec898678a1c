"""Errors of the controller package.

Each subclasses a built-in error too, so callers may catch either (``SettingsError`` is a
``ValueError``).
"""
from __future__ import annotations

from crosshead_model.errors import CrossheadError
from crosshead_ros.errors import InputError as MessageError


class ControllerError(CrossheadError):
    """Base of the controller's errors."""


class SettingsError(ControllerError, ValueError):
    """A controller setting or gain is invalid; the message names it, the expected and the got."""


class InputError(ControllerError, MessageError):
    """Input the controller refuses (a state too far ahead, a trajectory that ended, a full
    queue); a ``crosshead_ros.errors.InputError``, as the shared message checks raise."""

    def __init__(self, message: str, reason: str = "refused"):
        MessageError.__init__(self, reason, message)
