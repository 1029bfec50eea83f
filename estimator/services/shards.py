"""A sharded fusion over zenoh: shards that own particles, a reducer that solves for them.

A shard (`swarm fusion --shard I/N`) is the fusion service (estimator.services.fusion,
public=False) whose fuser hands each snapshot to a ``ShardHost`` instead of an estimator:
it assembles every source's messages as the single fuser does, keeps the particles whose
id modulo N is I, and answers its reducer's calls (ShardCall -> ShardAnswer) on
``fleet/fusion/<id>/shard``. The reducer (`swarm fusion --reduce N`) polls every shard,
runs estimator.sharding's Reducer over ``RemoteShard`` proxies for each snapshot time all
of them hold, and publishes the same CoherentSets on ``fleet/fusion/sets`` as the single
fuser (without ``positions``). docs/sharding.md.

``ShardHost``, ``RemoteShard`` and ``ReducerLoop`` are zenoh-free (a call is a function
from ShardCall to ShardAnswer); ``serve_shard_queries`` and ``zenoh_caller`` are the
zenoh edges.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from estimator.assembly import Snapshot
from estimator.checkpoint import FusionCheckpoint
from estimator.clustering import Assignment
from estimator.fuser import Fuser
from estimator.online import OnlineCoherentSets, plain_params
from estimator.sharding import (
    Candidates,
    Landmarks,
    Moments,
    Reducer,
    ReferenceSums,
    Rows,
    Shard,
    SnapshotSums,
    landmark_order,
)
from swarm.wire import keys, schemas
from swarm.wire.jsonio import write_json
from swarm.wire.queries import QueryWorker
from swarm.wire.rejects import RejectCounter
from swarm.wire.schemas import CoherentSets, SchemaError, ShardAnswer, ShardCall

log = logging.getLogger(__name__)

KEEP = 256  # snapshots a shard holds for its reducer at most (older ones are dropped)
CALL_TIMEOUT = 10.0  # s a reducer waits for one shard's answer
CATCH_UP_AFTER = 5.0  # s a time may be on some shards only before the others catch up
SKIP_AFTER = 60.0  # s without their progress before it is skipped by all
MAX_RETRACKS = 3  # times the shards are asked to track again from one reference time
NO_REFERENCE = -schemas.MAX_TIME  # the reference time a reducer's calls carry before it has one


def shard_key(shard_id: str) -> str:
    """Where shard ``shard_id`` answers its reducer: fleet/fusion/<id>/shard."""
    return f"{keys.ROOT}/fusion/{keys.validate_id(shard_id, 'shard id')}/shard"


def shard_id(base: str, shard: int, n_shards: int) -> str:
    """The presence id of shard I of N of the fusion ``base``: <base>-shard-I-of-N."""
    return f"{base}-shard-{shard}-of-{n_shards}"


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N; ValueError naming the flag otherwise."""
    head, sep, tail = text.partition("/")
    try:
        shard, n_shards = int(head), int(tail)
    except ValueError:
        shard = n_shards = -1
    if not sep or n_shards < 1 or not 0 <= shard < n_shards:
        raise ValueError(f"--shard must be I/N with 0 <= I < N, got {text!r}")
    return shard, n_shards


def ids_digest(ids: np.ndarray) -> str:
    """A short hash of a reference's particle ids: shards agree on a reference only if
    their digests (and times and counts) are equal."""
    data = np.ascontiguousarray(ids, dtype="<i8").tobytes()
    return hashlib.blake2b(data, digest_size=8).hexdigest()


def params_text(params: OnlineCoherentSets) -> str:
    """The estimator's parameters as JSON: a shard's and its reducer's must be equal."""
    return json.dumps(plain_params(params.get_params()), sort_keys=True)


class ShardError(RuntimeError):
    """A shard's answer that the reducer cannot use (it did not answer, or not as asked)."""


# ---------------------------------------------------------------------- shard side


