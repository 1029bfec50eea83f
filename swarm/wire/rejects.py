"""One way to count refused input and log it without flooding the log.

Every service refuses bad input the same way: it counts it by reason, logs a warning, and
goes on. The first refusal of each reason is logged at once; after that at most one line
per reason every ``interval`` seconds, saying how many came in between, so a flood of
garbage costs a few lines a minute, not one per message. ``LogThrottle`` is that rule for
any line logged per cause (a process joining, a token ignored): ``burst`` lines per cause
every ``interval`` seconds, then the next says how many were left out.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

DETAIL_LIMIT = 300  # characters of a detail that reach the log: a hostile one stays short


class LogThrottle:
    """At most ``burst`` lines per cause every ``interval`` seconds. Thread-safe.

    ``allow(cause)`` is None for a line to leave out, else how many of that cause were
    left out since its last line (for the line to say so).
    """

    def __init__(
        self,
        interval: float = 5.0,
        burst: int = 1,
        clock: Callable[[], float] = time.monotonic,
    ):
        self._interval, self._burst, self._clock = interval, burst, clock
        self._lock = threading.Lock()
        self._window: dict[str, tuple[float, int]] = {}  # cause -> (start, lines in it)
        self._left_out: Counter[str] = Counter()

    def allow(self, cause: str) -> int | None:
        now = self._clock()
        with self._lock:
            start, lines = self._window.get(cause, (None, 0))
            if start is None or now - start >= self._interval:
                start, lines = now, 0
            if lines >= self._burst:
                self._left_out[cause] += 1
                return None
            self._window[cause] = (start, lines + 1)
            return self._left_out.pop(cause, 0)


class RejectCounter:
    """Counts refusals by reason; logs ``<what> (<reason>, <n> so far): <detail>``.

    ``what`` names the refusal ("rejected world truth", "skipped snapshot"). Thread-safe:
    zenoh callbacks and worker threads may call it at once. With ``logger=None`` it only counts.
    """

    def __init__(
        self,
        logger: logging.Logger | None,
        what: str,
        *,
        interval: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self._logger, self._what = logger, what
        self._interval, self._clock = interval, clock
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._throttle = LogThrottle(interval, clock=clock)

    def __call__(self, reason: str, detail: object) -> None:
        """Count one refusal of ``reason``; log it unless this reason was logged lately."""
        with self._lock:
            self._counts[reason] += 1
            count = self._counts[reason]
        if self._logger is None:
            return
        suppressed = self._throttle.allow(reason)
        if suppressed is None:
            return
        more = f" ({suppressed} more since the last warning)" if suppressed else ""
        text = str(detail)[:DETAIL_LIMIT]
        self._logger.warning("%s (%s, %d so far): %s%s", self._what, reason, count, text, more)

    reject = __call__

    @property
    def counts(self) -> dict[str, int]:
        """Refusals so far by reason, sorted by reason."""
        with self._lock:
            return dict(sorted(self._counts.items()))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
