"""The sets a fusion published lately, to publish again after its link to the router came
back: what went out just before a hung process noticed its session was gone was lost on
the wire (docs/fusion.md, "Gaps"). Pure: the caller passes the clock."""

from __future__ import annotations

from collections import deque

REPUBLISH_WINDOW = 2.0
"""Seconds before a reconnection whose publications are sent again: twice the zenoh lease
(swarm.wire.presence.LEASE_MS), the longest a dead link can go unnoticed once the process
runs; a hang itself is longer, so what was published before it is not sent twice."""

RECENT_LIMIT = 256
"""Publications kept at most (a second of a fast replay)."""


class RecentPublications:
    """A bounded ring of (time, payload) of what was published, oldest first."""

    def __init__(self, limit: int = RECENT_LIMIT, window: float = REPUBLISH_WINDOW):
        self.window = window
        self._ring: deque[tuple[float, bytes]] = deque(maxlen=limit)

    def add(self, payload: bytes, now: float) -> None:
        self._ring.append((now, payload))

    def since(self, now: float) -> list[bytes]:
        """What was published in the last ``window`` seconds before ``now``, oldest first."""
        return [payload for at, payload in self._ring if now - at <= self.window]