class ShardHost:
    """The shard's side, without zenoh: holds the snapshots the fusion service assembled
    (its own particles' rows are taken when the reducer asks for a time) and answers the
    reducer's calls with an estimator.sharding.Shard."""

    def __init__(self, params: OnlineCoherentSets, shard: int, n_shards: int, *, keep: int = KEEP):
        if not isinstance(params.random_state, int):
            raise ValueError("a shard needs an int random_state (its reducer draws alike)")
        self.params, self.seed = params, params.random_state
        self.shard, self.n_shards, self.keep = shard, n_shards, keep
        self.params_json = params_text(params)
        self._lock = threading.Lock()
        self._reference: Snapshot | None = None
        self._held: OrderedDict[float, Snapshot] = OrderedDict()
        self._index = np.zeros(0, dtype=np.int64)
        self._worker: Shard | None = None
        self._current: float | None = None
        self.dropped = 0  # snapshots pushed out of ``keep``
        self.answered = 0
        self.offered = 0  # snapshots handed over by the service: the reducer sees progress
        self.needs_restore = False  # restarted from a saved reference: the reducer rebuilds
        self.on_reference: Callable[[Snapshot], None] | None = None
        self.on_commit: Callable[[float, int], None] | None = None  # (t, next index)
        # The service's FusionService.retrack_from(t, failed) and catch_up().
        self.on_retrack: Callable[[float, Callable[[str], None]], None] | None = None
        self.on_catch_up: Callable[[], None] | None = None
        self._retracking: float | None = None  # asked to track again from this time
        self._retrack_failed = ""  # why the last retrack failed
        self._digest = ""
        self._current_index = 0
        self._committed: float | None = None  # the last time labelled, and the labels before
        self._prior_labels: np.ndarray | None = None

    def restore_from(self, reference: Snapshot) -> None:
        """Start again from a saved reference (a restarted shard): the reducer's "restore"
        call gives back what was derived from it and the last labels."""
        with self._lock:
            self._set_reference(reference)
            self.needs_restore = True

    def _set_reference(self, snapshot: Snapshot) -> None:
        self._reference, self._held = snapshot, OrderedDict()
        self._digest = ids_digest(snapshot.ids)
        self._index = np.flatnonzero(snapshot.ids % self.n_shards == self.shard)
        self._worker, self._current = None, None

    def offer(self, snapshot: Snapshot) -> None:
        """A snapshot the service assembled (a reference starts a new tracking)."""
        with self._lock:
            self.offered += 1
            if snapshot.reference:
                if self._retracking is not None and snapshot.t != self._retracking:
                    log.warning("took t=%g as the reference, not t=%g as asked", snapshot.t,
                                self._retracking)  # fmt: skip
                self._retracking, self._retrack_failed = None, ""
                self._set_reference(snapshot)
                self.needs_restore = False
                if self.on_reference is not None:
                    self.on_reference(snapshot)
                return
            self._held[snapshot.t] = snapshot
            while len(self._held) > self.keep:
                self._held.popitem(last=False)
                self.dropped += 1

    def _retrack(self, t: float) -> None:
        if self.on_retrack is None:
            raise ValueError("this shard cannot track again")
        self._retracking, self._retrack_failed = t, ""
        self.on_retrack(t, self._retrack_refused)

    def _retrack_refused(self, why: str) -> None:
        with self._lock:
            self._retrack_failed = f"cannot track again from t={self._retracking}: {why}"
            self._retracking = None

    def _status_detail(self) -> str:
        if self.needs_restore:
            return "needs restore"
        if self._retracking is not None:
            return f"retracking from t={self._retracking:g}"
        return self._retrack_failed

    def answer(self, call: ShardCall) -> ShardAnswer:
        with self._lock:
            try:
                answer = self._answer(call)
            except ValueError as exc:
                answer = self._reply(call, "refused", detail=str(exc)[:1000])
            self.answered += 1
            return answer

    def _reply(self, call: ShardCall, status: str = "ok", **fields: Any) -> ShardAnswer:
        return ShardAnswer(op=call.op, status=status, shard=self.shard, t=call.t, **fields)

    def _answer(self, call: ShardCall) -> ShardAnswer:
        reference = self._reference
        if reference is None:
            return self._reply(call, "not_ready", detail="no reference yet")
        if call.op == "retrack":
            self._retrack(call.t)
            log.info("asked to track again from t=%g (the reference agreed on)", call.t)
            return self._reply(call)
        if call.op == "catch_up":
            if self.on_catch_up is None:
                raise ValueError("this shard cannot catch up")
            self.on_catch_up()
            log.info("asked to catch up: t=%g is on the other shards", call.t)
            return self._reply(call)
        if call.op == "status":
            times = np.array([t for t in self._held if t > call.t][: schemas.MAX_SHARD_TIMES])
            return self._reply(
                call,
                reference_t=reference.t,
                n=int(reference.ids.size),
                times=times,
                # Once the reducer works on this reference it has checked them: not resent.
                params="" if call.reference_t == reference.t else self.params_json,
                detail=self._status_detail(),
                count=self.offered,
                digest=self._digest,
            )
        if call.reference_t != reference.t:
            raise ValueError(f"this shard's reference is t={reference.t:g}")
        if call.op == "restore":
            return self._restore(call, reference)
        if self.needs_restore:
            raise ValueError("this shard was restarted and waits for the reducer's restore")
        if call.op == "candidates":
            return self._candidates(call, reference)
        worker = self._worker
        if worker is None or self._current != call.t:
            raise ValueError(f"t={call.t:g} is not the snapshot this shard is at")
        if call.op == "commit":
            self._committed, self._prior_labels = call.t, worker.labels
        answer = self._reply(call, **_serve(worker, call, self._index, reference.ids))
        if call.op == "commit" and self.on_commit is not None:
            self.on_commit(call.t, self._current_index)
        return answer

    def _new_worker(self, reference: Snapshot) -> Shard:
        n = reference.ids.size
        kernel, _ = self.params._check_params(n, reference.positions.shape[1])
        worker = Shard(
            self._index,
            kernel,
            landmark_order(self.seed, n),
            n_features=min(int(self.params.n_features), n),
            precision=self.params.precision,
        )
        worker.observe(reference.positions[self._index])
        return worker

    def _restore(self, call: ShardCall, reference: Snapshot) -> ShardAnswer:
        assert call.landmarks is not None and call.projection is not None
        assert call.mean is not None
        worker = self._new_worker(reference)
        worker.reference_sums(Landmarks(call.landmarks, call.projection))
        worker.centre(call.mean)
        if call.labels is not None:
            if call.labels.shape != (self._index.size,):
                raise ValueError(f"{call.labels.size} labels for {self._index.size} particles")
            worker.labels = call.labels.astype(np.intp)
        self._worker, self._current, self.needs_restore = worker, None, False
        log.info("restored from the reducer at t=%g (%d particles)", call.t, self._index.size)
        return self._reply(call, count=int(self._index.size))

    def _candidates(self, call: ShardCall, reference: Snapshot) -> ShardAnswer:
        if call.t == reference.t:
            self._worker = self._new_worker(reference)
            snapshot = reference
        else:
            if call.t not in self._held:
                later = any(t > call.t for t in self._held)
                gone = later or (self._current is not None and call.t < self._current)
                return self._reply(call, "missing" if gone else "not_ready")
            snapshot = self._held[call.t]
            # Kept until the reducer asks for a later time: an update that failed half-way
            # (a shard lost) is asked again for the same time.
            for t in [t for t in self._held if t < call.t]:
                del self._held[t]
            if self._worker is None:
                raise ValueError("this shard has not started from its reference")
            if self._committed == call.t:  # that retry: the labels from before it
                self._worker.labels = self._prior_labels
            self._worker.observe(snapshot.positions[self._index])
        self._current, self._current_index = call.t, snapshot.index + 1
        found = self._worker.candidates()
        return self._reply(
            call, ranks=found.ranks, positions=found.positions, count=found.n_observed
        )


