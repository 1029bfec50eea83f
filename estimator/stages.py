"""Where a fused update's latency goes: stage stamps per world time, and their percentiles.

The fusion service (estimator.services.fusion) stamps, for each world time, every
message's arrival (zenoh callback entered) and enqueueing (decoded and checked), the
release of its snapshot by the assembler, the estimator's start and end, and the return
of the publisher's ``put``. :class:`StageClock` turns those stamps into one sample per
stage and published update, in a bounded history, and :meth:`StageClock.summary` into
p50/p95/max per stage (docs/fusion.md, "Latency stages"). Wall-clock seconds
(time.time()) throughout: the sources' stamps are wall-clock times of other processes, on
the same host in the benchmark.

Pure bookkeeping, no I/O; thread-safe (one lock): the zenoh callbacks, the assembler
thread and the estimator thread each stamp their part.
"""

from __future__ import annotations

import threading
from collections import Counter, OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from estimator.fuser import summarise_ms

# name -> what it measures, in pipeline order (the benchmark's table keeps this order)
STAGES: Mapping[str, str] = {
    "source_to_fusion": "a source's stamp to its message's arrival at the fusion (one "
    "sample per message: network and router, wall clocks of one host)",
    "decode": "a message's decode and checks in the zenoh callback (one per message)",
    "wait_for_sources": "the world time's first message enqueued to its last",
    "assembler": "the last message enqueued to the snapshot's release (inbox + assembly)",
    "queue": "the snapshot's release to the estimator's start (the work queue)",
    "update": "the estimator's update and building the sets (Fuser.fuse)",
    "publish": "encoding the sets and the publisher's put",
    "in_fusion": "a source's stamp to the sets' publication (one sample per source: what "
    "the monitor's latency is, less the sets' own transit)",
}
STAGE_HISTORY = 20_000  # samples kept per stage (the percentiles are of these)
MAX_OPEN = 256  # world times stamped but not finished (late, skipped, dropped ones pruned)
MAX_PER_TIME = 64  # messages stamped per world time (more: a flood, not another source)


@dataclass
class _Times:
    """The stamps of one world time so far."""

    arrivals: list[tuple[float, float]] = field(default_factory=list)  # (stamp, arrived)
    decode: list[float] = field(default_factory=list)  # s, per message
    first: float | None = None  # first message enqueued
    last: float | None = None  # last message enqueued
    released: float | None = None
    released_by: str = ""


class StageClock:
    """Stage stamps by world-time key (estimator.assembly.time_key), and their samples.

    Call :meth:`arrived` per message, :meth:`released` when its snapshot leaves the
    assembler and :meth:`finished` once its sets are published; a time that is never
    finished (a reference, a skipped or stale snapshot, a late message) is forgotten when
    a later time finishes, or when more than ``max_open`` are open; at most
    ``max_per_time`` messages of one time are stamped (memory stays bounded whatever
    the senders send). Only times stamped
    from the first message on give samples (a replayed history does not).
    """

    def __init__(
        self,
        history: int = STAGE_HISTORY,
        max_open: int = MAX_OPEN,
        max_per_time: int = MAX_PER_TIME,
    ):
        if min(history, max_open, max_per_time) < 1:
            raise ValueError(
                "history, max_open and max_per_time must be positive, got "
                f"{history}, {max_open}, {max_per_time}"
            )
        self._lock = threading.Lock()
        self._open: OrderedDict[int, _Times] = OrderedDict()
        self._max_open = max_open
        self._max_per_time = max_per_time
        self._finished_key: int | None = None
        self._samples: dict[str, deque[float]] = {n: deque(maxlen=history) for n in STAGES}
        self._released_by: Counter[str] = Counter()

    def arrived(self, key: int, stamp: float, arrived: float, enqueued: float) -> None:
        """A message of world time ``key``: its sender's ``stamp``, when its callback began
        (``arrived``) and when it was decoded and enqueued (``enqueued``)."""
        with self._lock:
            if self._finished_key is not None and key <= self._finished_key:
                return  # late for a time already published (or forgotten)
            times = self._open.get(key)
            if times is None:
                times = self._open[key] = _Times()
                while len(self._open) > self._max_open:
                    self._open.popitem(last=False)
            if times.released is not None or len(times.arrivals) >= self._max_per_time:
                return  # after the release (not part of that snapshot), or a flood
            times.arrivals.append((stamp, arrived))
            times.decode.append(enqueued - arrived)
            times.first = enqueued if times.first is None else min(times.first, enqueued)
            times.last = enqueued if times.last is None else max(times.last, enqueued)

    def released(self, key: int, at: float, by: str) -> None:
        """The assembler released the snapshot of ``key`` at ``at``, ``by`` "complete",
        "window" or "flush"."""
        with self._lock:
            times = self._open.get(key)
            if times is None or times.released is not None or times.last is None:
                return
            times.released, times.released_by = at, by

    def finished(self, key: int, started: float, done: float, published: float) -> None:
        """The sets of ``key`` were published: the estimator began at ``started``, was done
        at ``done``, and ``put`` returned at ``published``. Records one sample per stage
        and forgets ``key`` and every earlier time."""
        with self._lock:
            times = self._open.pop(key, None)
            while self._open and next(iter(self._open)) < key:
                self._open.popitem(last=False)
            self._finished_key = key
            if times is None or times.released is None:
                return
            assert times.first is not None and times.last is not None
            s = self._samples
            for stamp, arrived in times.arrivals:
                s["source_to_fusion"].append(_ms(arrived - stamp))
                s["in_fusion"].append(_ms(published - stamp))
            s["decode"].extend(_ms(d) for d in times.decode)
            s["wait_for_sources"].append(_ms(times.last - times.first))
            s["assembler"].append(_ms(times.released - times.last))
            s["queue"].append(_ms(started - times.released))
            s["update"].append(_ms(done - started))
            s["publish"].append(_ms(published - done))
            self._released_by[times.released_by] += 1

    def summary(self) -> dict[str, Any]:
        """``{stage: {"p50", "p95", "max", "mean", "count"}}`` in ms, in STAGES order, and
        ``released_by``: how the measured snapshots were released."""
        with self._lock:
            out: dict[str, Any] = {n: summarise_ms(self._samples[n]) for n in STAGES}
            out["released_by"] = dict(sorted(self._released_by.items()))
            return out


def _ms(seconds: float) -> float:
    return seconds * 1e3
