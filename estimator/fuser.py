"""The estimator side of the fusion service, without zenoh: snapshots in, CoherentSets out.

The service (estimator.services.fusion) feeds each snapshot its assembler releases to
``Fuser.fuse`` and publishes what comes back; queries read ``Fuser.query``, which answers
from the last published sets (estimator.published) without the estimator's lock.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable

import numpy as np
from sklearn.base import clone

from estimator.assembly import Snapshot
from estimator.checkpoint import FusionCheckpoint
from estimator.online import OnlineCoherentSets
from estimator.published import Published
from swarm.wire.schemas import CoherentSets, SetsReply

UPDATE_HISTORY = 100_000  # update times kept for the percentiles


def summarise_ms(values: Iterable[float]) -> dict[str, float | int | None]:
    """``{"p50", "p95", "max", "mean", "count"}`` of durations in ms (None when empty)."""
    data = np.fromiter(values, dtype=float)
    if data.size == 0:
        return {"p50": None, "p95": None, "max": None, "mean": None, "count": 0}
    p50, p95 = np.percentile(data, [50, 95])
    return {
        "p50": round(float(p50), 3),
        "p95": round(float(p95), 3),
        "max": round(float(data.max()), 3),
        "mean": round(float(data.mean()), 3),
        "count": int(data.size),
    }


class Fuser:
    """The estimator side of the service, without zenoh: snapshots in, CoherentSets out.

    ``query`` answers from the last published sets and the estimator frozen with them
    (estimator.published), never waiting for an update.
    A new reference (tracking was reset) starts a fresh clone of the estimator.
    """

    def __init__(self, estimator: OnlineCoherentSets):
        self.estimator = estimator
        self._lock = threading.Lock()
        self._latest: CoherentSets | None = None
        self._published = Published()  # replaced whole, read without the lock
        self.update_ms: deque[float] = deque(maxlen=UPDATE_HISTORY)
        self.max_update_ms = 0.0
        self.fused = 0  # snapshots absorbed, references included

    @property
    def latest(self) -> CoherentSets | None:
        with self._lock:
            return self._latest

    def fuse(
        self, snapshot: Snapshot, stamp: Callable[[], float] = time.time
    ) -> CoherentSets | None:
        """Absorb ``snapshot``; the sets to publish, or None after a reference.

        Raises ValueError (the estimator's) when the snapshot is refused; the estimator is
        then unchanged.
        """
        started = time.perf_counter()
        with self._lock:
            if snapshot.reference:
                fresh = clone(self.estimator)
                fresh.partial_fit(snapshot.positions)
                self.estimator, self._latest = fresh, None
                self._published = Published()
                self.fused += 1
                return None
            est = self.estimator
            est.partial_fit(snapshot.positions)
            self.fused += 1
            elapsed = (time.perf_counter() - started) * 1e3
            self.update_ms.append(elapsed)
            self.max_update_ms = max(self.max_update_ms, elapsed)
            sets = CoherentSets(
                t=snapshot.t,
                step=est.n_snapshots_ + 1,
                ids=snapshot.ids,
                labels=est.labels_,
                eigenvalues=est.eigenvalues_,
                n_sets=est.n_sets_,
                n_observed=snapshot.n_observed,
                stamp=stamp(),
                source_stamps=snapshot.source_stamps,
                positions=snapshot.positions,
                confidence=est.confidence_.astype(np.float32),
            )
            self._latest = sets
            self._published = Published.of(sets, est)
            return sets

    def checkpoint(self, snapshot: Snapshot) -> FusionCheckpoint:
        """The state after ``snapshot`` (the last one fused), for estimator.checkpoint.save.

        Cheap (references, not copies: an update replaces the estimator's arrays); call it
        from the thread that fuses, between two updates.
        """
        with self._lock:
            return FusionCheckpoint.capture(
                self.estimator,
                t=snapshot.t,
                tracked_ids=snapshot.ids,
                index=snapshot.index + 1,
                fused=self.fused,
                latest=self._latest,
            )

    def restore(self, checkpoint: FusionCheckpoint, estimator: OnlineCoherentSets) -> None:
        """Go on from ``checkpoint``, whose estimator was built as ``estimator``."""
        with self._lock:
            self.estimator = estimator
            self._latest = checkpoint.latest
            self._published = Published.of(checkpoint.latest, estimator)
            self.fused = checkpoint.fused

    def query(self, points: np.ndarray | None, probabilities: bool = False) -> SetsReply:
        """The latest sets, and the labels of ``points`` if given (and there are sets), with
        their probabilities of every set if asked."""
        return self._published.answer(points, probabilities)

    def update_summary(self) -> dict[str, float | int | None]:
        with self._lock:
            summary = summarise_ms(self.update_ms)
            if summary["count"]:
                summary["max"] = round(self.max_update_ms, 3)
            return summary