def _serve(worker: Shard, call: ShardCall, index: np.ndarray, ids: np.ndarray) -> dict:
    """Run ``call`` on the shard: the answer's fields."""
    op = call.op
    if op in ("reference_sums", "snapshot_sums"):
        assert call.landmarks is not None and call.projection is not None
        landmarks = Landmarks(call.landmarks, call.projection)
        if op == "reference_sums":
            sums = worker.reference_sums(landmarks)
            return {
                "count": sums.count, "total": sums.total, "gram": sums.gram,
                "index": index, "ids": ids[index],
            }  # fmt: skip
        snap = worker.snapshot_sums(landmarks)
        return {
            "count": snap.count, "cross": snap.cross, "gram": snap.gram,
            "sum_x": snap.sum_x, "sum_y": snap.sum_y,
        }  # fmt: skip
    if op == "centre":
        assert call.mean is not None
        worker.centre(call.mean)
        return {}
    if op == "moments":
        assert call.coefficients is not None
        m = worker.moments(call.coefficients)
        return {
            "count": m.count, "sum_squares": m.sum_squares, "peak": m.peak,
            "peak_index": m.peak_index,
        }  # fmt: skip
    if op == "scale":
        assert call.scale is not None
        worker.scale(call.scale)
        return {}
    if op == "rows":
        assert call.index is not None
        rows = worker.rows(call.index)
        return {"where": rows.where, "values": rows.values}
    if op in ("assign", "previous_sums"):
        if op == "assign":
            assert call.centers is not None
            a = worker.assign(call.centers, call.against)
        else:
            a = worker.previous_sums(call.n_sets)
        return {"sums": a.sums, "counts": a.counts, "inertia": a.inertia, "changed": a.changed}
    if op == "overlap":
        assert call.centers is not None
        return {"overlap": worker.overlap(call.centers, call.n_sets)}
    assert op == "commit" and call.centers is not None and call.mapping is not None
    return {"labels": worker.commit(call.centers, call.mapping)}


