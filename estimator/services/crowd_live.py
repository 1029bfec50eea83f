"""The crowd service: a crowd's coherent sets and regions, live, with forgetting.

It subscribes to every aerial observer's ObservationBatch (``keys.ALL_OBSERVATIONS``:
``swarm replay`` or ``swarm observer``), bins them into protocol steps and, after every
bin that closes, recomputes the sets of the last ``--window`` bins and their regions
(estimator.crowd.CrowdMonitor, the code of ``swarm crowd``'s online estimate), then
publishes a CrowdRegions on ``fleet/crowd/<id>/regions``. The zenoh callback only decodes,
checks and enqueues (refusals counted by reason); the "crowd" thread bins and estimates,
skipping estimates, never observations, when behind. When every observer has left it
closes the last bin (``--exit-when-done``: then exits 0). Why not ``swarm fusion``, and
the rest: docs/crowd.md, "Live".
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from typing import Any

import numpy as np

from estimator.assembly import Rejected, decode_observations
from estimator.crowd import CrowdEstimate, CrowdMonitor
from swarm.wire import keys, schemas
from swarm.wire.mailbox import drain
from swarm.wire.presence import PresenceWatcher, declare_presence
from swarm.wire.rejects import RejectCounter
from swarm.wire.session import undeclare

log = logging.getLogger(__name__)

ROLE = "crowd"
INBOX = 10_000
_STOP = object()


def regions_message(
    estimate: CrowdEstimate, source: str, seq: int, n_sets: int, stamp: float | None = None
) -> schemas.CrowdRegions:
    """The CrowdRegions message of one estimate."""
    fit = estimate.fit
    return schemas.CrowdRegions(
        source=source,
        seq=seq,
        t=estimate.t,
        window_start=fit.window.start_t,
        step=estimate.bin,
        stamp=time.time() if stamp is None else stamp,
        n_sets=n_sets,
        ids=fit.ids,
        labels=fit.labels,
        eigenvalues=fit.eigenvalues,
        regions=tuple(
            schemas.CrowdRegion(
                label=r.label,
                kind=r.kind,
                size=len(r.members),
                polygon=np.asarray(r.polygon, dtype=float).reshape(-1, 2),
            )
            for r in estimate.regions
        ),
    )


def estimate_dict(estimate: CrowdEstimate) -> dict[str, Any]:
    """An estimate as ``swarm crowd`` writes its sets."""
    fit = estimate.fit
    return {
        "t": estimate.t,
        "bin": estimate.bin,
        "window_start_s": fit.window.start_t,
        "pedestrians": fit.n_pedestrians,
        "steps": int(fit.window.n_steps),
        "snapshots": fit.n_snapshots,
        "eigenvalues": [float(v) for v in fit.eigenvalues],
        "sets": [r.to_dict() for r in estimate.regions],
    }


class CrowdService:
    """The zenoh wrapper around a CrowdMonitor (see the module docstring)."""

    def __init__(
        self,
        session: Any,
        monitor: CrowdMonitor,
        *,
        process_id: str = "crowd",
        end_grace: float = 1.0,
        warn_interval: float = 5.0,
    ):
        self.session = session
        self.monitor = monitor
        self.process_id = keys.validate_id(process_id, "crowd id")
        self.end_grace = end_grace
        self.rejects = RejectCounter(log, "rejected message", interval=warn_interval)
        self.done = threading.Event()
        self.latest: CrowdEstimate | None = None
        self.published = 0
        self.batches = 0
        self.counts: Counter[str] = Counter()
        self._inbox: queue.Queue = queue.Queue(maxsize=INBOX)
        self._lock = threading.Lock()
        self._heard: set[str] = set()
        self._last_batch = time.monotonic()
        self._pending_end = False
        self._declared: list[Any] = []
        self._thread: threading.Thread | None = None
        self._publisher: Any = None
        self._watcher: Any = None
        self._token: Any = None

    def start(self) -> None:
        session = self.session
        self._publisher = session.declare_publisher(
            keys.crowd_regions_key(self.process_id), encoding=schemas.ENCODING
        )
        self._thread = threading.Thread(target=self._loop, name="crowd", daemon=True)
        self._thread.start()
        self._watcher = PresenceWatcher(session, role="observer")
        self._declared.append(
            session.declare_subscriber(keys.ALL_OBSERVATIONS, self._on_observations)
        )
        self._token = declare_presence(session, ROLE, self.process_id)

    def close(self) -> None:
        undeclare(*reversed(self._declared))
        self._declared.clear()
        if self._watcher is not None:
            self._watcher.close()
        if self._thread is not None:
            self._inbox.put(_STOP)
            self._thread.join(timeout=30.0)
            if self._thread.is_alive():
                log.error("the crowd thread did not stop")
        undeclare(self._token, self._publisher)

    # ------------------------------------------------------------------ callbacks

    def _on_observations(self, sample: Any) -> None:
        try:
            batch = decode_observations(sample.key_expr, sample.payload)
        except Rejected as exc:
            self.rejects(exc.reason, exc.detail)
            return
        except Exception as exc:  # never let a callback raise
            self.rejects("internal", f"{type(exc).__name__}: {exc}")
            return
        try:
            self._inbox.put_nowait(batch)
        except queue.Full:
            self.rejects("inbox_full", f"{INBOX} batches waiting")

    # ------------------------------------------------------------------ the worker

    def _loop(self) -> None:
        while True:
            try:
                item = self._inbox.get(timeout=0.1)
            except queue.Empty:
                self._maybe_end()
                continue
            closed = False
            for batch in [item, *drain(self._inbox)]:
                if batch is _STOP:
                    return
                closed |= self._absorb(batch)
            if closed:
                self._estimate_and_publish()

    def _absorb(self, batch: schemas.ObservationBatch) -> bool:
        monitor = self.monitor
        late = monitor.bins.late
        try:
            closed = monitor.add(batch.t, batch.ids, batch.positions)
        except ValueError as exc:
            self.rejects("invalid", str(exc))
            return False
        with self._lock:
            self.batches += 1
            self._heard.add(batch.observer)
            self._last_batch = time.monotonic()
            self._pending_end = True
        if monitor.bins.late != late:
            self.rejects("late", f"batch at t={batch.t:g} for a bin already closed")
        return bool(closed)

    def _maybe_end(self) -> None:
        with self._lock:
            if not self._pending_end or time.monotonic() - self._last_batch < self.end_grace:
                return
            heard = set(self._heard)
        live = self._watcher.live_ids("observer") if self._watcher is not None else set()
        if heard & live:
            return
        with self._lock:
            self._pending_end = False
        log.info("every observer heard from has left: closing the last bin")
        if self.monitor.flush():
            self._estimate_and_publish()
        self.done.set()

    def _estimate_and_publish(self) -> None:
        started = time.perf_counter()
        try:
            estimate = self.monitor.estimate()
        except Exception as exc:  # a bad window must not kill the service
            log.exception("estimate failed")
            self.counts[f"estimate_failed:{type(exc).__name__}"] += 1
            return
        if estimate is None:
            self.counts["too_few_pedestrians"] += 1
            return
        message = regions_message(
            estimate, self.process_id, self.published, self.monitor.settings.n_sets
        )
        try:
            self._publisher.put(message.to_bytes())
        except Exception as exc:
            log.warning("publish failed: %s", exc)
            self.counts["publish_failed"] += 1
            return
        self.latest = estimate
        self.published += 1
        log.debug(
            "bin %d (t=%g s): %d pedestrians, kinds %s (%.0f ms)",
            estimate.bin,
            estimate.t,
            estimate.fit.n_pedestrians,
            [r.kind for r in estimate.regions],
            1e3 * (time.perf_counter() - started),
        )

    def stats(self) -> dict[str, Any]:
        return {
            "batches": self.batches,
            "published": self.published,
            "estimates": self.monitor.estimates,
            "late": self.monitor.bins.late,
            "rejected": self.rejects.counts,
            "skipped": dict(self.counts),
        }

    def status_line(self) -> str:
        latest = self.latest
        kinds = "none yet" if latest is None else ", ".join(r.kind for r in latest.regions)
        t = "-" if latest is None else f"{latest.t:g}"
        return (
            f"crowd {self.process_id}: {self.batches} batches, {self.published} estimates "
            f"published (t={t} s: {kinds}), rejected {self.rejects.total}"
        )
