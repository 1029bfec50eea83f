"""`swarm fusion`: observations and glider fixes in, coherent sets out, over zenoh.

The service subscribes to every observer's ObservationBatch (``keys.ALL_OBSERVATIONS``) and
every glider's GliderFix (``keys.ALL_GLIDER_FIXES``), assembles one snapshot per world time
(:mod:`estimator.assembly`: merging, the window, late and duplicate messages, the tracked
particles), feeds the snapshots to :class:`~estimator.online.OnlineCoherentSets` and
publishes a CoherentSets on ``keys.FUSION_SETS_KEY`` after every update. A queryable on
``keys.FUSION_QUERY_KEY`` answers a SetsQuery with the latest sets and the labels of the
query's points (``predict``).

Threads, so that no zenoh callback ever waits (one slow callback stalls the session):

- zenoh callbacks only decode, check and enqueue: a refused sample is counted by reason
  (``assembly.REJECT_REASONS``; plus "inbox_full" when the assembler thread is 10,000
  messages behind, and "internal" for an exception the checks did not foresee) and logged
  as a rate-limited warning, never raised;
- the "assembler" thread runs the SnapshotAssembler under a lock and hands released
  snapshots to a bounded queue (a full queue drops the snapshot, counted "backlog"; a
  reference is never dropped);
- the "estimator" thread calls ``partial_fit`` (the first snapshot is the reference) and
  publishes; a refused snapshot is logged and counted, and a refused reference resets
  tracking so the next snapshot becomes the reference;
- the "queries" thread answers queries; it shares a lock with the estimator thread, so a
  reply never sees a half-updated estimator (a query waits at most one update).

Presence: a PresenceWatcher follows the observers' and gliders' tokens. Joins and leaves are
logged ("observer o2 left"), and the live set goes to the assembler, which releases a time
as soon as every live source has reported for it; when a source dies the service goes on
with the others. The live set also guards the reference (the tracked particles): a snapshot
that a live source did not report in is not taken as the reference, so one observer that
lost a truth cannot leave its region untracked for the whole run; after
``--reference-patience`` such snapshots the best of them is taken anyway, with a warning
(see :mod:`estimator.assembly`). Glider velocities are not used: the estimator needs positions only.

Published sets: ``step`` is the number of snapshots fused so far, the reference included;
``positions`` are the snapshot's fused positions (NaN rows for particles not seen);
``source_stamps`` the publication stamp of every source fused into that snapshot.
Publication uses zenoh's default congestion control for puts (drop, never block): a slow
subscriber must not stall the estimator, and the next update supersedes a lost one.

At exit (SIGINT/SIGTERM: exit code 0) ``--stats FILE.json`` gets the counters (see
:meth:`FusionService.stats`).

Checkpoints and resuming (``--checkpoint FILE``). The service saves its learned state
(:mod:`estimator.checkpoint`: the estimator, the tracked particles, the world time of the
last snapshot fused) after the reference, every ``--checkpoint-every`` snapshots fused and
at exit, from a thread of its own, atomically. Started with a checkpoint file that exists,
it refuses a damaged or mismatched one (exit 1, the file named in the error) and otherwise
resumes: it subscribes, waits (at most ``--history-wait`` s) until every live observer and
glider has been heard live, then asks their history queryables (swarm.wire.history) for every
message after the checkpoint's time and replays them before any live data:

- the replay is assembled by world time: each time's messages, in source order, are
  released together (``flush``) up to the newest time every answering source has sent;
  later times stay open for the live messages that complete them, and a live message that
  the history held already is skipped (counted ``live_duplicates``);
- no snapshot is dropped for backlog until the estimator has caught up with the history
  and with the live messages that queued up meanwhile ("caught up with live data"): the
  assembler waits for the estimator instead.

Why the result equals an uninterrupted run's: the estimator is deterministic given its
state and the sequence of snapshots, the checkpoint restores its state exactly (the
random generator included), and the replayed snapshots hold the same messages as the
live ones did, provided the live run released each time with every source's message in
it (sources live and reporting in order, as the assembler's "complete" rule waits for)
and the histories reach back to the checkpoint (a sensor's reply error says when they do
not; logged). Waiting for live data before asking closes the gap between the two: a
source heard live before the question has its later messages delivered live, and its
earlier ones are in its answer. One more proviso: a particle seen by three or more sources
at one time is merged by a floating-point sum whose order is the order of the messages,
arrival order live and source order in the replay, so those means can differ in the last
bit (with two sources the sum is exact either way).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.base import clone

from swarm.wire import keys, schemas
from swarm.wire.history import AFTER_PARAMETER
from swarm.wire.schemas import CoherentSets, SchemaError, SetsQuery, SetsReply

from .assembly import (
    GLIDER_ID_BASE,
    REFERENCE_PATIENCE,
    Rejected,
    Snapshot,
    SnapshotAssembler,
    decode_glider_fix,
    decode_observations,
    glider_particle_id,
    source_name,
    time_key,
)
from .checkpoint import (
    CheckpointError,
    FusionCheckpoint,
    check_compatible,
    restore_assembler,
)
from .checkpoint import load as load_checkpoint
from .checkpoint import save as save_checkpoint
from .checks import positive_int, positive_number
from .kernels import KERNELS
from .online import OnlineCoherentSets
from .solvers import SOLVERS

__all__ = [
    "GLIDER_ID_BASE",
    "ROLE",
    "CheckpointWriter",
    "Fuser",
    "FusionService",
    "RejectCounter",
    "StatusLogger",
    "add_arguments",
    "glider_particle_id",
    "make_estimator",
    "run",
    "summarise_ms",
]

log = logging.getLogger(__name__)

ROLE = "fusion"
SOURCE_ROLES = ("observer", "glider")
UPDATE_HISTORY = 100_000  # update times kept for the percentiles
_STOP = object()
_LIVE_CHANGED = object()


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


class RejectCounter:
    """Counts refused messages by reason; logs a warning per reason at most every ``interval``
    seconds (with how many were suppressed since). Thread-safe."""

    def __init__(
        self,
        logger: logging.Logger = log,
        interval: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        what: str = "rejected",
    ):
        self._logger, self._interval, self._clock = logger, interval, clock
        self._what = what
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def __call__(self, reason: str, detail: str) -> None:
        now = self._clock()
        with self._lock:
            self._counts[reason] += 1
            last = self._last.get(reason)
            if last is not None and now - last < self._interval:
                self._suppressed[reason] += 1
                return
            self._last[reason] = now
            suppressed = self._suppressed.pop(reason, 0)
        more = f" ({suppressed} more since the last warning)" if suppressed else ""
        self._logger.warning("%s (%s): %s%s", self._what, reason, detail[:300], more)

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class Fuser:
    """The estimator side of the service, without zenoh: snapshots in, CoherentSets out.

    ``fuse`` and ``query`` share a lock, so a query never sees a half-updated estimator.
    A new reference (tracking was reset) starts a fresh clone of the estimator.
    """

    def __init__(self, estimator: OnlineCoherentSets):
        self.estimator = estimator
        self._lock = threading.Lock()
        self._latest: CoherentSets | None = None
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
                n_sets=est.n_sets,
                n_observed=snapshot.n_observed,
                stamp=stamp(),
                source_stamps=snapshot.source_stamps,
                positions=snapshot.positions,
            )
            self._latest = sets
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
            self.fused = checkpoint.fused

    def query(self, points: np.ndarray | None) -> SetsReply:
        """The latest sets, and the labels of ``points`` if given (and there are sets)."""
        with self._lock:
            if self._latest is None or points is None:
                return SetsReply(self._latest)
            return SetsReply(self._latest, self.estimator.predict(points))

    def update_summary(self) -> dict[str, float | int | None]:
        with self._lock:
            summary = summarise_ms(self.update_ms)
            if summary["count"]:
                summary["max"] = round(self.max_update_ms, 3)
            return summary


class CheckpointWriter:
    """Writes checkpoints to ``path`` from a thread of its own (estimator.checkpoint.save).

    ``offer`` never waits: a checkpoint offered while another is being written waits in a
    single slot, and a newer one replaces it (counted ``superseded``). A failed write is
    logged and counted, never raised: the service goes on, with the previous checkpoint
    left intact. ``close`` writes what is waiting, then stops. Temporary files left by a
    writer that was killed mid-write are removed at start.
    """

    def __init__(self, path: Path, every: int):
        self.path = Path(path)
        self.every = positive_int("--checkpoint-every", every)
        self.written = 0
        self.failed = 0
        self.superseded = 0
        self.last_t: float | None = None
        self.last_bytes = 0
        self.write_ms: deque[float] = deque(maxlen=UPDATE_HISTORY)
        self._cond = threading.Condition()
        self._pending: FusionCheckpoint | None = None
        self._stopping = False
        for stale in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            log.info("removing %s, left by a checkpoint write that did not finish", stale)
            stale.unlink(missing_ok=True)
        self._thread = threading.Thread(target=self._loop, name="fusion checkpoints", daemon=True)
        self._thread.start()

    def offer(self, checkpoint: FusionCheckpoint) -> None:
        with self._cond:
            if self._pending is not None:
                self.superseded += 1
            self._pending = checkpoint
            self._cond.notify()

    def close(self, final: FusionCheckpoint | None = None) -> None:
        """Write ``final`` (if given) or what is waiting, then stop the thread."""
        if final is not None:
            self.offer(final)
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout=60.0)
        if self._thread.is_alive():
            log.error("the checkpoint writer did not stop")

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stopping)
                checkpoint, self._pending = self._pending, None
                if checkpoint is None:
                    return
            self._write(checkpoint)

    def _write(self, checkpoint: FusionCheckpoint) -> None:
        started = time.perf_counter()
        try:
            size = save_checkpoint(self.path, checkpoint)
        except Exception as exc:  # a full disk must not stop the fusion
            self.failed += 1
            if self.failed <= 5 or self.failed % 100 == 0:
                log.error(
                    "cannot write checkpoint %s (%d failures): %s", self.path, self.failed, exc
                )
            return
        elapsed = (time.perf_counter() - started) * 1e3
        self.write_ms.append(elapsed)
        self.written += 1
        self.last_t, self.last_bytes = checkpoint.t, size
        log.log(
            logging.INFO if self.written == 1 else logging.DEBUG,
            "checkpoint written: %s at t=%g (%d snapshots fused, %d bytes, %.1f ms)",
            self.path,
            checkpoint.t,
            checkpoint.fused,
            size,
            elapsed,
        )

    def stats(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "every": self.every,
            "written": self.written,
            "failed": self.failed,
            "superseded": self.superseded,
            "last_t": self.last_t,
            "last_bytes": self.last_bytes,
            "write_ms": summarise_ms(self.write_ms),
        }


class FusionService:
    """The zenoh wrapper around a SnapshotAssembler and a Fuser (see the module docstring).

    ``start()`` declares everything on ``session`` and starts the threads; ``close()``
    undeclares, stops the threads (snapshots still queued are not fused: counted
    "unprocessed_at_exit"), writes a last checkpoint (with ``checkpoints``) and leaves the
    session open for the caller to close. ``resume_from`` (before ``start``) goes on from
    a checkpoint and makes ``start`` replay the sensors' history after it.
    """

    def __init__(
        self,
        session: Any,
        fuser: Fuser,
        assembler: SnapshotAssembler,
        *,
        process_id: str = "fusion",
        inbox_size: int = 10_000,
        backlog: int = 64,
        warn_interval: float = 5.0,
        checkpoints: CheckpointWriter | None = None,
        history_wait: float = 2.0,
        history_timeout: float = 10.0,
    ):
        self.session = session
        self.fuser = fuser
        self.assembler = assembler
        self.process_id = keys.validate_id(process_id, "fusion id")
        self.rejects = RejectCounter(log, warn_interval)
        self._skips = RejectCounter(log, warn_interval, what="skipped")  # backlog drops
        self._query_warnings = RejectCounter(log, warn_interval, what="refused a query")
        self._inbox: queue.Queue = queue.Queue(maxsize=inbox_size)
        self._work: queue.Queue = queue.Queue(maxsize=backlog)
        self._queries: queue.Queue = queue.Queue(maxsize=256)
        self._lock = threading.Lock()  # the assembler and the counters below
        self._live_lock = threading.Lock()
        self._live: set[str] = set()
        self._seen: set[str] = set()
        self._live_version = 0
        self._counts: Counter[str] = Counter()
        self._fused_generation: int | None = None
        self._started = time.monotonic()
        self._threads: list[threading.Thread] = []
        self._declared: list[Any] = []
        self._publisher: Any = None
        self._watcher: Any = None
        self._token: Any = None
        self.checkpoints = checkpoints
        self.history_wait = history_wait
        self.history_timeout = history_timeout
        self._since_checkpoint = 0
        self._last_fused: Snapshot | None = None
        self._resume_t: float | None = None
        self._replay: list[schemas.ObservationBatch | schemas.GliderFix] = []
        self._replayed: set[tuple[str, int]] = set()
        self._replay_last: Snapshot | None = None  # the last replayed snapshot released
        # Resuming: no snapshot is dropped for backlog until the estimator has caught up
        # with the history and the live messages that queued up meanwhile.
        self._catching_up = threading.Event()
        self._replay_done = threading.Event()
        self._resume: dict[str, Any] | None = None
        self._heard_cond = threading.Condition()
        self._heard: set[str] | None = None  # sources heard live, while catching up

    # ------------------------------------------------------------------ resuming

    def resume_from(self, checkpoint: FusionCheckpoint, estimator: OnlineCoherentSets) -> None:
        """Before ``start``: go on from ``checkpoint`` (whose estimator was built as
        ``estimator``); ``start`` then replays the sensors' history after its time."""
        if self._threads:
            raise RuntimeError("resume_from must come before start")
        self.fuser.restore(checkpoint, estimator)
        restore_assembler(self.assembler, checkpoint)
        self._fused_generation = self.assembler.generation
        self._resume_t = checkpoint.t
        self._catching_up.set()
        self._resume = {
            "from_t": checkpoint.t,
            "fused_before": checkpoint.fused,
            "replayed_messages": 0,
            "replayed_snapshots": 0,
            "history_errors": 0,
            "sources": [],
        }

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        from swarm.wire.presence import PresenceWatcher, declare_presence

        session = self.session
        self._publisher = session.declare_publisher(keys.FUSION_SETS_KEY, encoding=schemas.ENCODING)
        for target, name in (
            (self._assemble_loop, "assembler"),
            (self._estimate_loop, "estimator"),
            (self._query_loop, "queries"),
        ):
            thread = threading.Thread(target=target, name=f"fusion {name}", daemon=True)
            self._threads.append(thread)
        assembler_thread = self._threads[0]
        for thread in self._threads[1:]:
            thread.start()
        if self._resume_t is None:
            assembler_thread.start()
        else:
            with self._heard_cond:
                self._heard = set()
        self._declared.append(session.declare_queryable(keys.FUSION_QUERY_KEY, self._on_query))
        self._watcher = PresenceWatcher(session, on_join=self._on_join, on_leave=self._on_leave)
        self._declared.append(
            session.declare_subscriber(keys.ALL_OBSERVATIONS, self._on_observations)
        )
        self._declared.append(session.declare_subscriber(keys.ALL_GLIDER_FIXES, self._on_fix))
        self._token = declare_presence(session, ROLE, self.process_id)
        if self._resume_t is not None:
            try:
                self._replay = self._fetch_history(self._resume_t)
            finally:
                with self._heard_cond:
                    self._heard = None
                assembler_thread.start()

    def _fetch_history(self, after: float) -> list[schemas.ObservationBatch | schemas.GliderFix]:
        """Every message the live sources' histories hold after world time ``after``."""
        import zenoh

        from swarm.wire.presence import live_processes

        sources = {
            str(p) for p in live_processes(self.session, timeout=2.0) if p.role in SOURCE_ROLES
        }
        with self._heard_cond:
            heard = self._heard_cond.wait_for(
                lambda: self._heard is not None and sources <= self._heard, self.history_wait
            )
            missing = sorted(sources - (self._heard or set()))
        if not heard:
            log.info(
                "no live data within %g s from %s: asking for the history anyway",
                self.history_wait,
                ", ".join(missing),
            )
        messages: list[schemas.ObservationBatch | schemas.GliderFix] = []
        asked = (
            (
                keys.ALL_OBSERVER_HISTORY,
                keys.OBSERVER_HISTORY,
                keys.observations_key,
                decode_observations,
            ),
            (keys.ALL_GLIDER_HISTORY, keys.GLIDER_HISTORY, keys.glider_fix_key, decode_glider_fix),
        )
        answered: set[str] = set()
        for pattern, channel, live_key, decode in asked:
            replies = self.session.get(
                f"{pattern}?{AFTER_PARAMETER}={after!r}",
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.history_timeout,
            )
            for reply in replies:
                ok = reply.ok
                if ok is None:
                    text = bytes(reply.err.payload.to_bytes()).decode("utf-8", "replace")
                    assert self._resume is not None
                    self._resume["history_errors"] += 1
                    log.warning("history: %s", text[:300])
                    continue
                key = str(ok.key_expr)
                try:
                    message = decode(live_key(channel.parse(key)["id"]), ok.payload)
                except keys.KeyExprError as exc:
                    self.rejects("bad_key", f"history {key}: {exc}")
                    continue
                except Rejected as exc:
                    self.rejects(exc.reason, f"history {key}: {exc.detail}")
                    continue
                except Exception as exc:  # a gap in the checks: still a refusal
                    self.rejects("internal", f"history {key}: {type(exc).__name__}: {exc}")
                    continue
                answered.add(source_name(message))
                messages.append(message)
        assert self._resume is not None
        self._resume["sources"] = sorted(answered)
        if sources - answered:
            log.warning(
                "no history after t=%g from %s (history off, or nothing sent since): "
                "whatever they sent after it is lost",
                after,
                ", ".join(sorted(sources - answered)),
            )
        log.info(
            "history after t=%g: %d messages from %s",
            after,
            len(messages),
            ", ".join(sorted(answered)) or "no source",
        )
        return messages

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception as exc:  # already gone with the session
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        if self._watcher is not None:
            self._watcher.close()
        # In pipeline order, so that no thread feeds a queue that is being stopped. (Fewer
        # threads than queues if start() failed half-way.)
        queues = (self._inbox, self._work, self._queries)
        for thread, q in zip(self._threads, queues, strict=False):
            if q is self._work:
                with self._lock:
                    self._counts["unprocessed_at_exit"] = self._work.qsize()
            for item in _drain(q):
                if q is self._queries:
                    _refuse(item, b"fusion stopping")
            q.put(_STOP)
            if thread.ident is None:  # never started (start() failed half-way)
                continue
            thread.join(timeout=30.0)
            if thread.is_alive():
                log.error("%s did not stop", thread.name)
        self._threads.clear()
        if self.checkpoints is not None:
            final = None
            if self._since_checkpoint and self._last_fused is not None:
                try:
                    final = self.fuser.checkpoint(self._last_fused)
                except ValueError as exc:
                    log.error("no checkpoint at exit: %s", exc)
            self.checkpoints.close(final)
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception as exc:
                log.debug("token undeclare: %s", exc)
            self._token = None
        if self._publisher is not None:
            try:
                self._publisher.undeclare()
            except Exception as exc:
                log.debug("publisher undeclare: %s", exc)
            self._publisher = None

    # ------------------------------------------------------------------ zenoh callbacks

    def _on_observations(self, sample: Any) -> None:
        self._on_sample(sample, decode_observations)

    def _on_fix(self, sample: Any) -> None:
        self._on_sample(sample, decode_glider_fix)

    def _on_sample(self, sample: Any, decode: Callable[[object, object], object]) -> None:
        key = str(sample.key_expr)
        try:
            message = decode(key, sample.payload)
        except Rejected as exc:
            self.rejects(exc.reason, f"{key}: {exc.detail}")
            return
        except Exception as exc:  # a gap in the checks: still a refusal, never a crash
            self.rejects("internal", f"{key}: {type(exc).__name__}: {exc}")
            return
        if self._heard is not None:  # catching up: note who has been heard live
            with self._heard_cond:
                if self._heard is not None:
                    self._heard.add(source_name(message))
                    self._heard_cond.notify_all()
        try:
            self._inbox.put_nowait(message)
        except queue.Full:
            self.rejects("inbox_full", f"{key}: the assembler is {self._inbox.maxsize} behind")

    def _on_join(self, process: Any) -> None:
        self._live_changed(process, joined=True)

    def _on_leave(self, process: Any) -> None:
        self._live_changed(process, joined=False)

    def _live_changed(self, process: Any, joined: bool) -> None:
        if process.role not in SOURCE_ROLES:
            return
        source = f"{process.role}/{process.id}"
        with self._live_lock:
            (self._live.add if joined else self._live.discard)(source)
            self._seen.add(source)
            self._live_version += 1
        log.info("%s %s %s", process.role, process.id, "joined" if joined else "left")
        try:
            self._inbox.put_nowait(_LIVE_CHANGED)
        except queue.Full:
            pass  # the assembler thread reads the new live set before its next message

    def _on_query(self, query: Any) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            with self._lock:
                self._counts["queries_refused"] += 1
            _refuse(query, b"fusion busy: too many queries waiting")

    # ------------------------------------------------------------------ threads

    def _assemble_loop(self) -> None:
        replay, self._replay = self._replay, []
        try:
            self._replay_history(replay)
        except Exception:
            log.exception("replaying the history failed; going on with live data")
        self._replay_done.set()
        applied = -1
        while (item := self._inbox.get()) is not _STOP:
            released: list[Snapshot] = []
            with self._live_lock:
                version, live = self._live_version, frozenset(self._live)
            with self._lock:
                try:
                    if version != applied:
                        applied = version
                        released += self.assembler.set_live(live)
                    if item is _LIVE_CHANGED:
                        pass
                    elif self._replayed and (source_name(item), time_key(item.t)) in self._replayed:
                        self._counts["live_duplicates"] += 1  # replayed from the history
                    else:
                        released += self.assembler.add(item)
                except Rejected as exc:
                    self.rejects(exc.reason, exc.detail)
                except Exception:
                    log.exception("assembler failed on a message; going on")
                    self._counts["assembler_errors"] += 1
            for snapshot in released:
                self._submit(snapshot)

    def _replay_history(self, messages: list[schemas.ObservationBatch | schemas.GliderFix]) -> None:
        """Assemble the history by world time (see the module docstring), before live data."""
        if not messages:
            return
        by_time: dict[int, dict[str, schemas.ObservationBatch | schemas.GliderFix]] = {}
        newest: dict[str, int] = {}
        for message in messages:
            source, key = source_name(message), time_key(message.t)
            by_time.setdefault(key, {}).setdefault(source, message)
            newest[source] = max(newest.get(source, key), key)
        self._replayed = {(source, key) for key, got in by_time.items() for source in got}
        complete_until = min(newest.values())
        snapshots = 0
        last: Snapshot | None = None
        for key in sorted(by_time):
            released: list[Snapshot] = []
            with self._lock:
                for source in sorted(by_time[key]):
                    try:
                        released += self.assembler.add(by_time[key][source])
                    except Rejected as exc:
                        self.rejects(exc.reason, f"history: {exc.detail}")
                if key <= complete_until:
                    released += self.assembler.flush()
            if released:
                last = self._replay_last = released[-1]
            for snapshot in released:
                self._submit(snapshot, block=True)
            snapshots += len(released)
        assert self._resume is not None
        self._resume["replayed_messages"] = len(messages)
        self._resume["replayed_snapshots"] = snapshots
        log.info(
            "history replayed: %d messages into %d snapshots, up to t=%s",
            len(messages),
            snapshots,
            "-" if last is None else f"{last.t:g}",
        )

    def _submit(self, snapshot: Snapshot, block: bool = False) -> None:
        if snapshot.reference or block or self._catching_up.is_set():
            self._work.put(snapshot)  # never dropped; waits for the estimator thread
            return
        try:
            self._work.put_nowait(snapshot)
        except queue.Full:
            self._skips(
                "backlog", f"estimator {self._work.maxsize} behind: dropped t={snapshot.t:g}"
            )

    def _estimate_loop(self) -> None:
        while (snapshot := self._work.get()) is not _STOP:
            try:
                self._estimate(snapshot)
            except Exception:
                log.exception("estimator thread failed on t=%g; going on", snapshot.t)
                with self._lock:
                    self._counts["estimator_errors"] += 1

    def _estimate(self, snapshot: Snapshot) -> None:
        if not snapshot.reference and snapshot.generation != self._fused_generation:
            with self._lock:
                self._counts["stale"] += 1
            return
        try:
            sets = self.fuser.fuse(snapshot)
        except ValueError as exc:
            with self._lock:
                self._counts["estimator_errors"] += 1
                if snapshot.reference and self.assembler.generation == snapshot.generation:
                    self.assembler.reset_tracking()
            what = "reference" if snapshot.reference else "snapshot"
            log.error("estimator refused the %s at t=%g: %s", what, snapshot.t, exc)
            return
        if snapshot.reference:
            self._fused_generation = snapshot.generation
            log.info(
                "reference at t=%g: tracking %d particles (%d gliders) from %s",
                snapshot.t,
                snapshot.ids.size,
                int((snapshot.ids >= GLIDER_ID_BASE).sum()),
                ", ".join(snapshot.source_stamps),
            )
        else:
            assert sets is not None
            self._publisher.put(sets.to_bytes())
            with self._lock:
                self._counts["updates_published"] += 1
            log.debug(
                "published sets t=%g step=%d n_observed=%d", sets.t, sets.step, sets.n_observed
            )
        self._last_fused = snapshot
        if snapshot is self._replay_last:
            log.info("caught up: fused the history up to t=%g", snapshot.t)
        if self._catching_up.is_set() and self._work.empty() and self._inbox.empty():
            # (Not before the assembler thread has started: it replays, then reads the inbox.)
            if self._replay_done.is_set():
                self._catching_up.clear()
                log.info("caught up with live data at t=%g", snapshot.t)
        if self.checkpoints is not None:
            self._since_checkpoint += 1
            if snapshot.reference or self._since_checkpoint >= self.checkpoints.every:
                self._offer_checkpoint(snapshot)

    def _offer_checkpoint(self, snapshot: Snapshot) -> None:
        """Hand the state after ``snapshot`` to the writer (the estimator thread only)."""
        assert self.checkpoints is not None
        try:
            self.checkpoints.offer(self.fuser.checkpoint(snapshot))
        except ValueError as exc:
            log.error("cannot checkpoint at t=%g: %s", snapshot.t, exc)
            return
        self._since_checkpoint = 0

    def _query_loop(self) -> None:
        while (query := self._queries.get()) is not _STOP:
            try:
                with query:
                    self._answer(query)
            except Exception:
                log.exception("answering a query failed; going on")

    def _answer(self, query: Any) -> None:
        payload = query.payload
        data = b"" if payload is None else payload.to_bytes()
        try:
            request = SetsQuery.from_bytes(data) if data else SetsQuery()
            reply = self.fuser.query(request.points)
        except (SchemaError, ValueError) as exc:
            with self._lock:
                self._counts["queries_refused"] += 1
            self._query_warnings("bad query", str(exc))
            query.reply_err(str(exc)[:1000].encode())
            return
        query.reply(keys.FUSION_QUERY_KEY, reply.to_bytes(), encoding=schemas.ENCODING)
        with self._lock:
            self._counts["queries_answered"] += 1

    # ------------------------------------------------------------------ reporting

    def stats(self) -> dict[str, Any]:
        """The counters, as written to ``--stats``.

        ``received`` = ``accepted`` + the sum of ``rejected`` (by reason; "late" and
        "duplicate" included). Snapshots: ``snapshots_assembled`` were handed to the
        estimator (the reference included), ``snapshots_skipped`` were not (too few
        particles, a reference candidate that a live source missed, estimator backlog, from
        before a tracking reset); ``reference_fallbacks`` counts references taken although
        a live source was missing (``--reference-patience``); ``updates_published``
        CoherentSets went out (by this process; ``snapshots_fused`` counts those fused
        before a restart too). ``checkpoints`` (with ``--checkpoint``): writes, failures,
        the last world time saved; ``resumed`` (after resuming): the checkpoint's time, the
        messages and snapshots replayed from the sensors' history, history reply errors,
        live messages skipped because the history held them already.
        """
        with self._lock:
            a = dict(self.assembler.counts)
            counts = dict(self._counts)
            tracked = self.assembler.tracked_ids
            open_times = len(self.assembler.open_times)
        with self._live_lock:
            live, seen = sorted(self._live), sorted(self._seen)
        rejected = self.rejects.counts
        return {
            "id": self.process_id,
            "uptime_s": round(time.monotonic() - self._started, 3),
            "received": a["accepted"] + sum(rejected.values()),
            "accepted": a["accepted"],
            "rejected": rejected,
            "late_dropped": a["late"],
            "duplicates": a["duplicate"],
            "snapshots_released": a["released"],
            "snapshots_assembled": a["assembled"],
            "snapshots_skipped": {
                "too_few_observed": a["too_few_observed"],
                "reference_incomplete": a["reference_incomplete"],
                "backlog": self._skips.counts.get("backlog", 0),
                "stale": counts.get("stale", 0),
            },
            "snapshots_fused": self.fuser.fused,
            "reference_fallbacks": a["reference_fallback"],
            "updates_published": counts.get("updates_published", 0),
            "estimator_errors": counts.get("estimator_errors", 0),
            "tracked_particles": 0 if tracked is None else int(tracked.size),
            "untracked_particles": a["untracked"],
            "merged_particles": a["merged"],
            "queries": {
                "answered": counts.get("queries_answered", 0),
                "refused": counts.get("queries_refused", 0),
            },
            "sources": {"live": live, "seen": seen},
            "open_times": open_times,
            "unprocessed_at_exit": counts.get("unprocessed_at_exit", 0),
            "update_ms": self.fuser.update_summary(),
            "checkpoints": None if self.checkpoints is None else self.checkpoints.stats(),
            "resumed": None
            if self._resume is None
            else {**self._resume, "live_duplicates": counts.get("live_duplicates", 0)},
        }

    def status_line(self) -> str:
        s = self.stats()
        return (
            f"status: updates={s['updates_published']} snapshots={s['snapshots_assembled']} "
            f"accepted={s['accepted']} rejected={sum(s['rejected'].values())} "
            f"late={s['late_dropped']} tracked={s['tracked_particles']} "
            f"live={','.join(s['sources']['live']) or '-'} backlog={self._work.qsize()}"
        )