class ShardFuser(Fuser):
    """The fusion service's fuser in a shard: every snapshot goes to the ShardHost, no
    sets come back (the reducer publishes them)."""

    def __init__(self, estimator: OnlineCoherentSets, host: ShardHost):
        super().__init__(estimator)
        self.host = host

    def fuse(self, snapshot: Snapshot, stamp: Callable[[], float] = time.time) -> None:
        self.host.offer(snapshot)
        self.fused += 1
        return None

    def restore(self, checkpoint: FusionCheckpoint, estimator: OnlineCoherentSets) -> None:
        """Resuming: the host holds the saved reference already (``ShardProgress``)."""
        self.fused = checkpoint.fused


class ShardProgress:
    """A shard's saved state, so that a restarted shard resumes: its reference (written
    once per tracking, ``path``) and the last world time its reducer fused (``path`` with
    ".progress.json", after every update). The service then replays the sensors' history
    after that time and the reducer restores the rest (``ReducerLoop``)."""

    def __init__(self, path: Path):
        self.path = path
        self.progress = path.with_name(path.name + ".progress.json")
        self._reference_t: float | None = None

    def save_reference(self, snapshot: Snapshot) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("wb") as f:
            np.savez(f, t=snapshot.t, ids=snapshot.ids, positions=snapshot.positions,
                     generation=snapshot.generation)  # fmt: skip
        tmp.replace(self.path)
        self._reference_t = snapshot.t
        self.save_progress(snapshot.t, 1)

    def save_progress(self, t: float, index: int) -> None:
        write_json(self.progress, {"reference_t": self._reference_t, "t": t, "index": index})

    def load(self) -> tuple[Snapshot, FusionCheckpoint] | None:
        """The saved reference and the checkpoint to resume the service from, or None when
        nothing was saved; ValueError when what was saved does not fit together."""
        if not self.path.exists() or not self.progress.exists():
            return None
        try:
            with np.load(self.path) as saved:
                t, ids = float(saved["t"]), saved["ids"].astype(np.int64)
                positions, generation = saved["positions"], int(saved["generation"])
            progress = json.loads(self.progress.read_text())
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"shard state {self.path}: {exc}") from None
        if progress.get("reference_t") != t or positions.shape != (ids.size, 2):
            raise ValueError(f"shard state {self.path}: the progress is not of this reference")
        self._reference_t = t
        reference = Snapshot(t, ids, positions, int(ids.size), {}, True, 0, generation, "saved")
        checkpoint = FusionCheckpoint(
            estimator={}, t=float(progress["t"]), tracked_ids=ids, index=int(progress["index"]),
            fused=0, latest=None, written=time.time(),
        )  # fmt: skip
        return reference, checkpoint


def serve_shard_queries(session: Any, key: str, host: ShardHost, rejects: RejectCounter) -> Any:
    """The shard's queryable on ``key``: each ShardCall answered by ``host``."""

    def answer(query: Any) -> None:
        payload = query.payload
        try:
            call = ShardCall.from_bytes(b"" if payload is None else payload.to_bytes())
        except SchemaError as exc:
            rejects("bad shard call", str(exc))
            query.reply_err(str(exc)[:1000].encode())
            return
        query.reply(key, host.answer(call).to_bytes(), encoding=schemas.ENCODING)

    return QueryWorker(session, key, answer, max_waiting=64, name="shard calls")


# ---------------------------------------------------------------------- reducer side


