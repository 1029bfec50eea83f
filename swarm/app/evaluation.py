"""The monitor of ``swarm up``: what the swarm published, and how good the fusion was.

:class:`Monitor`, a zenoh client inside the launcher, hears the world's truth, every
sensor role's messages (swarm.wire.roles), the fusion's sets and the boats' missions; its
callbacks only stamp and queue, and one worker decodes into a :class:`Recorder` (bad
messages are counted by reason, never raised). :func:`fusion_summary` then computes the
fusion's latency and its ARI against offline-truth sets, from plain decoded messages,
testable without zenoh. docs/launcher.md defines both figures.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarm.wire import keys, roles, schemas
from swarm.wire.session import undeclare

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)


def _t_key(t: float) -> float:
    """Times are copied from the truth into every message; rounding only guards the map."""
    return round(float(t), 9)


@dataclass(frozen=True)
class TruthStep:
    t: float
    step: int
    ids: np.ndarray
    positions: np.ndarray


class Recorder:
    """Thread-safe record of what the monitor heard (decoded messages, no zenoh)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._truth: dict[int, TruthStep] = {}
        self._seen_ids: dict[float, list[np.ndarray]] = defaultdict(list)
        self._seen_gliders: dict[float, set[str]] = defaultdict(set)
        self._latencies_ms: list[float] = []
        self._sets_transit_ms: list[float] = []  # received - the sets' own stamp
        self._sets: schemas.CoherentSets | None = None
        self._sets_count = 0
        self._sets_monotonic: float | None = None
        self._missions: dict[str, schemas.MissionStatus] = {}

    # ----------------------------------------------------------------- recording

    def add_truth(self, truth: schemas.WorldTruth) -> None:
        with self._lock:
            self._truth.setdefault(
                truth.step, TruthStep(truth.t, truth.step, truth.ids, truth.positions)
            )

    def add_recording(self, instants: Iterable[tuple[float, np.ndarray, np.ndarray]]) -> None:
        """A replayed recording is the run's truth: ``(t, ids, positions)`` per instant,
        numbered as steps in time order."""
        with self._lock:
            for step, (t, ids, positions) in enumerate(instants):
                self._truth.setdefault(step, TruthStep(float(t), step, ids, positions))

    def add_observation(self, batch: schemas.ObservationBatch) -> None:
        with self._lock:
            self._seen_ids[_t_key(batch.t)].append(batch.ids)

    def add_glider_fix(self, fix: schemas.GliderFix) -> None:
        with self._lock:
            self._seen_gliders[_t_key(fix.t)].add(fix.glider)

    def add_sets(self, sets: schemas.CoherentSets, received: float) -> None:
        """``received``: time.time() when the message arrived."""
        latencies = [(received - stamp) * 1000.0 for stamp in sets.source_stamps.values()]
        with self._lock:
            self._latencies_ms.extend(latencies)
            self._sets_transit_ms.append((received - sets.stamp) * 1000.0)
            self._sets = sets
            self._sets_count += 1
            self._sets_monotonic = time.monotonic()

    def add(self, message: Any) -> None:
        """Record a truth, a sensor's message or a mission status (by its type)."""
        if isinstance(message, schemas.WorldTruth):
            self.add_truth(message)
        elif isinstance(message, schemas.ObservationBatch):
            self.add_observation(message)
        elif isinstance(message, schemas.GliderFix):
            self.add_glider_fix(message)
        elif isinstance(message, schemas.MissionStatus):
            self.add_mission_status(message)
        else:
            raise TypeError(f"nothing to record of a {type(message).__name__}")

    def add_mission_status(self, status: schemas.MissionStatus) -> None:
        """Keep each boat's latest status (by its stamp; a final one is never replaced by
        a non-final one that was overtaken in transit)."""
        with self._lock:
            old = self._missions.get(status.boat)
            if old is None or (status.stamp >= old.stamp and not (old.final and not status.final)):
                self._missions[status.boat] = status

    # ----------------------------------------------------------------- reading

    def missions(self) -> dict[str, schemas.MissionStatus]:
        """Each boat's latest mission status, by boat id."""
        with self._lock:
            return dict(sorted(self._missions.items()))

    @property
    def sets_count(self) -> int:
        with self._lock:
            return self._sets_count

    @property
    def last_sets(self) -> schemas.CoherentSets | None:
        with self._lock:
            return self._sets

    @property
    def last_sets_monotonic(self) -> float | None:
        """time.monotonic() of the latest CoherentSets received (None before the first)."""
        with self._lock:
            return self._sets_monotonic

    @property
    def truth_steps(self) -> int:
        with self._lock:
            return len(self._truth)

    def latencies_ms(self) -> np.ndarray:
        with self._lock:
            return np.asarray(self._latencies_ms, dtype=float)

    def sets_transit_ms(self) -> np.ndarray:
        """Per CoherentSets received: its receive time minus its ``stamp`` (taken as the
        fusion built it): encoding, publication, the network and this monitor's callback."""
        with self._lock:
            return np.asarray(self._sets_transit_ms, dtype=float)

    def truth(self) -> list[TruthStep]:
        """Recorded truth steps, in step order."""
        with self._lock:
            return [self._truth[s] for s in sorted(self._truth)]

    def observed_counts(self) -> dict[float, int]:
        """World time -> how many distinct particles observers and gliders reported then."""
        with self._lock:
            seen = {t: list(v) for t, v in self._seen_ids.items()}
            gliders = {t: len(v) for t, v in self._seen_gliders.items()}
        counts = {t: int(np.unique(np.concatenate(v)).size) for t, v in seen.items()}
        for t, n in gliders.items():
            counts[t] = counts.get(t, 0) + n
        return counts


