"""A sensor's bounded history of what it published, so a restarted fusion can catch up.

:class:`History` is the ring, bounded in entries and bytes, and the selection by world
time a history query asks for (``<key>?after=<t>``: every entry with a later time);
:class:`HistoryServer` serves one on a queryable (``keys.observer_history_key(id)``,
``keys.glider_history_key(id)``). docs/sensors.md has the bounds and what they cover."""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

from swarm.wire.queries import QueryWorker
from swarm.wire.schemas import ENCODING, MAX_TIME, TIME_QUANTUM

log = logging.getLogger(__name__)

__all__ = [
    "AFTER_PARAMETER",
    "DEFAULT_BYTES",
    "DEFAULT_ITEMS",
    "TIME_QUANTUM",
    "History",
    "HistoryServer",
    "Selection",
    "parse_after",
    "time_key",
]

DEFAULT_ITEMS = 256
DEFAULT_BYTES = 64 * 1024 * 1024

AFTER_PARAMETER = "after"
"""The selector parameter of a history query: ``<key>?after=<world time>`` asks for every
entry with a later time; without it, for the whole history."""


def time_key(t: float) -> int:
    """``t`` in units of TIME_QUANTUM, rounded: the integer entries are compared by. Times
    beyond +-MAX_TIME (which no message carries: the schemas refuse them) count as that
    bound, so no time can overflow the key."""
    return round(max(-MAX_TIME, min(MAX_TIME, t)) / TIME_QUANTUM)


def parse_after(value: str | None) -> float | None:
    """The ``after`` parameter of a history query as a float (None when absent).

    Raises ValueError for anything but a finite decimal number.
    """
    if value is None or value == "":
        return None
    try:
        after = float(value)
    except ValueError:
        raise ValueError(f"{AFTER_PARAMETER}={value[:40]!r} is not a number") from None
    if not math.isfinite(after) or abs(after) > MAX_TIME:
        raise ValueError(
            f"{AFTER_PARAMETER} must be a finite time within +-{MAX_TIME:g} s, got {value[:40]!r}"
        )
    return after


@dataclass(frozen=True)
class Selection:
    """The answer to a history query, oldest first.

    ``complete`` is False when an entry newer than ``after`` was evicted (the ring no
    longer reaches back that far); ``oldest`` is the time of the oldest entry kept.
    """

    times: tuple[float, ...]
    payloads: tuple[bytes, ...]
    complete: bool
    oldest: float | None

    def __len__(self) -> int:
        return len(self.payloads)


class History:
    """A bounded ring of (world time, payload), oldest first (see the module docstring).

    Thread-safe: the sensor's main thread appends while a query thread selects.
    """

    def __init__(self, max_items: int = DEFAULT_ITEMS, max_bytes: int = DEFAULT_BYTES):
        for name, value in (("max_items", max_items), ("max_bytes", max_bytes)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.max_items = max_items
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._entries: deque[tuple[int, float, bytes]] = deque()
        self._bytes = 0
        self._evicted_key: int | None = None  # newest time key evicted since the last reset
        self.evicted = 0  # entries evicted (or not kept) since the start
        self.restarts = 0  # times the history started afresh (the world restarted)

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def nbytes(self) -> int:
        """Payload bytes held now."""
        with self._lock:
            return self._bytes

    def append(self, t: float, payload: bytes) -> None:
        """Keep ``payload`` (published for world time ``t``), evicting the oldest as needed."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        payload = bytes(payload)
        key = time_key(t)
        with self._lock:
            if self._entries and key <= self._entries[-1][0]:
                self._entries.clear()  # the world restarted: the old run means nothing now
                self._bytes = 0
                self._evicted_key = None
                self.restarts += 1
            if len(payload) > self.max_bytes:
                while self._entries:
                    self._evict()
                self._evicted_key = key
                self.evicted += 1
                return
            self._entries.append((key, t, payload))
            self._bytes += len(payload)
            while len(self._entries) > self.max_items or self._bytes > self.max_bytes:
                self._evict()

    def _evict(self) -> None:
        key, _, payload = self._entries.popleft()
        self._bytes -= len(payload)
        self._evicted_key = key if self._evicted_key is None else max(key, self._evicted_key)
        self.evicted += 1

    def since(self, after: float | None = None) -> Selection:
        """The entries with a time later than ``after`` (all of them for None), oldest first."""
        with self._lock:
            if after is None:
                chosen = list(self._entries)
                complete = self._evicted_key is None
            else:
                floor = time_key(after)
                chosen = [entry for entry in self._entries if entry[0] > floor]
                complete = self._evicted_key is None or self._evicted_key <= floor
            oldest = self._entries[0][1] if self._entries else None
        return Selection(
            times=tuple(t for _, t, _ in chosen),
            payloads=tuple(p for _, _, p in chosen),
            complete=complete,
            oldest=oldest,
        )


class HistoryServer:
    """Serves a History on ``key``: ``<key>?after=<t>`` gets every entry with a later world
    time, one reply each, oldest first, and a reply error at the end when the history no
    longer reaches back to ``after`` ("history truncated: ..."). Replies carry the payloads
    exactly as they were published; a long answer runs on the worker's thread
    (swarm.wire.queries), never in a zenoh callback.
    """

    def __init__(
        self, session: Any, key: str, history: History, what: str = "entries", *,
        max_waiting: int = 16,
    ):  # fmt: skip
        self.key = key
        self.history = history
        self.what = what
        self.answered = 0
        self.bad_queries = 0
        self._worker = QueryWorker(
            session, key, self._answer, max_waiting=max_waiting,
            busy=b"busy: too many history queries waiting", name=f"history {key}",
        )  # fmt: skip

    @property
    def refused(self) -> int:
        """Queries refused: malformed, or too many waiting."""
        return self.bad_queries + self._worker.refused

    def _answer(self, query: Any) -> None:
        try:
            after = parse_after(query.parameters.get(AFTER_PARAMETER))
        except ValueError as exc:
            self.bad_queries += 1
            log.warning("refused a history query on %s: %s", self.key, exc)
            query.reply_err(str(exc).encode())
            return
        selection = self.history.since(after)
        for payload in selection.payloads:
            query.reply(self.key, payload, encoding=ENCODING)
        if not selection.complete:
            query.reply_err(
                f"history truncated on {self.key}: asked for t > {after}, the oldest of the "
                f"{len(self.history)} {self.what} kept is t={selection.oldest}".encode()
            )
        self.answered += 1
        log.info(
            "history query on %s after t=%s: %d %s%s",
            self.key,
            after,
            len(selection),
            self.what,
            "" if selection.complete else " (truncated)",
        )

    def close(self) -> None:
        """Undeclare the queryable and stop (queries still waiting are refused)."""
        self._worker.close()
