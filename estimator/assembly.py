"""Snapshot assembly for the fusion service: messages in, estimator snapshots out. No zenoh.

:class:`SnapshotAssembler` groups the sensors' messages by world time, merges particles
seen twice, releases a time when the window is full or every live source has reported,
holds aside a time far ahead of the fused time until corroborated (swarm.wire.admission),
drops late and duplicate messages, and hands on (n, 2) snapshots of the tracked
particles, a NaN row for one nobody saw; it picks the reference with care so that a
source that lost one truth cannot leave its region untracked. :func:`decode_source` is
the check the service runs on every sample first: it raises :class:`Rejected` with one
of REJECT_REASONS, never anything else. docs/fusion.md has every rule."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from swarm.wire import keys, roles, schemas
from swarm.wire.admission import MAX_LEAD, TimeAdmission
from swarm.wire.roles import Source
from swarm.wire.schemas import TIME_QUANTUM, GliderFix, ObservationBatch, SchemaError

__all__ = [
    "GLIDER_ID_BASE",
    "REFERENCE_PATIENCE",
    "REJECT_REASONS",
    "TIME_QUANTUM",
    "Rejected",
    "Snapshot",
    "SnapshotAssembler",
    "decode_glider_fix",
    "decode_observations",
    "decode_source",
    "fix_particle_id",
    "glider_particle_id",
    "rejection_reason",
    "source_name",
    "time_key",
]

log = logging.getLogger(__name__)

GLIDER_ID_BASE = 2**40
"""Glider particle ids are in [GLIDER_ID_BASE, 2**63): far above any world particle id
(the schemas cap a message at 200,000 particles; the world numbers its particles 0..N-1)."""

REFERENCE_PATIENCE = 20
"""Incomplete reference candidates (a live source missing) skipped before the best of them
is taken anyway: 20 world times, a few seconds of a typical run, are plenty for a source
that merely lost one truth, and a source that never reports delays tracking only that long."""

_GLIDER_ID_SPAN = schemas.INT64_MAX - GLIDER_ID_BASE + 1

# Why a message was refused before assembly (decode_*) or by the assembler.
REJECT_REASONS: Mapping[str, str] = MappingProxyType(
    {
        "bad_key": "the key is not a well-formed key of its channel",
        "not_msgpack": "the payload is not msgpack (random bytes, truncated)",
        "too_large": "the payload, or an array it declares, exceeds a schema cap",
        "version": "unsupported schema version",
        "wrong_kind": "a message of another kind on this channel",
        "non_finite": "NaN or inf where a value is required",
        "invalid": "any other schema violation (types, shapes, ranges)",
        "key_mismatch": "the id in the key differs from the id in the payload",
        "id_in_glider_range": "an observed particle id in the range kept for gliders",
        "duplicate": "a second message from one source for one time",
        "late": "a message for a time already released",
        "too_many_sources": "more sources for one time than the assembler accepts",
        "time_jump": "a time far ahead of the fused time, held aside and never corroborated",
        "too_many_open": "a source that is not live holds a window of open times alone",
    }
)


class Rejected(ValueError):
    """A message refused before or during assembly; ``reason`` is a key of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def glider_particle_id(glider_id: str) -> int:
    """The particle id the fusion gives glider ``glider_id``: stable across runs and machines.

    ``GLIDER_ID_BASE + (BLAKE2b-64 of the UTF-8 id, personalised "flowswarm glider") mod
    (2**63 - GLIDER_ID_BASE)``: always in [2**40, 2**63), so it never clashes with a world
    particle id and fits the schemas' int64 ids. Two glider ids collide with probability
    about 1e-19 per pair.
    """
    return _hashed_particle_id(keys.validate_id(glider_id, "glider id"))


def fix_particle_id(source: str) -> int:
    """The particle id of the sensor ``source`` ("<role>/<id>") that reports fixes: a
    glider's is ``glider_particle_id(id)``; another role's hashes its whole name the same
    way (a glider id holds no "/", so the two never meet)."""
    role, _, sensor = source.partition("/")
    keys.validate_id(role, "role")
    keys.validate_id(sensor, f"{role} id")
    return _hashed_particle_id(sensor if role == "glider" else source)


