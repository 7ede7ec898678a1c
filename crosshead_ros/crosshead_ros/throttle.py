"""Throttled warnings: at most one message per key in a period, with what was suppressed."""
from __future__ import annotations

import time


class Throttle:
    """At most one message per key every ``period`` seconds of wall time.

    Args:
        period: least wall time between two messages of one key [s].
    """

    def __init__(self, period: float = 1.0):
        self.period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def ready(self, key: str, now: float | None = None) -> tuple[bool, int]:
        """(may log now, how many of this key were suppressed since the last one logged).

        Args:
            now: wall time [s] (time.monotonic() when None).
        """
        now = time.monotonic() if now is None else now
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return False, 0
        self._last[key] = now
        return True, self._suppressed.pop(key, 0)

    def warn(self, logger, key: str, text: str) -> bool:
        """Log ``text`` as a warning if the key is ready, noting the suppressed ones; True if logged."""
        ok, suppressed = self.ready(key)
        if ok:
            logger.warning(text + (f" ({suppressed} more since the last warning)" if suppressed else ""))
        return ok
