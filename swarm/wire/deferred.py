"""Calls made later, all on one thread.

``threading.Timer`` starts a thread per call; 1,000 presence tokens leaving at once (anyone
may declare them) then start 1,000 threads, and that delayed every sample the fusion heard
by ~0.8 s (tests/integration/test_fusion_floods.py). One thread and a heap cost nothing
per call but a push.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

__all__ = ["Deferred"]


class Deferred:
    """``call_later(delay, fn)`` runs ``fn()`` once ``delay`` seconds have passed, in the
    order due; an exception in one is logged, not raised. ``close()`` drops what is not due."""

    def __init__(self, name: str, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._due: list[tuple[float, int, Callable[[], object]]] = []
        self._order = itertools.count()  # ties in time run in the order they were asked
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def call_later(self, delay: float, fn: Callable[[], object]) -> None:
        with self._cond:
            heapq.heappush(self._due, (self._clock() + delay, next(self._order), fn))
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._closing:
                    wait = None if not self._due else self._due[0][0] - self._clock()
                    if wait is not None and wait <= 0:
                        break
                    self._cond.wait(wait)
                if self._closing:
                    return
                _, _, fn = heapq.heappop(self._due)
            try:
                fn()
            except Exception:
                log.exception("a deferred call failed")

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._due.clear()
            self._cond.notify()
        self._thread.join(timeout=5.0)