def _hashed_particle_id(text: str) -> int:
    digest = hashlib.blake2b(text.encode("utf-8"), digest_size=8, person=b"flowswarm glider")
    return GLIDER_ID_BASE + int.from_bytes(digest.digest(), "big") % _GLIDER_ID_SPAN


def source_name(message: ObservationBatch | GliderFix) -> str:
    """``"observer/<id>"`` or ``"glider/<id>"``: how CoherentSets.source_stamps names the
    sender of a message of the built-in sensor roles."""
    if isinstance(message, ObservationBatch):
        return f"observer/{message.observer}"
    if isinstance(message, GliderFix):
        return f"glider/{message.glider}"
    raise TypeError(f"expected an ObservationBatch or a GliderFix, got {type(message).__name__}")


def time_key(t: float) -> int:
    """The integer a world time is grouped by: ``t`` in units of TIME_QUANTUM, rounded.
    Decoded messages hold times within +-schemas.MAX_TIME; a time beyond it (a message
    built in process) is refused, never an overflow."""
    if not abs(t) <= schemas.MAX_TIME:
        raise Rejected("invalid", f"t={t:g} is beyond +-{schemas.MAX_TIME:g} s")
    return round(t / TIME_QUANTUM)


# --------------------------------------------------------------------------------------
# Checks at the boundary.


def rejection_reason(exc: SchemaError) -> str:
    """The REJECT_REASONS key of a schema refusal."""
    name, problem = exc.field, exc.problem
    if name == "payload":
        return "too_large" if "exceeds cap" in problem else "not_msgpack"
    if name.endswith(".kind"):
        return "wrong_kind"
    if name.endswith(".v"):
        return "version"
    if "exceeds cap" in problem or "at most" in problem:
        return "too_large"
    if "finite" in problem or "inf" in problem:
        return "non_finite"
    return "invalid"


def _decode(cls: type[schemas.Message], payload: object) -> schemas.Message:
    try:
        return cls.from_bytes(payload)
    except SchemaError as exc:
        raise Rejected(rejection_reason(exc), str(exc)) from None


def decode_source(source: Source, key: object, payload: object) -> ObservationBatch | GliderFix:
    """The message of a sample on a sensor role's channel (swarm.wire.roles.Source).

    Raises Rejected when the key is malformed, the payload does not decode as the role's
    message, its sender is not the key's, or it holds particle ids in the glider range.
    """
    try:
        sender = source.channel.parse(key)["id"]
    except keys.KeyExprError as exc:
        raise Rejected("bad_key", str(exc)) from None
    message = _decode(source.message, payload)
    assert isinstance(message, source.message)
    claimed = getattr(message, source.sender)
    if claimed != sender:
        raise Rejected(
            "key_mismatch", f"{source.sender} {claimed!r} published on the key of {sender!r}"
        )
    if isinstance(message, ObservationBatch) and message.ids.size:
        if message.ids.max() >= GLIDER_ID_BASE:
            raise Rejected(
                "id_in_glider_range",
                f"particle id {int(message.ids.max())} >= {GLIDER_ID_BASE} (kept for gliders)",
            )
    return message


def decode_observations(key: object, payload: object) -> ObservationBatch:
    """The ObservationBatch of a sample on ``fleet/observer/<id>/observations``."""
    batch = decode_source(roles.OBSERVATIONS, key, payload)
    assert isinstance(batch, ObservationBatch)
    return batch


def decode_glider_fix(key: object, payload: object) -> GliderFix:
    """The GliderFix of a sample on ``fleet/glider/<id>/fix``; Rejected if it does not fit."""
    fix = decode_source(roles.GLIDER_FIXES, key, payload)
    assert isinstance(fix, GliderFix)
    return fix


# --------------------------------------------------------------------------------------
# Assembly.


@dataclass(frozen=True, eq=False)
class Snapshot:
    """One released world time, ready for the estimator.

    ``positions`` (read-only, (n, 2)) are in the order of ``ids`` (the tracked particles),
    a NaN row for a particle not seen; in the reference every row is finite.
    ``source_stamps`` maps each source fused into it to its message's publication stamp.
    ``index`` counts the snapshots handed on since the reference (0 for the reference);
    ``generation`` changes when tracking is reset (a snapshot of an older generation does
    not fit the estimator any more). ``released_by`` says why it was released: "window",
    "complete" or "flush".
    """

    t: float
    ids: np.ndarray
    positions: np.ndarray
    n_observed: int
    source_stamps: Mapping[str, float]
    reference: bool
    index: int
    generation: int
    released_by: str


