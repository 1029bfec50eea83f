"""One way to count refused input and log it without flooding the log.

Every service refuses bad input the same way: it counts it by reason, logs a warning, and
goes on. The first refusal of each reason is logged at once; after that at most one line
per reason every ``interval`` seconds, saying how many came in between, so a flood of
garbage costs a few lines a minute, not one per message.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

DETAIL_LIMIT = 300  # characters of a detail that reach the log: a hostile one stays short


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
        self._last_logged: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def __call__(self, reason: str, detail: object) -> None:
        """Count one refusal of ``reason``; log it unless this reason was logged lately."""
        now = self._clock()
        with self._lock:
            self._counts[reason] += 1
            count = self._counts[reason]
            last = self._last_logged.get(reason)
            if self._logger is None or (last is not None and now - last < self._interval):
                self._suppressed[reason] += 1
                return
            self._last_logged[reason] = now
            suppressed = self._suppressed.pop(reason, 0)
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