# --------------------------------------------------------------------- computations


def reference_sets(recorder: Recorder) -> tuple[np.ndarray, np.ndarray] | None:
    """The final fused labels at the world's first recorded positions of those particles
    (where each coherent set was at the reference time): ``(positions (n, 2), labels)``,
    or None without sets or truth."""
    sets, truth = recorder.last_sets, recorder.truth()
    if sets is None or not truth:
        return None
    first = truth[0]
    order = np.argsort(first.ids)
    where = np.clip(np.searchsorted(first.ids[order], sets.ids), 0, first.ids.size - 1)
    known = first.ids[order][where] == sets.ids
    return first.positions[order[where[known]]], sets.labels[known]


def percentiles_ms(values: np.ndarray) -> dict[str, float | None]:
    """``{"p50", "p95", "max"}`` of ``values`` (None each when there are none)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {"p50": None, "p95": None, "max": None}
    p50, p95 = np.percentile(values, [50, 95])
    return {"p50": float(p50), "p95": float(p95), "max": float(values.max())}


def snapshot_steps(
    truth: list[TruthStep],
    final_t: float,
    observed: Mapping[float, int],
    min_observed: int,
) -> list[TruthStep]:
    """The truth steps the fusion saw: those up to ``final_t`` where at least
    ``min_observed`` particles were reported; all steps up to ``final_t`` if nothing
    was reported at all (the monitor heard no observation)."""
    limit = _t_key(final_t)
    upto = [s for s in truth if _t_key(s.t) <= limit]
    if not observed:
        return upto
    return [s for s in upto if observed.get(_t_key(s.t), 0) >= min_observed]


def truth_trajectory(steps: list[TruthStep], ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kept ids, trajectory (T, n, 2)) of the ``ids`` present at the first step.

    A kept id missing at a later step gets a NaN row there (unobserved).
    """
    reference = steps[0]
    kept = ids[np.isin(ids, reference.ids)]
    trajectory = np.full((len(steps), kept.size, 2), np.nan)
    for k, step in enumerate(steps):
        order = np.argsort(step.ids)
        where = np.searchsorted(step.ids, kept, sorter=order)
        where = np.minimum(where, step.ids.size - 1)
        rows = order[where]
        found = step.ids[rows] == kept
        trajectory[k, found] = step.positions[rows[found]]
    return kept, trajectory


def offline_truth_labels(trajectory: np.ndarray, estimator_params: Mapping[str, Any]) -> np.ndarray:
    """Labels of OnlineCoherentSets(**estimator_params) fitted on the whole trajectory."""
    from estimator import OnlineCoherentSets

    return OnlineCoherentSets(**estimator_params).fit(trajectory).labels_


def ari_vs_offline_truth(
    recorder: Recorder,
    estimator_params: Mapping[str, Any],
    min_observed: int,
) -> dict[str, Any]:
    """``{"ari": float | None, "particles", "snapshots", "why"}`` (why: when ari is None)."""
    from sklearn.metrics import adjusted_rand_score

    out: dict[str, Any] = {"ari": None, "particles": 0, "snapshots": 0, "why": None}
    final = recorder.last_sets
    truth = recorder.truth()
    if final is None:
        out["why"] = "no coherent sets received"
        return out
    if not truth:
        out["why"] = "no world truth recorded"
        return out
    steps = snapshot_steps(truth, final.t, recorder.observed_counts(), min_observed)
    out["snapshots"] = len(steps)
    if len(steps) < 2:
        out["why"] = f"{len(steps)} truth step(s) up to t={final.t:g}; the estimator needs 2"
        return out
    kept, trajectory = truth_trajectory(steps, final.ids)
    out["particles"] = int(kept.size)
    n_sets = final.n_sets  # the count the fusion gave (chosen by it with n_sets "auto")
    if kept.size < max(n_sets, 2):
        out["why"] = f"{kept.size} world particles in the final sets"
        return out
    started = time.monotonic()
    truth_labels = offline_truth_labels(trajectory, estimator_params)
    by_id = final.labels_by_id()
    fused = np.array([by_id[int(i)] for i in kept])
    out["ari"] = float(adjusted_rand_score(truth_labels, fused))
    out["seconds"] = round(time.monotonic() - started, 3)
    # For the figure (not the JSON): reference positions, fused and offline-truth labels.
    out["arrays"] = (trajectory[0], fused, truth_labels)
    return out


