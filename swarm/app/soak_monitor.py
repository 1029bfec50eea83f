"""What ``swarm bench soak``'s own zenoh client hears: times only, never the messages.

:class:`Heard` subscribes to the world's truth, the fusion's sets and every sensor role's
messages (swarm.wire.roles) and keeps, per source, the receive time and world time of each
message, and the sources of each CoherentSets: enough to tell when a killed process's data
flowed again and which updates were lost, at a small cost on a loaded machine.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import msgpack

from swarm.wire import keys, roles
from swarm.wire.session import undeclare

log = logging.getLogger(__name__)


class Heard:
    """World times heard per source, and every CoherentSets' time and sources. Thread-safe.

    The zenoh callbacks only queue the bytes; one worker reads them (a slow callback would
    stall the session). It reads only the fields it needs (the schemas' validation is the
    services' job, and too slow to do here on every message)."""

    def __init__(self, session: Any, sources: Iterable[str] | None = None):
        """``sources``: the sensors to follow, as ``<role>/<id>`` (default: every key of
        every sensor role). Named, an attacker's flood on another key never reaches this
        client: the router drops it, and the soak measures the swarm, not its own backlog."""
        self._lock = threading.Lock()
        self.truth: list[tuple[float, float]] = []  # (monotonic, world t)
        self.data: dict[str, list[tuple[float, float]]] = defaultdict(list)  # source -> ...
        self.sets: list[tuple[float, float, tuple[str, ...]]] = []  # (monotonic, t, sources)
        self.rejected = 0
        # A sensor's messages are kind <role>, from source <role>/<its sender field>.
        self._senders = {r.name: r.source.sender for r in roles.sources()}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker = threading.Thread(target=self._work, name="soak monitor", daemon=True)
        self._worker.start()
        self._subscribers = [
            session.declare_subscriber(key, self._callback(kind))
            for kind, key in (
                ("truth", keys.WORLD_TRUTH_KEY),
                ("sets", keys.FUSION_SETS_KEY),
                *self._sensor_keys(sources),
            )
        ]

    @staticmethod
    def _sensor_keys(sources: Iterable[str] | None) -> list[tuple[str, str]]:
        if sources is None:
            return [(r.name, r.source.channel.wildcard()) for r in roles.sources()]
        out = []
        for name in sorted(sources):
            role, sensor = name.split("/", 1)
            source = roles.ROLES[role].source
            assert source is not None, role
            channel = source.channel
            out.append((role, channel.key(id=sensor)))
        return out

    def _callback(self, kind: str):
        put = self._queue.put

        def on_sample(sample: Any) -> None:
            try:
                put((kind, time.monotonic(), sample.payload.to_bytes()))
            except Exception:  # never raise into zenoh
                log.exception("soak monitor: cannot queue a sample")

        return on_sample

    def _work(self) -> None:
        # Only the fields the soak needs, straight from msgpack: validating every 480 KB
        # truth and every 20,000-label set would cost this process a good part of a core
        # on a 2-core machine, and a monitor that falls behind makes the router queue.
        while (item := self._queue.get()) is not None:
            kind, at, payload = item
            try:
                fields = msgpack.unpackb(payload, raw=False)
                t = float(fields["t"])
                if kind == "sets":
                    row: tuple[Any, ...] = (at, t, tuple(fields["source_stamps"]))
                elif kind != "truth":
                    source = f"{kind}/{fields[self._senders[kind]]}"
            except Exception:  # anything malformed: counted, never fatal
                with self._lock:
                    self.rejected += 1
                continue
            with self._lock:
                if kind == "truth":
                    self.truth.append((at, t))
                elif kind == "sets":
                    self.sets.append(row)
                else:
                    self.data[source].append((at, t))

    def world_t(self) -> float | None:
        with self._lock:
            return self.truth[-1][1] if self.truth else None

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return len(self.truth), len(self.sets)

    def data_after(self, source: str, since: float, world_t: float) -> float | None:
        """Monotonic time of the first message of ``source`` received after ``since`` for
        a world time after ``world_t`` (the fusion: any sets received after ``since``)."""
        with self._lock:
            if source == "fusion":
                rows = [(at, t) for at, t, _ in self.sets]
            else:
                rows = self.data.get(source, [])
            return next((at for at, t in rows if at > since and t > world_t), None)

    def close(self) -> None:
        undeclare(*self._subscribers)
        self._queue.put(None)
        self._worker.join(30.0)
