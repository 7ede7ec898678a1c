"""The last resort around a node's callbacks (no ROS).

Every known kind of bad input is refused by validation before it reaches the node's state. An
exception that still escapes a callback is a bug; it must not end the process (rclpy would
re-raise it from spin), so it is logged with its traceback (throttled per callback),
counted (``internal_errors`` in /diagnostics) and the callback returns its fallback.
"""
from __future__ import annotations

import functools
import math
import time
import traceback
from collections.abc import Callable
from typing import Any


class CallbackGuard:
    """Wraps callbacks so an unexpected exception is logged, counted and swallowed.

    Args:
        log_error: where the message and traceback go (e.g. a node logger's ``error``).
        period: at most one traceback per callback in this many seconds [s wall].

    Attributes:
        count: exceptions caught so far.
        last: the last one, as "callback: Type: message".
    """

    def __init__(self, log_error: Callable[[str], Any], *, period: float = 5.0):
        self._log = log_error
        self._period = period
        self._logged_at: dict[str, float] = {}
        self.count = 0
        self.last = ""

    def wrap(self, callback: Callable, fallback: Callable[..., Any] | None = None) -> Callable:
        """``callback`` guarded; on an exception returns ``fallback(exc, *args)`` (None if no fallback)."""
        name = getattr(callback, "__name__", repr(callback))

        @functools.wraps(callback)
        def guarded(*args):
            try:
                return callback(*args)
            except Exception as exc:       # the last resort: a bug must not end the node
                self.count += 1
                self.last = f"{name}: {type(exc).__name__}: {exc}"
                now = time.monotonic()
                if now - self._logged_at.get(name, -math.inf) >= self._period:
                    self._logged_at[name] = now
                    self._log(f"internal error in {name} ({self.count} in all); the node keeps running:\n"
                              f"{traceback.format_exc()}")
                return None if fallback is None else fallback(exc, *args)

        return guarded


def failed_service(exc: Exception, request, response):
    """Fallback of a guarded std_srvs/Trigger-like service: unsuccessful, with the error."""
    response.success = False
    response.message = f"internal error: {type(exc).__name__}: {exc}"
    return response


def failed_parameters(exc: Exception, params):
    """Fallback of a guarded set-parameters callback: refused, with the error."""
    from rcl_interfaces.msg import SetParametersResult
    return SetParametersResult(successful=False, reason=f"internal error checking the parameters: "
                                                        f"{type(exc).__name__}: {exc}")