class StatusLogger:
    """Logs ``service.status_line()`` when called, unless it is the line logged last
    (nothing new: stay quiet)."""

    def __init__(self, service: Any, logger: logging.Logger = log):
        self._service, self._logger, self._last = service, logger, ""

    def __call__(self) -> None:
        line = self._service.status_line()
        if line != self._last:
            self._logger.info("%s", line)
            self._last = line


def _drain(q: queue.Queue) -> list[Any]:
    items = []
    while True:
        try:
            items.append(q.get_nowait())
        except queue.Empty:
            return items


def _refuse(query: Any, why: bytes) -> None:
    """Answer a query with an error and finalise it (a query never dropped hangs its caller)."""
    try:
        query.reply_err(why)
    except Exception as exc:
        log.debug("reply_err: %s", exc)
    finally:
        query.drop()


# --------------------------------------------------------------------------------------
# CLI


def make_estimator(args: argparse.Namespace) -> OnlineCoherentSets:
    """The estimator the flags ask for; ValueError naming the flag when one is wrong."""
    n_sets = positive_int("--n-sets", args.n_sets)
    positive_number("--sigma", args.sigma)
    positive_number("--eps", args.eps)
    n_features = positive_int("--n-features", args.n_features)
    if n_features < n_sets:
        raise ValueError(f"--n-features ({n_features}) must be at least --n-sets ({n_sets})")
    period = None
    if args.period_x is not None:
        period = (positive_number("--period-x", args.period_x), None)
    return OnlineCoherentSets(
        n_sets=n_sets,
        kernel=args.kernel,
        sigma=args.sigma,
        eps=args.eps,
        scale_eps=not args.no_scale_eps,
        centre=args.centre,
        period=period,
        solver=args.solver,
        n_features=n_features,
        random_state=args.seed,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("--id", default="fusion", help="presence id (default: fusion)")
    est = parser.add_argument_group("estimator")
    est.add_argument("--n-sets", type=int, default=3, help="coherent sets (default: 3)")
    est.add_argument("--kernel", choices=KERNELS, default="gaussian", help="(default: gaussian)")
    est.add_argument("--sigma", type=float, default=0.75, help="Gaussian bandwidth (0.75)")
    est.add_argument("--eps", type=float, default=1e-5, help="regulariser (default: 1e-5)")
    est.add_argument(
        "--no-scale-eps",
        action="store_true",
        help="regularise with eps, not n * eps (the d3s/deeptime convention)",
    )
    est.add_argument("--centre", action="store_true", help="centre the Gram matrices")
    est.add_argument("--solver", choices=SOLVERS, default="nystrom", help="(default: nystrom)")
    est.add_argument("--n-features", type=int, default=100, help="Nystrom landmarks (100)")
    est.add_argument(
        "--period-x", type=float, metavar="P", help="the domain wraps in x with period P"
    )
    est.add_argument("--seed", type=int, default=0, help="landmarks and k-means seed (0)")
    asm = parser.add_argument_group("assembly")
    asm.add_argument(
        "--window",
        type=int,
        default=5,
        help="a time is released once messages for more than this many later world times "
        "came (or every live source reported); default 5",
    )
    asm.add_argument(
        "--min-observed",
        type=int,
        default=10,
        help="skip snapshots with fewer tracked particles observed (default: 10)",
    )
    asm.add_argument(
        "--reference-patience",
        type=int,
        default=REFERENCE_PATIENCE,
        metavar="N",
        help="the reference (the tracked particles) must hold every live source; after N "
        "snapshots that miss one, take the best of them anyway (1: the first snapshot; "
        f"default: {REFERENCE_PATIENCE})",
    )
    ck = parser.add_argument_group("checkpoints")
    ck.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="save the learned state to FILE (atomically) and, when FILE exists at start, "
        "resume from it and replay the sensors' history after it",
    )
    ck.add_argument(
        "--checkpoint-every",
        type=int,
        default=10,
        metavar="N",
        help="snapshots fused between checkpoints (default 10; also one after the "
        "reference and one at exit)",
    )
    ck.add_argument(
        "--history-wait",
        type=float,
        default=2.0,
        metavar="S",
        help="on resuming, wait at most S s to hear every live sensor before asking for "
        "their history (default 2)",
    )
    parser.add_argument("--stats", type=Path, metavar="FILE.json", help="write counters at exit")
    parser.add_argument(
        "--status-every", type=float, default=5.0, help="seconds between status lines (5)"
    )
    add_zenoh_arguments(parser)


