"""Rate-limited warnings by reason: a broken sensor or a garbage bus must not flood the log.

``RateLimitedLog.warn(reason, n, detail)`` logs the first occurrence of a reason at once, then
at most one line per reason every ``interval_s`` seconds, carrying the count since the
previous line and the total. Used by the sources / sinks for every drop
(``transports.base``), by the ARS408 decoder and by the runtime's input checks
(``edge.sanitize``). Thread-safe (one lock).
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable


class RateLimitedLog:
    """Warnings by reason, at most one line per reason every ``interval_s`` seconds of
    ``clock`` (default ``time.monotonic``); the first occurrence is logged at once, later lines
    say how many occurred since the previous line. ``totals``: every count, logged or not."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic):
        self.logger, self.interval_s, self.clock = logger, float(interval_s), clock
        self.totals: Counter = Counter()
        self._pending: Counter = Counter()
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def warn(self, reason: str, n: int = 1, detail: str = "") -> bool:
        """Count ``n`` occurrences of ``reason``; returns True if a line was logged."""
        if n <= 0:
            return False
        with self._lock:
            self.totals[reason] += n
            self._pending[reason] += n
            now = self.clock()
            last = self._last.get(reason)
            if last is not None and now - last < self.interval_s:
                return False
            k = self._pending.pop(reason)
            self._last[reason] = now
            total = self.totals[reason]
        since = "" if last is None else f" in the last {now - last:.0f} s"
        self.logger.warning("%s: %d%s (total %d)%s", reason, k, since, total,
                            f"; e.g. {detail[:300]}" if detail else "")
        return True
