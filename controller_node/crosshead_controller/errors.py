"""Errors of the controller package.

Each subclasses a built-in error too, so callers may catch either (``SettingsError`` is a
``ValueError``).
"""
from __future__ import annotations

from crosshead_model.errors import CrossheadError


class ControllerError(CrossheadError):
    """Base of the controller's errors."""


class SettingsError(ControllerError, ValueError):
    """A controller setting or gain is invalid; the message names it, the expected and the got."""


class InputError(ControllerError, ValueError):
    """A joint state or trajectory handed to the controller is malformed (wrong size, NaN)."""