@dataclass(frozen=True, eq=False)
class _Candidate:
    """A released time considered for the reference: merged, not yet a Snapshot."""

    t: float
    ids: np.ndarray
    positions: np.ndarray
    source_stamps: Mapping[str, float]
    released_by: str
    missing: frozenset[str]  # live sources that did not report in it


@dataclass
class _OpenTime:
    t: float
    messages: dict[str, ObservationBatch | GliderFix] = field(default_factory=dict)


COUNTERS = (
    "accepted",  # messages taken into an open time
    "duplicate",  # refused: second message of one source for one time
    "late",  # refused: time already released
    "too_many_sources",  # refused: the time already has max_sources sources
    "too_many_open",  # refused: a source not live holds window_steps + 1 open times alone
    "held",  # messages held aside on arrival: far ahead of the fused time (time admission)
    "time_jump",  # held messages refused: refuted by their source, or pushed out
    "released",  # times released (assembled or skipped)
    "assembled",  # snapshots handed on (the reference included)
    "too_few_observed",  # released snapshots skipped: fewer than min_observed particles
    "reference_incomplete",  # reference candidates skipped: a live source did not report
    "reference_fallback",  # references taken although incomplete (reference_patience)
    "merged",  # particle observations merged into another source's (same id, same time)
    "untracked",  # particles (per snapshot) ignored: not in the reference
)


