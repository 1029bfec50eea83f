"""The fusion service over zenoh: sensors' messages in, CoherentSets out.

The zenoh shell around two zenoh-free parts: the SnapshotAssembler (estimator.assembly)
and the Fuser (estimator.fuser). Zenoh callbacks only decode, check and enqueue; an
"assembler" thread releases snapshots, an "estimator" thread fuses and publishes them, and
a query worker answers ``fleet/fusion/query``. docs/fusion.md explains the threads, the
presence rules, the published fields, checkpoints and why a resumed run equals an
uninterrupted one.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from estimator.assembly import (
    GLIDER_ID_BASE,
    Rejected,
    Snapshot,
    SnapshotAssembler,
    decode_source,
    time_key,
)
from estimator.checkpoint import FusionCheckpoint, WorldCheck, restore_assembler
from estimator.fuser import Fuser
from estimator.online import OnlineCoherentSets
from estimator.services.checkpoints import CheckpointWriter
from estimator.services.limits import (
    MAX_LIVE_SOURCES,
    QUERIERS,
    QUERY_NICE,
    QUERY_POINT_BYTES,
    message_budgets,
    waited_for,
)
from estimator.services.limits import query_budgets as query_budgets_
from estimator.services.resume import SequenceGaps, Sourced, fetch_history, replay_plan
from estimator.stages import StageClock
from swarm.wire import keys, roles, schemas
from swarm.wire.budgets import SourceBudgets
from swarm.wire.deferred import Deferred
from swarm.wire.guard import GuardedSubscriber
from swarm.wire.mailbox import drain
from swarm.wire.presence import PresenceWatcher, declare_presence, live_processes
from swarm.wire.queries import QueryWorker
from swarm.wire.rejects import LogThrottle, RejectCounter
from swarm.wire.schemas import SchemaError, SetsQuery
from swarm.wire.session import undeclare, watch_routers

log = logging.getLogger(__name__)

ROLE = "fusion"
_STOP = object()
_LIVE_CHANGED = object()
_CATCH_UP = object()


@dataclass(frozen=True)
class _Retrack:
    """Asked of the assembler thread: track again from world time ``t`` (``retrack_from``)."""

    t: float
    failed: Callable[[str], None] | None


LEAVE_GRACE = 0.5  # s; a quarter of the 2 s a lost robot must be noticed in
GAP_RETRIES = 4  # a gap's history asked again this many times while live sources are silent
GAP_RETRY_S = 0.25  # s between those asks (a session reopens within milliseconds)


class FusionService:
    """The zenoh wrapper around a SnapshotAssembler and a Fuser.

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
        budgets: SourceBudgets | None = None,
        query_budgets: SourceBudgets | None = None,
        stop: threading.Event | None = None,
        public: bool = True,
    ):
        self.session = session
        # False for a shard of a sharded fusion (estimator.services.shards): it neither
        # publishes sets nor answers the sets query; its reducer does.
        self.public = public
        self.fuser = fuser
        self.assembler = assembler
        self.process_id = keys.validate_id(process_id, "fusion id")
        self.rejects = RejectCounter(log, "rejected message", interval=warn_interval)
        self.assembler.reject = self.rejects  # held messages it gives up (time admission)
        self._skips = RejectCounter(log, "skipped snapshot", interval=warn_interval)
        self._query_warnings = RejectCounter(log, "refused query", interval=warn_interval)
        self._sources = {r.name: r.source for r in roles.sources()}
        # Per-sender budgets, checked before a sample is decoded (docs/fusion.md).
        self.budgets = budgets if budgets is not None else message_budgets()
        self.query_budgets = query_budgets if query_budgets is not None else query_budgets_()
        self._inbox: queue.Queue[Any] = queue.Queue(maxsize=inbox_size)
        self._work: queue.Queue[Any] = queue.Queue(maxsize=backlog)
        self._lock = threading.Lock()  # the assembler and the counters below
        self._live_lock = threading.Lock()
        self._live: dict[str, None] = {}  # in the order they joined
        self._leaving: dict[str, tuple[object, float]] = {}  # leaves waiting out LEAVE_GRACE
        self._deferred = Deferred("fusion leaves")  # one thread for them all
        self._recent_sets = RecentPayloads(REPUBLISH_SETS)
        self._router_watch: Any = None
        self._seen: set[str] = set()
        self._reported: set[str] = set()  # sources that sent data (the assembler thread's)
        self._presence_ignored = 0  # tokens beyond MAX_LIVE_SOURCES
        self._presence_lines = LogThrottle(warn_interval, burst=10)
        self._live_version = 0
        self._counts: Counter[str] = Counter()
        self.stages = StageClock()  # where each update's latency goes (estimator.stages)
        self._fused_generation: int | None = None
        self._started = time.monotonic()
        self._threads: list[threading.Thread] = []
        self._declared: list[Any] = []
        self._guards: dict[str, GuardedSubscriber] = {}
        self._queries: QueryWorker | None = None
        self._publisher: Any = None
        self._watcher: PresenceWatcher | None = None
        self._token: Any = None
        self.checkpoints = checkpoints
        self.history_wait = history_wait
        self.history_timeout = history_timeout
        self._since_checkpoint = 0
        self._last_fused: Snapshot | None = None
        self._resume_t: float | None = None
        self._replay: list[Sourced] = []
        self._replayed: set[tuple[str, int]] = set()
        self._gaps = SequenceGaps()  # a source's seq skipped some: fetch them (_fill_gap)
        self._replay_last: Snapshot | None = None  # the last replayed snapshot released
        # Resuming: no snapshot is dropped for backlog until the estimator has caught up
        # with the history and the live messages that queued up meanwhile.
        self._catching_up = threading.Event()
        self._replay_done = threading.Event()
        self._resume: dict[str, Any] | None = None
        self._heard_cond = threading.Condition()
        self._heard: set[str] | None = None  # sources heard live, while catching up
        # Resuming: whether the live world goes on from the checkpoint; if it does not,
        # the problem is kept here and ``stop`` is set (the command exits 1).
        self._world_check: WorldCheck | None = None
        self.checkpoint_problem: str | None = None
        self._stop = stop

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
        self._world_check = WorldCheck(checkpoint)
        self._catching_up.set()
        self._resume = {
            "from_t": checkpoint.t,
            "fused_before": checkpoint.fused,
            "replayed_messages": 0,
            "replayed_snapshots": 0,
            "history_errors": 0,
            "sources": [],
        }

    def retrack_from(self, t: float, failed: Callable[[str], None] | None = None) -> None:
        """Track again from world time ``t``: in the assembler thread, the assembler starts
        afresh and the sensors' history from ``t`` on is assembled again, the snapshot at
        ``t`` the new reference (a shard of a sharded fusion whose reference is not the one
        its peers hold; docs/sharding.md). ``failed(why)`` when the history lacks ``t``."""
        self._inbox.put(_Retrack(t, failed))

    def catch_up(self) -> None:
        """Fetch the sensors' history after the fused time now and assemble what is
        missing, in the assembler thread: a sharded fusion's reducer asks it of a shard
        that lacks a world time its peers hold (a lost last batch, which no later message
        reveals as a gap)."""
        self._inbox.put(_CATCH_UP)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        session = self.session
        if self.public:
            self._publisher = session.declare_publisher(
                keys.FUSION_SETS_KEY, encoding=schemas.ENCODING
            )
            try:
                self._router_watch = watch_routers(session, self._router_changed, quiet=True)
            except Exception as exc:  # no transport events: nothing is published again
                log.debug("no transport events: %s", exc)
        assembler = threading.Thread(target=self._assemble_loop, name="fusion assembler")
        estimator = threading.Thread(target=self._estimate_loop, name="fusion estimator")
        self._threads = [assembler, estimator]
        for thread in self._threads:
            thread.daemon = True
        estimator.start()
        if self._resume_t is None:
            assembler.start()
        else:
            with self._heard_cond:
                self._heard = set()
        if self.public:
            self._queries = QueryWorker(
                session, keys.FUSION_QUERY_KEY, self._answer, max_waiting=256,
                busy=b"fusion busy: too many queries waiting", name="fusion queries",
                admit=self._admit_query, nice=QUERY_NICE,
            )  # fmt: skip
        self._watcher = PresenceWatcher(session, on_join=self._on_join, on_leave=self._on_leave)
        for name, source in self._sources.items():
            assert source is not None
            callback = self._sample_callback(name, source)
            # Within budget only: a flooding key is shut out at the router (swarm.wire.guard).
            self._guards[name] = GuardedSubscriber(
                session, source.channel.wildcard(), callback, self.budgets, self.rejects
            )
            self._declared.append(self._guards[name])
        self._token = declare_presence(session, ROLE, self.process_id)
        if self._resume_t is not None:
            try:
                self._replay = self._fetch_history(self._resume_t)
            finally:
                with self._heard_cond:
                    self._heard = None
                assembler.start()

    def _fetch_history(self, after: float) -> list[Sourced]:
        """Every message the live sources' histories hold after world time ``after``, once
        every live source has been heard live (or ``history_wait`` passed)."""
        live = {
            str(p) for p in live_processes(self.session, timeout=2.0) if p.role in self._sources
        }
        with self._heard_cond:
            heard = self._heard_cond.wait_for(
                lambda: self._heard is not None and live <= self._heard, self.history_wait
            )
            missing = sorted(live - (self._heard or set()))
        if not heard:
            log.info(
                "no live data within %g s from %s: asking for the history anyway",
                self.history_wait,
                ", ".join(missing),
            )
        answer = fetch_history(self.session, after, self.rejects, timeout=self.history_timeout)
        assert self._resume is not None
        self._resume["history_errors"] += answer.errors
        self._resume["sources"] = sorted(answer.answered)
        if live - answer.answered:
            log.warning(
                "no history after t=%g from %s (history off, or nothing sent since): "
                "whatever they sent after it is lost",
                after,
                ", ".join(sorted(live - answer.answered)),
            )
        log.info(
            "history after t=%g: %d messages from %s",
            after,
            len(answer.messages),
            ", ".join(sorted(answer.answered)) or "no source",
        )
        return answer.messages

    def close(self) -> None:
        undeclare(*reversed(self._declared))
        self._declared.clear()
        self._deferred.close()
        undeclare(self._router_watch)
        self._router_watch = None
        if self._watcher is not None:
            self._watcher.close()
        # In pipeline order, so that no thread feeds a queue that is being stopped.
        for thread, q in zip(self._threads, (self._inbox, self._work), strict=True):
            if q is self._work:
                with self._lock:
                    self._counts["unprocessed_at_exit"] = self._work.qsize()
            drain(q)
            q.put(_STOP)
            if thread.ident is None:  # never started (start() failed half-way)
                continue
            thread.join(timeout=30.0)
            if thread.is_alive():
                log.error("%s did not stop", thread.name)
        self._threads.clear()
        if self._queries is not None:
            self._queries.close(b"fusion stopping")
        if self.checkpoints is not None:
            final = None
            mismatched = self.checkpoint_problem is not None  # keep the file as it was
            if self._since_checkpoint and self._last_fused is not None and not mismatched:
                try:
                    final = self.fuser.checkpoint(self._last_fused)
                except ValueError as exc:
                    log.error("no checkpoint at exit: %s", exc)
            self.checkpoints.close(final)
        undeclare(self._token, self._publisher)
        self._token = self._publisher = None

    # ------------------------------------------------------------------ zenoh callbacks

    def _sample_callback(self, role: str, source: roles.Source):
        def on_sample(sample: Any) -> None:
            arrived = time.time()
            key = str(sample.key_expr)
            try:
                message = decode_source(source, key, sample.payload)
                sender = f"{role}/{getattr(message, source.sender)}"
            except Rejected as exc:
                self.rejects(exc.reason, f"{key}: {exc.detail}")
                return
            except Exception as exc:  # a gap in the checks: still a refusal, never a crash
                self.rejects("internal", f"{key}: {type(exc).__name__}: {exc}")
                return
            check = self._world_check
            if check is not None and not check.decided:
                self._check_world(check, message)
            if self._heard is not None:  # catching up: note who has been heard live
                with self._heard_cond:
                    if self._heard is not None:
                        self._heard.add(sender)
                        self._heard_cond.notify_all()
            try:  # before the put: the assembler may release its time at once
                self.stages.arrived(time_key(message.t), message.stamp, arrived, time.time())
            except Rejected:
                pass  # a time beyond MAX_TIME: the assembler refuses it
            try:
                self._inbox.put_nowait((sender, message))
            except queue.Full:
                self.rejects("inbox_full", f"{key}: the assembler is {self._inbox.maxsize} behind")

        return on_sample

    def _router_changed(self, zid: str, connected: bool) -> None:
        """Back on a router after losing it (a hang, a SIGSTOP, a restarted router): what
        was published just before may have died in the closed link, so the last few sets
        go out again (receivers take a world time once; later ones come after)."""
        if not connected or self._publisher is None:
            return
        payloads = self._recent_sets.items()
        for payload in payloads:
            self._publisher.put(payload)
        with self._lock:
            self._counts["republished"] += len(payloads)
        if payloads:
            log.info("back on router %s: published the last %d sets again", zid, len(payloads))

    def _check_world(self, check: WorldCheck, message: Any) -> None:
        problem = check.see(message.t, getattr(message, "ids", None))
        if problem is not None:
            self.checkpoint_problem = problem
            log.error("the checkpoint does not fit the running world: %s", problem)
            if self._stop is not None:
                self._stop.set()

    def _on_join(self, process: Any) -> None:
        with self._live_lock:
            leaving = self._leaving.pop(f"{process.role}/{process.id}", None)
        if leaving is not None:
            log.info(
                "%s %s joined again %.2f s after it left (a reconnection, not counted as a leave)",
                process.role,
                process.id,
                time.monotonic() - leaving[1],
            )
            return
        self._live_changed(process, joined=True)

    def _on_leave(self, process: Any) -> None:
        # A leave counts only if no join follows within LEAVE_GRACE: when the fusion's own
        # link to the router drops (a hang, a reconnect), every token seems to leave and
        # join again within milliseconds, and acting on that would release the open times
        # before the messages still on their way (docs/fusion.md, "Gaps").
        source = f"{process.role}/{process.id}"
        pending = (object(), time.monotonic())
        with self._live_lock:
            live = process.role in self._sources and source in self._live
            if live:  # a bounded set (MAX_LIVE_SOURCES): so are the timers
                self._leaving[source] = pending
        if not live:
            self._live_changed(process, joined=False)
            return

        def apply() -> None:
            with self._live_lock:
                if self._leaving.get(source) is not pending:
                    return  # joined again meanwhile
                del self._leaving[source]
            self._live_changed(process, joined=False)

        self._deferred.call_later(LEAVE_GRACE, apply)

    def _live_changed(self, process: Any, joined: bool) -> None:
        if process.role not in self._sources:
            return
        source = f"{process.role}/{process.id}"
        with self._live_lock:  # anyone may declare tokens: a bounded set is followed
            if joined and source not in self._live and len(self._live) >= MAX_LIVE_SOURCES:
                self._presence_ignored += 1
                return
        guard = self._guards.get(process.role)
        if guard is not None:  # a live sensor is subscribed to even mid-flood
            channel = self._sources[process.role]
            assert channel is not None
            key = channel.channel.key(id=process.id)
            if joined:
                guard.allow(key)
            else:
                guard.forget(key)
        with self._live_lock:
            if joined:
                self._live.setdefault(source)
            else:
                self._live.pop(source, None)
            if len(self._seen) < MAX_LIVE_SOURCES:
                self._seen.add(source)
            self._live_version += 1
        change = "joined" if joined else "left"
        left_out = self._presence_lines.allow(change)
        if left_out is not None:
            more = f" ({left_out} more {change} since, not logged)" if left_out else ""
            log.info("%s %s %s%s", process.role, process.id, change, more)
        try:
            self._inbox.put_nowait(_LIVE_CHANGED)
        except queue.Full:
            pass  # the assembler thread reads the new live set before its next message

    # ------------------------------------------------------------------ threads

    def _assemble_loop(self) -> None:
        replay, self._replay = self._replay, []
        try:
            snapshots = self._replay_history(replay)
            if self._resume is not None:
                self._resume["replayed_messages"] = len(replay)
                self._resume["replayed_snapshots"] = snapshots
        except Exception:
            log.exception("replaying the history failed; going on with live data")
        self._replay_done.set()
        applied = -1
        while (item := self._inbox.get()) is not _STOP:
            if item is _CATCH_UP:
                log.info("catching up, as asked: fetching the history after the fused time")
                with self._lock:
                    self._counts["catch_ups"] += 1
                self._fill_gap("the fused stream")
                applied = -1  # its replay may have added sources to wait for
                continue
            if isinstance(item, _Retrack):
                self._retrack(item)
                applied = -1  # the live sources, forgotten by the restart, applied again
                continue
            if item is not _LIVE_CHANGED and self._gaps.missed(item[0], item[1].seq):
                self._fill_gap(item[0])
                applied = -1  # as after a catch-up
            released: list[Snapshot] = []
            with self._live_lock:
                version, live = self._live_version, tuple(self._live)
            with self._lock:
                try:
                    if item is not _LIVE_CHANGED and item[0] not in self._reported:
                        self._reported.add(item[0])  # waited for from now on
                        applied = -1
                    if version != applied:
                        applied = version
                        tracking = self.assembler.tracked_ids is not None
                        released += self.assembler.set_live(
                            waited_for(live, self._reported, tracking)
                        )
                    if item is not _LIVE_CHANGED:
                        source, message = item
                        if (source, time_key(message.t)) in self._replayed:
                            self._counts["live_duplicates"] += 1  # replayed from the history
                        else:
                            released += self.assembler.add(message, source)
                except Rejected as exc:
                    self.rejects(exc.reason, exc.detail)
                except Exception:
                    log.exception("assembler failed on a message; going on")
                    self._counts["assembler_errors"] += 1
            now = time.time()
            for snapshot in released:
                self.stages.released(time_key(snapshot.t), now, snapshot.released_by)
                self._submit(snapshot)

    def _replay_history(self, messages: list[Sourced], what: str = "history replayed") -> int:
        """Assemble the history by world time (docs/fusion.md), before any live data that
        came after it; the number of snapshots it released."""
        plan = replay_plan(messages)
        if not plan:
            return 0
        with self._lock:
            fused = self.assembler.released_t
        self._replayed = {
            (source, key)
            for source, key in self._replayed
            if fused is None or key > time_key(fused)
        } | {(source, step.key) for step in plan for source, _ in step.messages}
        # A replayed source has sent data: the next live times wait for it, as the run
        # that heard it live would (else a resumed fusion released its first live time
        # with whichever message came first, and dropped the others as late).
        self._reported.update(source for step in plan for source, _ in step.messages)
        snapshots = 0
        last: Snapshot | None = None
        for step in plan:
            released: list[Snapshot] = []
            with self._lock:
                for source, message in step.messages:
                    try:
                        released += self.assembler.add(message, source)
                    except Rejected as exc:
                        self.rejects(exc.reason, f"history: {exc.detail}")
                if step.complete:
                    released += self.assembler.flush(through=step.messages[0][1].t)
            if released:
                last = self._replay_last = released[-1]
            for snapshot in released:
                self._submit(snapshot, block=True)
            snapshots += len(released)
        log.info(
            "%s: %d messages into %d snapshots, up to t=%s",
            what,
            len(messages),
            snapshots,
            "-" if last is None else f"{last.t:g}",
        )
        return snapshots

    def _fill_gap(self, source: str) -> None:
        """A message of ``source`` was missed (its seq skipped some): before going on, fetch
        every source's history after the fused time and replay what the assembler lacks."""
        with self._lock:
            after = self.assembler.released_t
        if after is None:
            return  # nothing fused yet: nothing to fill in
        log.info("gap in %s: fetching the history after t=%g", source, after)
        try:
            answer = fetch_history(self.session, after, self.rejects, timeout=self.history_timeout)
            for _ in range(GAP_RETRIES):
                # A fusion that was stopped finds its session closed by the router and opened
                # again as it wakes: a fetch in between hears no one. Ask again, briefly.
                with self._live_lock:
                    silent = [name for name in self._live if name not in answer.answered]
                if not silent:
                    break
                log.info("gap fill: no history from %s yet; asking again", ", ".join(silent))
                time.sleep(GAP_RETRY_S)
                again = fetch_history(
                    self.session, after, self.rejects, timeout=min(self.history_timeout, 2.0)
                )
                answer.messages += [(name, m) for name, m in again.messages if name in silent]
                answer.answered |= again.answered & set(silent)
            with self._lock:
                missing = [(s, m) for s, m in answer.messages if not self.assembler.knows(s, m.t)]
                self._counts["gap_fills"] += 1
                self._counts["gap_messages"] += len(missing)
            if missing:  # as after a restart: nothing dropped for backlog until caught up
                self._catching_up.set()
            self._replay_history(missing, "gap filled")
        except Exception:
            log.exception("filling the gap in %s failed; going on with live data", source)

    def _retrack(self, item: _Retrack) -> None:
        """``retrack_from``, in the assembler thread (so no live message comes between)."""
        key = time_key(item.t)
        try:
            answer = fetch_history(
                self.session, item.t - schemas.TIME_QUANTUM, self.rejects,
                timeout=self.history_timeout,
            )  # fmt: skip
            messages = [(s, m) for s, m in answer.messages if time_key(m.t) >= key]
            why = None
            if not any(time_key(m.t) == key for _, m in messages):
                why = f"the sensors' history holds nothing at t={item.t:g}"
        except Exception as exc:  # a closed session, a failed query: reported, not raised
            why = f"{type(exc).__name__}: {exc}"
        if why is not None:
            log.warning("cannot track again from t=%g: %s", item.t, why)
            with self._lock:
                self._counts["retrack_failures"] += 1
            if item.failed is not None:
                item.failed(why)
            return
        with self._lock:
            self.assembler.restart()
            self._replayed = set()
            self._counts["retracks"] += 1
        self._catching_up.set()  # nothing dropped for backlog until caught up
        log.info("tracking again from t=%g: %d messages of the history", item.t, len(messages))
        self._replay_history(messages, "history assembled again")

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
        started = time.time()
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
        elif sets is not None:  # a shard's fuser hands its snapshots on, publishing none
            done = time.time()
            payload = sets.to_bytes()
            self._publisher.put(payload)
            self._recent_sets.add(payload)
            self.stages.finished(time_key(snapshot.t), started, done, time.time())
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

    def _admit_query(self, query: Any) -> bytes | None:
        """In the zenoh callback: the query budget, on the points its size can hold (8-byte
        coordinates), before anything is copied or decoded."""
        payload = query.payload
        points = 0 if payload is None else len(payload) // QUERY_POINT_BYTES
        over = self.query_budgets.admit(QUERIERS, points)
        if over is None:
            return None
        self._query_warnings(over, f"a query of up to {points} points")
        return b"fusion busy: query budget spent, ask again later"

    def _answer(self, query: Any) -> None:
        payload = query.payload
        data = b"" if payload is None else payload.to_bytes()
        try:
            request = SetsQuery.from_bytes(data) if data else SetsQuery()
            reply = self.fuser.query(request.points, request.probabilities)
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
        """The counters, as written to ``--out`` (docs/fusion.md lists them).

        ``received`` = ``accepted`` + the sum of ``rejected`` (by reason; "late" and
        "duplicate" included) + ``held_aside`` (far-future messages not judged yet).
        """
        with self._lock:
            a = dict(self.assembler.counts)
            counts = dict(self._counts)
            tracked = self.assembler.tracked_ids
            open_times = len(self.assembler.open_times)
            held = self.assembler.held_aside
        with self._live_lock:
            live, seen = sorted(self._live), sorted(self._seen)
            ignored = self._presence_ignored
        rejected = self.rejects.counts
        busy = 0 if self._queries is None else self._queries.refused + self._queries.over_budget
        return {
            "id": self.process_id,
            "uptime_s": round(time.monotonic() - self._started, 3),
            "received": a["accepted"] + sum(rejected.values()) + held,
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
                "refused": counts.get("queries_refused", 0) + busy,
            },
            "sources": {"live": live, "seen": seen},
            "presence_ignored": ignored,
            "open_times": open_times,
            "held_aside": held,
            "gaps": {
                "noticed": self._gaps.gaps,
                "fetched": counts.get("gap_fills", 0),
                "messages": counts.get("gap_messages", 0),
            },
            "unprocessed_at_exit": counts.get("unprocessed_at_exit", 0),
            "retracks": {  # asked by a sharded fusion's reducer (docs/sharding.md)
                "done": counts.get("retracks", 0),
                "failed": counts.get("retrack_failures", 0),
                "catch_ups": counts.get("catch_ups", 0),
            },
            "republished_after_reconnect": counts.get("republished", 0),
            "update_ms": self.fuser.update_summary(),
            "stages_ms": self.stages.summary(),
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
            f"live={_names(s['sources']['live'])} backlog={self._work.qsize()}"
        )


REPUBLISH_SETS = 5  # sets sent again after a lost router: 0.5 s at 10 Hz, ~2 MB at 20,000


class RecentPayloads:
    """The last ``size`` payloads, oldest first. Thread-safe."""

    def __init__(self, size: int):
        self._items: deque[bytes] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, payload: bytes) -> None:
        with self._lock:
            self._items.append(payload)

    def items(self) -> list[bytes]:
        with self._lock:
            return list(self._items)


STATUS_NAMES = 8  # live sources named in a status line; more are counted


def _names(names: list[str]) -> str:
    """``a,b,c``, or the first STATUS_NAMES and how many more (a presence flood is 1,000)."""
    if not names:
        return "-"
    shown = ",".join(names[:STATUS_NAMES])
    more = len(names) - STATUS_NAMES
    return f"{shown} (+{more} more)" if more > 0 else shown