def fusion_summary(
    recorder: Recorder,
    estimator_params: Mapping[str, Any],
    min_observed: int,
    stats: Mapping[str, Any] | None,
    figure: Path | None = None,
    figure_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``fusion`` part of the launcher's summary; with ``figure``, also a PNG of the
    fusion's final sets beside the offline truth (``figure_options``: the units and fields
    of view of estimator.figures.sets_beside_truth_figure)."""
    evaluation = ari_vs_offline_truth(recorder, estimator_params, min_observed)
    final = recorder.last_sets
    if figure is not None and "arrays" in evaluation:
        from estimator.figures import sets_beside_truth_figure

        positions, fused, truth_labels = evaluation["arrays"]
        sets_beside_truth_figure(
            positions,
            fused,
            truth_labels,
            evaluation["ari"],
            figure,
            t=None if final is None else final.t,
            **(figure_options or {}),
        )
        log.debug("wrote %s", figure)
    published = recorder.sets_count
    if stats is not None and isinstance(stats.get("updates_published"), int):
        published = stats["updates_published"]
    return {
        "updates_published": published,
        "updates_received": recorder.sets_count,
        "ari_vs_offline_truth": evaluation["ari"],
        "latency_ms": percentiles_ms(recorder.latencies_ms()),
        "stats": None if stats is None else dict(stats),
        "final_sets": None
        if final is None
        else {"t": final.t, "step": final.step, "particles": int(final.ids.size)},
        "evaluation": {
            "truth_steps_recorded": recorder.truth_steps,
            "snapshots": evaluation["snapshots"],
            "particles": evaluation["particles"],
            "seconds": evaluation.get("seconds"),
            "why_no_ari": evaluation["why"],
        },
    }


# --------------------------------------------------------------------- the zenoh part


class Monitor:
    """Subscribes to the truth, the sensors and the fusion's sets, and records them.

    Callbacks stamp the receive time and queue the bytes; one worker thread decodes
    and records. ``close()`` undeclares, then records what is still queued.
    """

    # (kind, key, message): a sensor's kind is its role's name (its traffic is counted so)
    _SUBSCRIPTIONS = (
        ("truth", keys.WORLD_TRUTH_KEY, schemas.WorldTruth),
        ("sets", keys.FUSION_SETS_KEY, schemas.CoherentSets),
        *((r.name, r.source.channel.wildcard(), r.source.message) for r in roles.sources()),
        ("mission", keys.ALL_MISSION_STATUS, schemas.MissionStatus),
    )

    def __init__(self, session: zenoh.Session, recorder: Recorder | None = None):
        self.session = session
        self.recorder = recorder if recorder is not None else Recorder()
        self.rejected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._decoders = {kind: cls for kind, _, cls in self._SUBSCRIPTIONS}
        self._traffic_lock = threading.Lock()
        self._traffic = {kind: [0, 0] for kind, _, _ in self._SUBSCRIPTIONS}
        self._worker = threading.Thread(target=self._work, name="monitor", daemon=True)
        self._worker.start()
        self._subscribers = [
            session.declare_subscriber(key, self._callback(kind))
            for kind, key, _ in self._SUBSCRIPTIONS
        ]

    def _callback(self, kind: str):
        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            received = time.time()
            try:
                put((kind, received, sample.payload.to_bytes()))
            except Exception:  # a callback must never raise into zenoh
                log.exception("monitor: cannot queue a %s sample", kind)

        return on_sample

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            kind, received, payload = item
            with self._traffic_lock:
                counts = self._traffic[kind]
                counts[0] += 1
                counts[1] += len(payload)
            try:
                message = self._decoders[kind].from_bytes(payload)
            except schemas.SchemaError as exc:
                reason = f"{kind}: {exc.field}"
                self.rejected[reason] += 1
                if self.rejected[reason] == 1:
                    log.warning("monitor rejected a %s message: %s", kind, exc)
                continue
            self.accepted[kind] += 1
            record = self.recorder
            try:
                if kind == "sets":
                    record.add_sets(message, received)
                else:
                    record.add(message)
            except Exception:  # the monitor must outlive one odd message
                self.rejected[f"{kind}: not recorded"] += 1
                log.exception("monitor: cannot record a %s message", kind)

    def traffic(self) -> dict[str, dict[str, int]]:
        """Per kind, the samples heard so far and their payload bytes (bad ones included):
        ``{"truth": {"messages": n, "bytes": b}, ...}``. For ``swarm bench swarm``."""
        with self._traffic_lock:
            return {kind: {"messages": m, "bytes": b} for kind, (m, b) in self._traffic.items()}

    def close(self, timeout: float = 30.0) -> None:
        """Stop listening and finish recording what has arrived."""
        undeclare(*self._subscribers)
        self._subscribers = []
        self._queue.put(None)
        self._worker.join(timeout)
        if self.rejected:
            log.warning("monitor rejected messages: %s", dict(self.rejected))