Caller = Callable[[ShardCall], ShardAnswer]


def zenoh_caller(
    session: Any, key: str, counter: dict[str, int], timeout: float = CALL_TIMEOUT
) -> Caller:
    """A call over zenoh to the shard at ``key``; ``counter`` adds the bytes both ways and
    the answers refused."""

    def call(request: ShardCall) -> ShardAnswer:
        data = request.to_bytes()
        # Updates' calls apart from the polls (which cost as long as the shards are idle).
        prefix = "poll_" if request.op == "status" else ""
        counter[prefix + "bytes_sent"] += len(data)
        for reply in session.get(key, payload=data, timeout=timeout):
            if reply.ok is None:
                text = bytes(reply.err.payload.to_bytes()).decode("utf-8", "replace")
                raise ShardError(f"{key}: {text[:300]}")
            raw = reply.ok.payload.to_bytes()
            counter[prefix + "bytes_received"] += len(raw)
            try:
                return ShardAnswer.from_bytes(raw)
            except SchemaError as exc:
                counter["answers_refused"] += 1
                raise ShardError(f"{key}: {exc}") from None
        raise ShardError(f"{key}: no answer within {timeout:g} s")

    return call


def _shape(name: str, arr: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if arr is None or arr.shape != shape:
        got = None if arr is None else arr.shape
        raise ShardError(f"{name} has shape {got}, expected {shape}")
    return arr


class RemoteShard:
    """A shard as the Reducer sees it (estimator.sharding.ShardLike), through a Caller;
    every answer's sizes are checked against what was asked (ShardError otherwise)."""

    def __init__(self, number: int, call: Caller, n_sets: int, n_dims: int = 2):
        self.number, self._call, self.n_sets, self.n_dims = number, call, n_sets, n_dims
        self.t = 0.0
        self.reference_t = NO_REFERENCE
        self.n = 0
        self.size = 0  # particles this shard owns
        self.index = np.zeros(0, dtype=np.int64)
        self.ids = np.zeros(0, dtype=np.int64)
        self._k = 0

    def ask(self, op: str, **arrays: Any) -> ShardAnswer:
        call = ShardCall(
            op=op, t=self.t, reference_t=self.reference_t, n_sets=self.n_sets, **arrays
        )
        answer = self._call(call)
        if answer.op != op or answer.t != call.t or answer.shard != self.number:
            raise ShardError(f"shard {self.number} answered another call ({answer.op})")
        if answer.status != "ok" and op != "status":
            raise ShardError(f"shard {self.number} {op}: {answer.status} {answer.detail}")
        return answer

    def status(self) -> ShardAnswer:
        return self.ask("status")

    def candidates(self) -> Candidates:
        a = self.ask("candidates")
        ranks = _shape("ranks", a.ranks, (a.ranks.size if a.ranks is not None else 0,))
        positions = _shape("positions", a.positions, (ranks.size, self.n_dims))
        if ranks.size and (ranks.min() < 0 or ranks.max() >= max(self.n, 1)):
            raise ShardError(f"shard {self.number}: landmark ranks outside [0, {self.n})")
        return Candidates(ranks, positions, a.count)

    def reference_sums(self, landmarks: Landmarks) -> ReferenceSums:
        a = self.ask(
            "reference_sums", landmarks=landmarks.positions, projection=landmarks.projection
        )
        r = landmarks.projection.shape[1]
        self.index = _shape("index", a.index, (a.count,))
        self.ids = _shape("ids", a.ids, (a.count,))
        if a.count and (self.index.min() < 0 or self.index.max() >= self.n):
            raise ShardError(f"shard {self.number}: particle rows outside [0, {self.n})")
        self.size = a.count
        return ReferenceSums(
            a.count, _shape("total", a.total, (r,)), _shape("gram", a.gram, (r, r))
        )

    def centre(self, mean: np.ndarray) -> None:
        self.ask("centre", mean=mean)

    def snapshot_sums(self, landmarks: Landmarks) -> SnapshotSums:
        a = self.ask(
            "snapshot_sums", landmarks=landmarks.positions, projection=landmarks.projection
        )
        r_y = landmarks.projection.shape[1]
        sum_x = _shape("sum_x", a.sum_x, (a.sum_x.size if a.sum_x is not None else 0,))
        r = sum_x.size
        return SnapshotSums(
            a.count,
            _shape("cross", a.cross, (r, r_y)),
            _shape("gram", a.gram, (r_y, r_y)),
            sum_x,
            _shape("sum_y", a.sum_y, (r_y,)),
        )

    def moments(self, coefficients: np.ndarray) -> Moments:
        a = self.ask("moments", coefficients=coefficients)
        k = self._k = coefficients.shape[1]
        return Moments(
            a.count,
            _shape("sum_squares", a.sum_squares, (k,)),
            _shape("peak", a.peak, (k,)),
            _shape("peak_index", a.peak_index, (k,)),
        )

    def scale(self, scale: np.ndarray) -> None:
        self.ask("scale", scale=scale)

    def rows(self, index: np.ndarray) -> Rows:
        a = self.ask("rows", index=index)
        where = _shape("where", a.where, (a.where.size if a.where is not None else 0,))
        if where.size and (where.min() < 0 or where.max() >= index.size):
            raise ShardError(f"shard {self.number}: rows outside the request")
        return Rows(where, _shape("values", a.values, (where.size, self._k)))

    def _assignment(self, a: ShardAnswer) -> Assignment:
        sums = _shape("sums", a.sums, (self.n_sets, self._k))
        return Assignment(sums, _shape("counts", a.counts, (self.n_sets,)), a.inertia, a.changed)

    def assign(self, centers: np.ndarray, against: np.ndarray | None) -> Assignment:
        return self._assignment(self.ask("assign", centers=centers, against=against))

    def previous_sums(self, n_sets: int) -> Assignment:
        return self._assignment(self.ask("previous_sums"))

    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray:
        a = self.ask("overlap", centers=centers)
        return _shape("overlap", a.overlap, (self.n_sets, self.n_sets))

    def commit(self, found: np.ndarray, mapping: np.ndarray) -> np.ndarray:
        a = self.ask("commit", centers=found, mapping=mapping)
        labels = _shape("labels", a.labels, (self.size,))
        if labels.size and labels.max() >= self.n_sets:
            raise ShardError(f"shard {self.number}: labels outside [0, {self.n_sets})")
        return labels.astype(np.int64)


class ReducerLoop:
    """The reducer's side, without zenoh: ``poll`` asks every shard what it holds and fuses
    the next snapshot time all of them hold (the sets to publish), or returns None."""

    def __init__(
        self,
        params: OnlineCoherentSets,
        shards: Sequence[RemoteShard],
        *,
        clock: Callable[[], float] = time.time,
        parallel: bool = True,
        catch_up_after: float = CATCH_UP_AFTER,
        skip_after: float = SKIP_AFTER,
        monotonic: Callable[[], float] = time.monotonic,
    ):
        if not 0 < catch_up_after <= skip_after:
            raise ValueError(
                f"catch_up_after must be > 0 and <= skip_after, got {catch_up_after:g} and "
                f"{skip_after:g}"
            )
        self.catch_up_after, self.skip_after, self.monotonic = catch_up_after, skip_after, monotonic
        self.params = params
        self.params_json = params_text(params)
        self.parallel = parallel  # False: one shard after the other (to time each call)
        self.shards = list(shards)
        self.clock = clock
        self.reducer: Reducer | None = None
        self.reference_t: float | None = None
        self.last_t = -np.inf
        self.counts = {
            "updates": 0, "references": 0, "skipped": 0, "shard_errors": 0, "calls": 0,
            "restores": 0, "polls": 0, "retracks": 0, "retracks_failed": 0, "catch_ups": 0,
            "skipped_stalled": 0,
        }  # fmt: skip
        # Every shard asked at once: a round costs the slowest shard's time, not the sum.
        self._pool = ThreadPoolExecutor(max_workers=max(len(self.shards), 1))
        self.waiting = ""  # why the last poll fused nothing
        self.update_ms: list[float] = []
        self._labels: dict[int, np.ndarray] = {}  # each shard's last labels, to restore it
        # Agreeing on the reference: what each shard was asked to track again from, how
        # often each time was asked, and the times some shard's history could not give.
        self._asked: dict[int, float] = {}
        self._asks: dict[float, int] = {}
        self._unreachable: set[float] = set()
        # A time some shards hold and others lack: since when, and the lacking shards'
        # progress then (a stall is measured from their last snapshot, not the others').
        self._stall: tuple[float, tuple[int, ...], float, bool] | None = None

    def fan_out(
        self, ask: Callable[[Any], Any], shards: Sequence[Any], counted: str = "calls"
    ) -> list[Any]:
        """``ask`` of every shard at once, the answers in shard order."""
        self.counts[counted] += len(shards)
        if not self.parallel:
            return [ask(shard) for shard in shards]
        return list(self._pool.map(ask, shards))

    def close(self) -> None:
        self._pool.shutdown(wait=True)

    def poll(self) -> CoherentSets | None:
        for shard in self.shards:
            shard.t = 0.0 if not np.isfinite(self.last_t) else self.last_t
        try:
            statuses: list[ShardAnswer] = self.fan_out(RemoteShard.status, self.shards, "polls")
        except ShardError as exc:  # a shard not up (yet, or any more): waited for
            self.waiting = f"a shard does not answer ({exc})"
            return None
        not_ready = [s.shard for s in statuses if s.status != "ok"]
        if not_ready:
            self.waiting = f"shards {not_ready} have no reference yet"
            return None
        bad = [s.shard for s in statuses if s.params and s.params != self.params_json]
        if bad:
            raise ShardError(f"shards {bad} run other estimator parameters than the reducer")
        references = {(s.reference_t, s.n, s.digest) for s in statuses}
        if len(references) > 1:
            self._agree(statuses)
            return None
        ((reference_t, n, _),) = references
        assert reference_t is not None
        restarted = [s.shard for s in statuses if s.detail == "needs restore"]
        if reference_t != self.reference_t:
            if any(not s.params for s in statuses):  # (a shard that has not said yet)
                self.waiting = "waiting for every shard's parameters"
                return None
            if restarted:
                self.waiting = f"shards {restarted} restarted from a reference I do not hold"
                return None
            self._start(reference_t, n)
            return None
        if restarted:
            self._restore([self.shards[i] for i in restarted])
            return None
        held = [set(s.times.tolist()) if s.times is not None else set() for s in statuses]
        if not any(held):
            self._stall = None
            self.waiting = "waiting for every shard's next snapshot"
            return None
        t = min(min(times) for times in held if times)
        lacking = [i for i, times in enumerate(held) if t not in times]
        if not lacking:
            self._stall = None
            return self._update(t)
        if all(held[i] for i in lacking):
            # Every shard that lacks it holds a later time: it never assembled this one.
            self._skip(t, f"shards {lacking} assembled later times without it")
            return None
        self._stalled(t, lacking, statuses)
        return None

    def _skip(self, t: float, why: str) -> None:
        self.counts["skipped"] += 1
        log.warning("snapshot t=%g skipped by every shard: %s", t, why)
        self.last_t, self._stall = t, None

    def _stalled(self, t: float, lacking: list[int], statuses: Sequence[ShardAnswer]) -> None:
        """``t`` is on some shards and the ``lacking`` ones hold nothing later: they are
        waited for while they make progress (a restarted shard replaying its history); after
        ``catch_up_after`` s without, asked to catch up (fetch the sensors' history); after
        ``skip_after`` s without, ``t`` is skipped by all (counted, and logged with why)."""
        now = self.monotonic()
        progress = tuple(statuses[i].count for i in lacking)
        stall = self._stall
        if stall is None or stall[0] != t or stall[1] != progress:
            self._stall = (t, progress, now, False)
            self.waiting = f"t={t:g} is not on shards {lacking} yet"
            return
        idle, asked = now - stall[2], stall[3]
        if idle >= self.skip_after:
            self.counts["skipped_stalled"] += 1
            self._skip(t, f"shards {lacking} did not assemble it in {idle:.1f} s "
                          f"(asked to catch up {'once' if asked else 'never'})")  # fmt: skip
            return
        if idle >= self.catch_up_after and not asked:
            for i in lacking:
                self.shards[i].t = t
            self.fan_out(lambda shard: shard.ask("catch_up"), [self.shards[i] for i in lacking])
            self.counts["catch_ups"] += len(lacking)
            self._stall = (t, progress, stall[2], True)
            log.warning("t=%g is on every shard but %s after %.1f s: asked them to catch up",
                        t, lacking, idle)  # fmt: skip
        self.waiting = f"t={t:g} is not on shards {lacking} ({idle:.1f} s without progress)"

    def _start(self, reference_t: float, n: int) -> None:
        reducer = Reducer(self.params, n, 2, fan_out=self.fan_out)
        for shard in self.shards:
            shard.t, shard.reference_t, shard.n = reference_t, reference_t, n
        reducer.start(self.shards)
        self._asked.clear()
        if sum(shard.size for shard in self.shards) != n:
            raise ShardError("the shards' particles do not add up to the reference's")
        self.reducer, self.reference_t, self.last_t = reducer, reference_t, reference_t
        self.counts["references"] += 1
        log.info("reference at t=%g: %d particles over %d shards", reference_t, n, len(self.shards))

    def _agree(self, statuses: Sequence[ShardAnswer]) -> None:
        """Shards that took different references (one missed the world's first batch): the
        reference agreed on is the earliest any of them took (the single fuser's, when it
        got that batch), and every shard holding another is asked to assemble the sensors'
        history again from that time. If some shard's history no longer reaches back to it,
        the latest reference is agreed on instead. A time is asked at most MAX_RETRACKS
        times; then the shards are left waiting (logged, counted)."""
        busy = [s.shard for s in statuses if s.detail.startswith("retracking")]
        for s in statuses:  # a retrack done: that shard may be asked again if need be
            if s.shard not in busy and self._asked.get(s.shard) == s.reference_t:
                del self._asked[s.shard]
        for s in statuses:
            if s.detail.startswith("cannot track again") and s.shard in self._asked:
                self._unreachable.add(self._asked.pop(s.shard))
                self.counts["retracks_failed"] += 1
        times = sorted({s.reference_t for s in statuses if s.reference_t is not None})
        reachable = [t for t in times if t not in self._unreachable]
        self.waiting = "shards disagree on the reference: " + ", ".join(
            f"{s.shard}: t={s.reference_t:g} n={s.n}" for s in statuses
        )
        if busy or not reachable:
            return
        target = reachable[0] if times[0] not in self._unreachable else reachable[-1]
        there = {(s.n, s.digest) for s in statuses if s.reference_t == target}
        if len(there) == 1:  # the shards at that time agree: the others come over to it
            asked = [s.shard for s in statuses if s.reference_t != target]
        else:  # they do not (one took it incomplete): all assemble it from the history
            asked = [s.shard for s in statuses]
        asked = [i for i in asked if self._asked.get(i) != target]
        if not asked:
            return
        if self._asks.get(target, 0) >= MAX_RETRACKS:
            log.error("%s; t=%g asked %d times already: waiting", self.waiting, target,
                      MAX_RETRACKS)  # fmt: skip
            self._unreachable.add(target)
            return
        self._asks[target] = self._asks.get(target, 0) + 1
        for i in asked:
            self.shards[i].t = target
            self._asked[i] = target
        self.fan_out(lambda shard: shard.ask("retrack"), [self.shards[i] for i in asked])
        self.counts["retracks"] += len(asked)
        log.warning("%s; shards %s asked to track again from t=%g", self.waiting, asked, target)

    def _restore(self, shards: Sequence[RemoteShard]) -> None:
        assert self.reducer is not None and self.reducer.reference is not None
        landmarks, mean = self.reducer.reference
        for shard in shards:
            shard.t = self.last_t
            labels = self._labels.get(shard.number)
            shard.ask("restore", landmarks=landmarks.positions, projection=landmarks.projection,
                      mean=mean, labels=labels)  # fmt: skip
            self.counts["restores"] += 1
            log.info("shard %d restored at t=%g", shard.number, self.last_t)

    def _update(self, t: float) -> CoherentSets:
        assert self.reducer is not None
        started = time.perf_counter()
        for shard in self.shards:
            shard.t = t
        update = self.reducer.update(self.shards)
        n = self.reducer.n
        ids = np.empty(n, dtype=np.int64)
        labels = np.empty(n, dtype=np.int64)
        for shard, part in zip(self.shards, update.labels, strict=True):
            ids[shard.index], labels[shard.index] = shard.ids, part
            self._labels[shard.number] = part
        self.last_t = t
        self.counts["updates"] += 1
        self.update_ms.append((time.perf_counter() - started) * 1e3)
        return CoherentSets(
            t=t,
            step=self.reducer.n_snapshots + 1,
            ids=ids,
            labels=labels,
            eigenvalues=update.eigenvalues,
            n_sets=int(self.params.n_sets),
            n_observed=update.n_observed,
            stamp=self.clock(),
        )
