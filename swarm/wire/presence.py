"""Who is running: one zenoh liveliness token per process, ``fleet/presence/<role>/<id>``.

``declare_presence`` declares a process's token, ``live_processes`` lists the live ones,
``PresenceWatcher`` calls back on joins and leaves. How fast a killed, hung or
reconnecting process is noticed depends on zenoh's transport settings:
LIVENESS_SETTINGS (a 1 s lease) gets it within 2 s (docs/presence.md has the reasons and
the measurements)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from swarm.wire import keys
from swarm.wire.rejects import LogThrottle

log = logging.getLogger(__name__)
# Tokens anyone may declare: a flood of odd ones must not flood the log.
_ignored_lines = LogThrottle(interval=5.0)


def _ignore(exc: Exception) -> None:
    left_out = _ignored_lines.allow("ignored token")
    if left_out is not None:
        more = f" ({left_out} more since)" if left_out else ""
        log.warning("ignoring presence token: %s%s", exc, more)


LEASE_MS = 1000
"""Transport lease of every process (ms): a hung process's token goes after this long."""
KEEP_ALIVE = 4
"""Keep-alives per lease (zenoh's default): one every 250 ms with LEASE_MS."""
RECONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""How often a client retries a lost router (zenoh's default is 1,000 ms up to 4,000 ms)."""

LIVENESS_SETTINGS: dict[str, object] = {
    "transport/link/tx/lease": LEASE_MS,
    "transport/link/tx/keep_alive": KEEP_ALIVE,
    "connect/retry": RECONNECT_RETRY,
}
"""Zenoh configuration (key -> value, for make_config's ``extra``) under which a killed or
hung process is noticed within 2 s and clients are back within about a second of a
restarted router (see the module docstring for the measurements)."""


@dataclass(frozen=True, order=True)
class Process:
    """A live process of the swarm, as its presence token names it."""

    role: str
    id: str

    @property
    def key(self) -> str:
        return keys.presence_key(self.role, self.id)

    @classmethod
    def from_key(cls, key: object) -> Process:
        role, process_id = keys.presence_from_key(key)
        return cls(role, process_id)

    def __str__(self) -> str:
        return f"{self.role}/{self.id}"


def declare_presence(session: zenoh.Session, role: str, process_id: str) -> zenoh.LivelinessToken:
    """Declare this process alive as ``role``/``process_id``.

    Keep the returned token referenced for as long as the process should be seen: a
    token that is garbage-collected is undeclared at once.
    """
    key = keys.presence_key(role, process_id)
    token = session.liveliness().declare_token(key)
    log.debug("presence declared: %s", key)
    return token


def live_processes(
    session: zenoh.Session, timeout: float = 2.0, role: str | None = None
) -> list[Process]:
    """The processes alive now (sorted), optionally of one role.

    Returns as soon as every reply is in; ``timeout`` bounds the wait.
    """
    found: set[Process] = set()
    for reply in session.liveliness().get(keys.presence_wildcard(role), timeout=timeout):
        if reply.ok is None:
            continue
        try:
            found.add(Process.from_key(reply.ok.key_expr))
        except keys.KeyExprError as exc:
            _ignore(exc)
    return sorted(found)


class PresenceWatcher:
    """Tracks live processes and calls back when one joins or leaves.

    Built on a liveliness subscriber with history, so processes already running are
    reported as joins first. ``on_join``/``on_leave`` run on a zenoh thread: keep them
    short (a slow callback stalls the whole session); an exception in one is logged,
    not raised. ``wait_for_join``/``wait_for_leave`` block with a timeout, for tests and
    launchers that must not sleep a fixed time.

    For a service that must stop talking to a robot that is gone (the planner and its
    boats): keep one watcher (``role="boat"``), ask ``is_live(Process("boat", id))``
    before sending and skip a boat that is not, and use ``on_leave`` / ``on_join`` to
    pause its mission and resume it (a hung boat that comes back rejoins by itself).
    A killed robot leaves within milliseconds; a hung one within the lease (LEASE_MS
    with LIVENESS_SETTINGS). ``changed_at(process)`` is when this watcher last heard it
    join or leave (time.monotonic()). When this watcher's own router goes, every process
    seems to leave, and they rejoin when the session reconnects.
    """

    def __init__(
        self,
        session: zenoh.Session,
        on_join: Callable[[Process], object] | None = None,
        on_leave: Callable[[Process], object] | None = None,
        *,
        role: str | None = None,
    ):
        self._on_join, self._on_leave = on_join, on_leave
        self._live: set[Process] = set()
        self._changed_at: dict[Process, float] = {}
        self._changed = threading.Condition()
        self._subscriber = session.liveliness().declare_subscriber(
            keys.presence_wildcard(role), self._on_sample, history=True
        )

    @property
    def live(self) -> frozenset[Process]:
        """The processes alive now, as far as this watcher has heard."""
        with self._changed:
            return frozenset(self._live)

    def is_live(self, process: Process) -> bool:
        """True while ``process`` is alive, as far as this watcher has heard."""
        with self._changed:
            return process in self._live

    def live_ids(self, role: str) -> frozenset[str]:
        """The ids of the live processes of ``role``."""
        with self._changed:
            return frozenset(p.id for p in self._live if p.role == role)

    def changed_at(self, process: Process) -> float | None:
        """When ``process`` last joined or left (time.monotonic()), None if never heard."""
        with self._changed:
            return self._changed_at.get(process)

    def wait_until(self, predicate: Callable[[frozenset[Process]], bool], timeout: float) -> bool:
        """Wait until ``predicate(live)`` holds; False if ``timeout`` seconds pass first."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(frozenset(self._live)), timeout)

    def wait_for_join(self, process: Process, timeout: float) -> bool:
        """Wait until ``process`` is alive; False on timeout."""
        return self.wait_until(lambda live: process in live, timeout)

    def wait_for_leave(self, process: Process, timeout: float) -> bool:
        """Wait until ``process`` is gone; False on timeout."""
        return self.wait_until(lambda live: process not in live, timeout)

    def close(self) -> None:
        """Stop watching (closing the session does it too)."""
        try:
            self._subscriber.undeclare()
        except Exception as exc:  # the session may be closed already
            log.debug("presence watcher undeclare: %s", exc)

    def __enter__(self) -> PresenceWatcher:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            process = Process.from_key(sample.key_expr)
        except keys.KeyExprError as exc:
            _ignore(exc)
            return
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._changed:
            if joined == (process in self._live):
                return  # repeated news
            (self._live.add if joined else self._live.discard)(process)
            self._changed_at[process] = time.monotonic()
            self._changed.notify_all()
        log.debug("%s %s", "joined:" if joined else "left:", process)
        callback = self._on_join if joined else self._on_leave
        if callback is not None:
            try:
                callback(process)
            except Exception:
                log.exception("presence callback failed for %s", process)
