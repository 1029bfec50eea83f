"""Mailboxes between a zenoh callback and the thread that does the work.

A subscriber callback must never wait (one slow callback stalls the whole session), so it
only puts the payload in a mailbox; a worker thread takes it out. ``LatestPayload`` keeps
only the newest payload, ``PayloadQueue`` a few in order, dropping the oldest when full.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from typing import TypeVar

T = TypeVar("T")


class LatestPayload:
    """A one-slot mailbox: a zenoh callback puts payloads in, a worker takes the newest.

    ``put`` never blocks (it only swaps a reference under a lock), so a subscriber
    callback that uses it cannot stall the session however slow the worker is. A payload
    not taken before the next one arrives is dropped and counted in ``superseded``.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._payload: bytes | None = None
        self.received = 0
        self.superseded = 0

    def put(self, payload: bytes) -> None:
        with self._cond:
            if self._payload is not None:
                self.superseded += 1
            self._payload = payload
            self.received += 1
            self._cond.notify()

    def take(self, timeout: float) -> bytes | None:
        """The newest payload not yet taken, waiting up to ``timeout`` s; None if none came."""
        with self._cond:
            if self._payload is None:
                self._cond.wait_for(lambda: self._payload is not None, timeout)
            payload, self._payload = self._payload, None
            return payload


class PayloadQueue:
    """A small FIFO mailbox: a zenoh callback puts payloads in, a worker takes them in order.

    ``put`` never blocks (an append under a lock), so a subscriber callback that uses it
    cannot stall the session. At most ``capacity`` payloads, and with ``max_bytes`` at most
    that many bytes, wait; a ``put`` into a full queue drops the oldest ones, counted in
    ``dropped`` (the worker is that far behind, and the newest is worth more; a payload
    larger than ``max_bytes`` on its own is dropped itself). Unlike LatestPayload, a
    payload followed by a newer one before the worker got to it is still taken, as long as
    the worker keeps up on average.
    """

    def __init__(self, capacity: int = 4, max_bytes: int | None = None) -> None:
        for name, value in (("capacity", capacity), ("max_bytes", max_bytes)):
            if value is None and name == "max_bytes":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.capacity = capacity
        self.max_bytes = max_bytes
        self._cond = threading.Condition()
        self._payloads: deque[bytes] = deque()
        self._bytes = 0
        self.received = 0
        self.dropped = 0

    def __len__(self) -> int:
        with self._cond:
            return len(self._payloads)

    @property
    def bytes_waiting(self) -> int:
        with self._cond:
            return self._bytes

    def put(self, payload: bytes) -> None:
        with self._cond:
            self.received += 1
            if self.max_bytes is not None and len(payload) > self.max_bytes:
                self.dropped += 1
                return
            while len(self._payloads) >= self.capacity or (
                self.max_bytes is not None and self._bytes + len(payload) > self.max_bytes
            ):
                self._bytes -= len(self._payloads.popleft())
                self.dropped += 1
            self._payloads.append(payload)
            self._bytes += len(payload)
            self._cond.notify()

    def take(self, timeout: float) -> bytes | None:
        """The oldest payload waiting, waiting up to ``timeout`` s; None if none came."""
        with self._cond:
            if not self._payloads:
                self._cond.wait_for(lambda: bool(self._payloads), timeout)
            if not self._payloads:
                return None
            payload = self._payloads.popleft()
            self._bytes -= len(payload)
            return payload


def drain(q: queue.Queue[T]) -> list[T]:
    """Everything waiting in ``q`` now, without blocking."""
    items = []
    while True:
        try:
            items.append(q.get_nowait())
        except queue.Empty:
            return items