class SnapshotAssembler:
    """Groups observations and glider fixes by world time into estimator snapshots.

    See the module docstring for the rules. Feed decoded messages to :meth:`add` and the
    set of live sources to :meth:`set_live`; both return the snapshots they release, in
    time order. Not thread-safe: the fusion service calls it under a lock. ``counts``
    holds a counter for every outcome (COUNTERS).
    """

    def __init__(
        self,
        window_steps: int = 5,
        *,
        min_observed: int = 10,
        max_sources: int = schemas.MAX_SOURCES,
        reference_patience: int = REFERENCE_PATIENCE,
        max_lead: float = MAX_LEAD,
        reject: Callable[[str, str], None] | None = None,
    ):
        for name, value, low in (
            ("window_steps", window_steps, 0),
            ("min_observed", min_observed, 1),
            ("max_sources", max_sources, 1),
            ("reference_patience", reference_patience, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        self.window_steps = window_steps
        self.min_observed = min_observed
        self.max_sources = max_sources
        self.reference_patience = reference_patience
        # How a refusal of a message other than the one being added is reported (a held
        # message given up, one of a corroborated jump): the service's reject counter.
        self.reject = reject
        # Sources lead the fused time by up to a window of times: the bound must exceed it.
        self._admission: TimeAdmission[tuple[str, ObservationBatch | GliderFix]] = TimeAdmission(
            max_lead=max(float(max_lead), 2.0 * (window_steps + 1))
        )
        self.counts: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._open: dict[int, _OpenTime] = {}
        self._live: frozenset[str] = frozenset()
        self._live_known = False  # set_live was called: the reference waits for the live
        self._were_live = False  # some source was live once: when none is, none will report
        self._best: _Candidate | None = None  # the best incomplete reference candidate
        self._incomplete = 0  # consecutive incomplete reference candidates
        self._last_released: int | None = None
        self._tracked: np.ndarray | None = None
        self._generation = 0
        self._index = 0

    # ------------------------------------------------------------------ state

    @property
    def tracked_ids(self) -> np.ndarray | None:
        """The tracked particle ids (sorted, read-only), None before the reference."""
        return self._tracked

    @property
    def open_times(self) -> list[float]:
        """Times with messages not yet released, oldest first."""
        return [self._open[k].t for k in sorted(self._open)]

    @property
    def held_aside(self) -> int:
        """Messages held aside now (far ahead of the fused time, not yet corroborated)."""
        return self._admission.held

    @property
    def live(self) -> frozenset[str]:
        return self._live

    @property
    def generation(self) -> int:
        return self._generation

    # ------------------------------------------------------------------ input

    def add(
        self, message: ObservationBatch | GliderFix, source: str | None = None
    ) -> list[Snapshot]:
        """Take one message from ``source`` ("<role>/<id>"; default: ``source_name(message)``);
        returns the snapshots it releases. Raises Rejected (late, duplicate,
        too_many_sources) without changing any open time. A message far ahead of the
        fused time is held aside (swarm.wire.admission) and taken only once corroborated;
        held messages given up are counted "time_jump" and passed to ``reject``."""
        source = source_name(message) if source is None else source
        key = time_key(message.t)
        verdict = self._admission.offer(
            source,
            key,
            (source, message),
            clock=self._last_released,
            live=self._live if self._live_known else None,
        )
        current = None
        for held_source, held in verdict.refused:
            self.counts["time_jump"] += 1
            exc = Rejected(
                "time_jump",
                f"{held_source} at t={held.t:g}: far ahead of the fused time, not corroborated",
            )
            if held is message:  # too many sources holding already: this one at once
                current = exc
            else:
                self._report(exc)
        if current is not None:
            raise current
        if verdict.held:
            self.counts["held"] += 1
            log.debug("held aside: %s at t=%g (fused time %s)", source, message.t, self._clock())
            return []
        if len(verdict.admitted) == 1:
            return self._take(message, source, key)
        log.warning(
            "a jump of the clock corroborated by %s: taking %d held messages from t=%g",
            ", ".join(sorted({s for s, _ in verdict.admitted})),
            len(verdict.admitted),
            verdict.admitted[0][1].t,
        )
        released: list[Snapshot] = []
        for held_source, held in verdict.admitted:
            try:
                released += self._take(held, held_source, time_key(held.t))
            except Rejected as exc:  # counted by _take
                self._report(exc)
        return released

    def _clock(self) -> str:
        return "none" if self.released_t is None else f"{self.released_t:g}"

    def _report(self, exc: Rejected) -> None:
        """Report the refusal of a message that is not the one being added."""
        if self.reject is not None:
            self.reject(exc.reason, exc.detail)
        else:
            log.warning("%s", exc)

    def _take(self, message: ObservationBatch | GliderFix, source: str, key: int) -> list[Snapshot]:
        """Put ``message`` into its open time (Rejected: late, duplicate, too many)."""
        if self._last_released is not None and key <= self._last_released:
            self.counts["late"] += 1
            raise Rejected("late", f"{source} at t={message.t:g}: that time is released")
        slot = self._open.get(key)
        if slot is not None and source in slot.messages:
            self.counts["duplicate"] += 1
            raise Rejected("duplicate", f"{source} at t={message.t:g} again")
        if slot is not None and len(slot.messages) >= self.max_sources:
            self.counts["too_many_sources"] += 1
            raise Rejected(
                "too_many_sources", f"t={message.t:g} has {self.max_sources} sources already"
            )
        if (
            slot is None
            and self._live
            and source not in self._live
            and self._solo_times(source) > self.window_steps
        ):
            self.counts["too_many_open"] += 1
            raise Rejected(
                "too_many_open",
                f"{source} (not live) at t={message.t:g}: it holds {self.window_steps + 1} "
                "open times no live source reported in",
            )
        if slot is None:
            slot = self._open[key] = _OpenTime(message.t)
        slot.messages[source] = message
        self.counts["accepted"] += 1
        return self._release_ready()

    def set_live(self, sources: Iterable[str]) -> list[Snapshot]:
        """The sources alive now ("observer/<id>", "glider/<id>"); returns what that
        releases (a time that waited only for a source that has left)."""
        self._live = frozenset(sources)
        self._live_known = True
        self._were_live = self._were_live or bool(self._live)
        return self._release_ready()

    def flush(self, through: float | None = None) -> list[Snapshot]:
        """Release every open time (up to ``through``, when given), oldest first."""
        last = None if through is None else time_key(through)
        keys_ = [key for key in sorted(self._open) if last is None or key <= last]
        return [s for key in keys_ for s in self._release(key, "flush")]

    @property
    def released_t(self) -> float | None:
        """The newest world time released (the fused time), None before any."""
        last = self._last_released
        return None if last is None else last * TIME_QUANTUM

    def knows(self, source: str, t: float) -> bool:
        """Whether a message of ``source`` at ``t`` would add nothing: its time is released
        already, or ``source`` has reported for it (a history reply the live run had)."""
        key = time_key(t)
        if self._last_released is not None and key <= self._last_released:
            return True
        slot = self._open.get(key)
        return slot is not None and source in slot.messages

    def resume(self, tracked_ids: np.ndarray, last_released_t: float, next_index: int) -> None:
        """Go on where another assembler stopped (a checkpoint): tracking ``tracked_ids``
        (sorted), every time up to ``last_released_t`` released, the next snapshot numbered
        ``next_index``. Only a fresh assembler can resume."""
        if self._tracked is not None or self._open:
            raise ValueError("resume needs a fresh assembler")
        ids = np.array(tracked_ids, dtype=np.int64)
        ids.flags.writeable = False
        self._tracked = ids
        self._last_released = time_key(last_released_t)
        self._index = int(next_index)

    def reset_tracking(self) -> None:
        """Forget the tracked particles: the next snapshot released becomes a new reference
        (after the estimator refused the old one), by the same rules as the first one. Open
        times are kept."""
        self._tracked = None
        self._best, self._incomplete = None, 0
        self._generation += 1
        self._index = 0

    def restart(self) -> None:
        """Start again as a fresh assembler would, in a new generation: nothing tracked,
        released or open, no live sources known (so the first snapshot released is the
        reference whoever reported in it). The counters are kept. A shard of a sharded
        fusion does this to assemble the sensors' history again from the reference its
        peers hold (estimator.services.fusion, ``retrack_from``)."""
        self.reset_tracking()
        self._open.clear()
        self._last_released = None
        self._live, self._live_known, self._were_live = frozenset(), False, False

    # ------------------------------------------------------------------ release

    def _release_ready(self) -> list[Snapshot]:
        released: list[Snapshot] = []
        while self._window_count() > self.window_steps + 1:
            released += self._release(min(self._open), "window")
        if self._live or self._were_live:
            # Every source gone (a replay that ended, its token and last message racing):
            # nothing can complete an open time any more, so each is complete now.
            complete = [
                key for key, slot in self._open.items() if self._live <= slot.messages.keys()
            ]
            if complete:
                newest = max(complete)
                for key in sorted(self._open):
                    if key <= newest:
                        released += self._release(key, "complete")
        return released

    def _window_count(self) -> int:
        """The open times that count for the window: those a live source reported in (all
        of them when none is live). A source that is not live cannot push out the times
        the live ones are still reporting for."""
        if not self._live:
            return len(self._open)
        return sum(not self._live.isdisjoint(slot.messages) for slot in self._open.values())

    def _solo_times(self, source: str) -> int:
        """Open times ``source`` reported in where no live source did (they do not count
        for the window, so they are bounded per source instead)."""
        return sum(
            source in slot.messages and self._live.isdisjoint(slot.messages)
            for slot in self._open.values()
        )

    def _release(self, key: int, why: str) -> list[Snapshot]:
        """The snapshots releasing time ``key`` hands on: none, one, or (a reference taken
        by the fallback) the reference and this time's snapshot after it."""
        slot = self._open.pop(key)
        self._last_released = key if self._last_released is None else max(key, self._last_released)
        self.counts["released"] += 1
        # Merged in source order: a mean of three or more positions must not depend on
        # the order messages arrived in (a replayed history must give the same bits).
        ids, positions = self._merge(sorted(slot.messages.items()))
        stamps = MappingProxyType(
            {source: message.stamp for source, message in sorted(slot.messages.items())}
        )
        if self._tracked is not None:
            return self._track(slot.t, ids, positions, stamps, why)
        if ids.size < self.min_observed:
            self.counts["too_few_observed"] += 1
            return []
        missing = self._live - stamps.keys() if self._live_known else frozenset()
        candidate = _Candidate(slot.t, ids, positions, stamps, why, missing)
        if not missing:
            if self._best is not None:
                self.counts["reference_incomplete"] += 1
            self._best, self._incomplete = None, 0
            return [self._reference(candidate)]
        return self._incomplete_candidate(candidate)

    def _incomplete_candidate(self, candidate: _Candidate) -> list[Snapshot]:
        """Hold ``candidate`` if it is the best so far; take the best after enough of them."""
        self._incomplete += 1
        best = self._best
        if best is not None and best.ids.size > candidate.ids.size:
            held, other = best, candidate
        else:
            held, other = candidate, best
        if self._incomplete < self.reference_patience:
            self._best = held
            if other is not None:
                self.counts["reference_incomplete"] += 1
            log.log(
                logging.INFO if self._incomplete == 1 else logging.DEBUG,
                "not a reference: t=%g lacks %s (live); waiting for a complete snapshot (%d of %d)",
                candidate.t,
                ", ".join(sorted(candidate.missing)),
                self._incomplete,
                self.reference_patience,
            )
            return []
        self._best, self._incomplete = None, 0
        self.counts["reference_fallback"] += 1
        log.warning(
            "no snapshot every live source reported in after %d tries: taking t=%g "
            "(%d particles) as the reference anyway; it lacks %s",
            self.reference_patience,
            held.t,
            held.ids.size,
            ", ".join(sorted(held.missing)),
        )
        out = [self._reference(held)]
        if other is candidate:  # newer than the reference: its first snapshot
            c = candidate
            out += self._track(c.t, c.ids, c.positions, c.source_stamps, c.released_by)
        elif other is not None:
            self.counts["reference_incomplete"] += 1
        return out

    def _reference(self, candidate: _Candidate) -> Snapshot:
        ids = candidate.ids
        ids.flags.writeable = False
        self._tracked = ids
        c = candidate
        return self._snapshot(c.t, c.positions, ids.size, c.source_stamps, c.released_by, True)

    def _track(
        self,
        t: float,
        ids: np.ndarray,
        positions: np.ndarray,
        stamps: Mapping[str, float],
        why: str,
    ) -> list[Snapshot]:
        """A snapshot of the tracked particles, or none if too few of them were seen."""
        tracked = self._tracked
        assert tracked is not None
        rows = np.searchsorted(tracked, ids)
        known = rows < tracked.size
        known[known] = tracked[rows[known]] == ids[known]
        self.counts["untracked"] += int(ids.size - known.sum())
        n_observed = int(known.sum())
        if n_observed < self.min_observed:
            self.counts["too_few_observed"] += 1
            return []
        out = np.full((tracked.size, 2), np.nan)
        out[rows[known]] = positions[known]
        return [self._snapshot(t, out, n_observed, stamps, why, False)]

    def _snapshot(
        self,
        t: float,
        positions: np.ndarray,
        n_observed: int,
        stamps: Mapping[str, float],
        why: str,
        reference: bool,
    ) -> Snapshot:
        positions.flags.writeable = False
        assert self._tracked is not None
        snapshot = Snapshot(
            t=t,
            ids=self._tracked,
            positions=positions,
            n_observed=int(n_observed),
            source_stamps=stamps,
            reference=reference,
            index=self._index,
            generation=self._generation,
            released_by=why,
        )
        self._index += 1
        self.counts["assembled"] += 1
        return snapshot

    def _merge(
        self, messages: Iterable[tuple[str, ObservationBatch | GliderFix]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Unique ids (sorted) and the mean position of each over (source, message) pairs."""
        id_parts: list[np.ndarray] = []
        position_parts: list[np.ndarray] = []
        for source, message in messages:
            if isinstance(message, GliderFix):
                id_parts.append(np.array([fix_particle_id(source)], dtype=np.int64))
                position_parts.append(np.array([message.position], dtype=float))
            else:
                id_parts.append(message.ids)
                position_parts.append(message.positions)
        if not id_parts:
            return np.empty(0, dtype=np.int64), np.empty((0, 2))
        all_ids = np.concatenate(id_parts)
        all_positions = np.concatenate(position_parts).reshape(-1, 2)
        ids, inverse, counts = np.unique(all_ids, return_inverse=True, return_counts=True)
        self.counts["merged"] += int(all_ids.size - ids.size)
        if ids.size == all_ids.size:
            order = np.argsort(all_ids, kind="stable")
            return ids, all_positions[order]
        sums = np.column_stack(
            [np.bincount(inverse, weights=all_positions[:, d], minlength=ids.size) for d in (0, 1)]
        )
        return ids, sums / counts[:, None]