def _check_args(args: argparse.Namespace) -> None:
    if args.window < 0:
        raise ValueError(f"--window must be >= 0, got {args.window}")
    if args.reference_patience < 1:
        raise ValueError(f"--reference-patience must be >= 1, got {args.reference_patience}")
    if args.min_observed < max(1, args.n_sets):
        raise ValueError(
            f"--min-observed ({args.min_observed}) must be at least --n-sets ({args.n_sets}): "
            "the estimator needs as many particles as sets"
        )
    positive_number("--status-every", args.status_every)
    positive_int("--checkpoint-every", args.checkpoint_every)
    if not (math.isfinite(args.history_wait) and args.history_wait >= 0):
        raise ValueError(f"--history-wait must be a number >= 0, got {args.history_wait}")
    if args.checkpoint is not None:
        folder = args.checkpoint.resolve().parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise ValueError(f"--checkpoint: cannot write into {str(folder)!r}")
    if args.stats is not None:
        folder = args.stats.resolve().parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise ValueError(f"--stats: cannot write into {str(folder)!r}")


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """Write ``stats`` as JSON, atomically (a reader never sees half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stats, indent=2, sort_keys=True, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError, StopSignal, open_session, run_until_signal

    try:
        keys.validate_id(args.id, "--id")
        _check_args(args)
        estimator = make_estimator(args)
        assembler = SnapshotAssembler(
            args.window,
            min_observed=args.min_observed,
            reference_patience=args.reference_patience,
        )
        conf = zenoh_config(args)
    except (ValueError, ConfigError) as exc:  # KeyExprError is a ValueError
        log.error("%s", exc)
        return 1
    resume = None
    if args.checkpoint is not None and args.checkpoint.exists():
        try:
            checkpoint = load_checkpoint(args.checkpoint)
            check_compatible(checkpoint, estimator, args.checkpoint)
            resume = checkpoint, checkpoint.build_estimator(args.checkpoint)
        except CheckpointError as exc:
            log.error("%s; not resuming from it (move it away to start afresh)", exc)
            return 1
        log.info(
            "resuming from checkpoint %s: t=%g, %d snapshots fused, %d particles tracked",
            args.checkpoint,
            checkpoint.t,
            checkpoint.fused,
            checkpoint.tracked_ids.size,
        )
    fuser = Fuser(estimator)
    ok = True
    try:
        with StopSignal() as stop, open_session(conf) as session:
            writer = None
            if args.checkpoint is not None:
                writer = CheckpointWriter(args.checkpoint, args.checkpoint_every)
            service = FusionService(
                session,
                fuser,
                assembler,
                process_id=args.id,
                checkpoints=writer,
                history_wait=args.history_wait,
            )
            if resume is not None:
                service.resume_from(*resume)
            try:
                service.start()
                log.info(
                    "fusion ready (id %s, %d sets, window %d, min observed %d)",
                    args.id,
                    args.n_sets,
                    args.window,
                    args.min_observed,
                )
                run_until_signal(StatusLogger(service), period=args.status_every, stop=stop)
            finally:
                service.close()
                stats = service.stats()
                log.info("%s", service.status_line())
                if args.stats is not None:
                    try:
                        write_stats(args.stats, stats)
                    except OSError as exc:
                        log.error("cannot write --stats %s: %s", args.stats, exc)
                        ok = False
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    log.info("fusion stopped")
    return 0 if ok else 1
