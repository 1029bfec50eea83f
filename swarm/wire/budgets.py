"""Per-source budgets: token buckets on messages, bytes and query points, no zenoh.

A service that takes input from many senders gives each sender (its key, or its id) a
budget: a rate per second and a burst. ``SourceBudgets.admit(source, size)`` is the check
a subscriber callback runs on each sample *before* decoding it: a few arithmetic steps
and one dict lookup, so a flood costs the service almost nothing beyond its arrival.
What is over budget is refused and counted by source; the caller counts the reason
(swarm.wire.rejects). The number of sources tracked is capped: a sender that makes up a
new key for every message shares one overflow bucket with every other newcomer, so
neither memory nor the cost per message grows with the number of keys.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["OVERFLOW", "Budget", "SourceBudgets", "TokenBucket"]

OVERFLOW = "<other sources>"
"""The source every newcomer is counted under once ``max_sources`` are tracked."""


@dataclass(frozen=True)
class Budget:
    """``rate`` units per second, with bursts of up to ``burst`` units."""

    rate: float
    burst: float

    def __post_init__(self) -> None:
        for name in ("rate", "burst"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"budget {name} must be a positive number, got {value!r}")

    @classmethod
    def per_second(cls, rate: float, seconds: float = 2.0) -> Budget:
        """``rate`` per second, bursts of ``seconds`` worth."""
        return cls(rate, rate * seconds)


class TokenBucket:
    """A bucket of ``budget.burst`` tokens refilled at ``budget.rate`` per second.

    Not thread-safe on its own (SourceBudgets holds the lock). Starts full.
    """

    __slots__ = ("budget", "level", "stamp")

    def __init__(self, budget: Budget, now: float):
        self.budget = budget
        self.level = budget.burst
        self.stamp = now

    def take(self, amount: float, now: float) -> bool:
        """Take ``amount`` tokens if there are that many; False (nothing taken) if not.

        An amount larger than the burst is never admitted: it could never be paid.
        """
        budget = self.budget
        if now > self.stamp:
            self.level = min(budget.burst, self.level + (now - self.stamp) * budget.rate)
            self.stamp = now
        if amount > self.level:
            return False
        self.level -= amount
        return True


class SourceBudgets:
    """One bucket per source for messages (1 per ``admit``) and one for size (bytes, or
    query points); ``admit`` returns None when admitted, else the reason refused.

    Thread-safe (zenoh callbacks may call at once). ``max_sources`` caps the buckets kept;
    later sources share the OVERFLOW buckets. ``size=None`` leaves out the size bucket.
    """

    def __init__(
        self,
        messages: Budget | None,
        size: Budget | None = None,
        *,
        what: str = "bytes",
        max_sources: int = 1024,
        clock: Callable[[], float] = time.monotonic,
    ):
        if max_sources < 1:
            raise ValueError(f"max_sources must be >= 1, got {max_sources}")
        self.messages, self.size, self.what = messages, size, what
        self.max_sources = max_sources
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[str, tuple[TokenBucket | None, TokenBucket | None]] = {}
        self._refused: Counter[str] = Counter()
        self._reason_messages = "over_budget_messages"
        self._reason_size = f"over_budget_{what}"

    def _buckets_of(self, source: str, now: float) -> tuple[TokenBucket | None, TokenBucket | None]:
        buckets = self._buckets.get(source)
        if buckets is None:
            if len(self._buckets) >= self.max_sources:
                source = OVERFLOW
                buckets = self._buckets.get(OVERFLOW)
            if buckets is None:
                buckets = (
                    None if self.messages is None else TokenBucket(self.messages, now),
                    None if self.size is None else TokenBucket(self.size, now),
                )
                self._buckets[source] = buckets
        return buckets

    def admit(self, source: str, size: float = 0.0) -> str | None:
        """None if ``source`` may send one more item of ``size``; else why not (a reason
        for swarm.wire.rejects: "over_budget_messages" or "over_budget_<what>")."""
        now = self._clock()
        with self._lock:
            count, volume = self._buckets_of(source, now)
            if count is not None and not count.take(1.0, now):
                reason = self._reason_messages
            elif volume is not None and not volume.take(size, now):
                if count is not None:  # the message was not taken after all
                    count.level = min(count.budget.burst, count.level + 1.0)
                reason = self._reason_size
            else:
                return None
            self._refused[source if source in self._buckets else OVERFLOW] += 1
            return reason

    @property
    def refused(self) -> dict[str, int]:
        """Items refused so far, by source (the most refused first)."""
        with self._lock:
            return dict(self._refused.most_common())

    @property
    def sources(self) -> int:
        """Sources tracked (OVERFLOW included once it is used)."""
        with self._lock:
            return len(self._buckets)
