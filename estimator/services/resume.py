"""Resuming the fusion from a checkpoint, or filling a gap in its input: ask the sensors'
histories for what the fusion missed, and put it in the order the live run fused it
(docs/fusion.md, "Resuming" and "Gaps").

``fetch_history`` is the zenoh part (one ``get`` per sensor role's history queryable);
``replay_plan`` the pure part: the messages grouped by world time, each time's in source
order, and the times up to which every answering source has reported (those are released
at once; later ones stay open for the live messages that complete them).
``SequenceGaps`` notices a gap: a source's sequence number that skips some.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from estimator.assembly import Rejected, decode_source, time_key
from swarm.wire import keys, roles, schemas
from swarm.wire.admission import MAX_SOURCES
from swarm.wire.history import AFTER_PARAMETER

log = logging.getLogger(__name__)

Sourced = tuple[str, schemas.ObservationBatch | schemas.GliderFix]
"""A message and the sensor that sent it ("<role>/<id>")."""


@dataclass
class HistoryAnswer:
    messages: list[Sourced] = field(default_factory=list)
    answered: set[str] = field(default_factory=set)  # sources that sent anything
    errors: int = 0  # reply errors ("history truncated", a refused query)


QUERY_MARGIN_S = 2.0  # after a query's timeout, how long its end may take to be heard


def fetch_history(
    session: Any,
    after: float,
    reject: Callable[[str, str], None],
    *,
    timeout: float = 10.0,
) -> HistoryAnswer:
    """Every message the sensors' histories hold after world time ``after``; a reply that
    does not decode is refused through ``reject(reason, detail)``, never raised."""
    import zenoh

    answer = HistoryAnswer()
    # Every role asked at once (one silent role costs one timeout, not one each), its
    # replies collected by a callback: a reply channel per query that nobody drains while
    # another query's replies are read would fill and stall the session.
    asked = []
    for role in roles.sources():
        source = role.source
        assert source is not None
        replies: list[Any] = []
        done = threading.Event()
        session.get(
            f"{source.history.wildcard()}?{AFTER_PARAMETER}={after!r}",
            zenoh.handlers.Callback(replies.append, done.set),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        asked.append((role, source, replies, done))
    for role, source, replies, done in asked:
        if not done.wait(timeout + QUERY_MARGIN_S):
            log.warning(
                "history of %s: no end of replies %g s after its timeout", role.name, QUERY_MARGIN_S
            )
        for reply in list(replies):
            ok = reply.ok
            if ok is None:
                text = bytes(reply.err.payload.to_bytes()).decode("utf-8", "replace")
                answer.errors += 1
                log.warning("history: %s", text[:300])
                continue
            key = str(ok.key_expr)
            try:
                sensor = source.history.parse(key)["id"]
                message = decode_source(source, source.channel.key(id=sensor), ok.payload)
            except keys.KeyExprError as exc:
                reject("bad_key", f"history {key}: {exc}")
                continue
            except Rejected as exc:
                reject(exc.reason, f"history {key}: {exc.detail}")
                continue
            except Exception as exc:  # a gap in the checks: still a refusal
                reject("internal", f"history {key}: {type(exc).__name__}: {exc}")
                continue
            name = f"{role.name}/{sensor}"
            answer.answered.add(name)
            answer.messages.append((name, message))
    return answer


@dataclass(frozen=True)
class ReplayStep:
    """One world time of the replay: its messages in source order, and whether every
    answering source has reported up to it (then the assembler may release it at once)."""

    key: int
    messages: tuple[Sourced, ...]
    complete: bool


def replay_plan(messages: Iterable[Sourced]) -> list[ReplayStep]:
    """The history's messages by world time, oldest first; a source's second message for
    one time is dropped (the first is what the live run kept)."""
    by_time: dict[int, dict[str, schemas.ObservationBatch | schemas.GliderFix]] = {}
    newest: dict[str, int] = {}
    for source, message in messages:
        key = time_key(message.t)
        by_time.setdefault(key, {}).setdefault(source, message)
        newest[source] = max(newest.get(source, key), key)
    if not by_time:
        return []
    complete_until = min(newest.values())
    return [
        ReplayStep(key, tuple(sorted(by_time[key].items())), key <= complete_until)
        for key in sorted(by_time)
    ]


GAP_FETCH_INTERVAL = 1.0
"""Seconds between two history fetches for gaps at least: a forged sequence number costs
one query a second, not one per message."""


STALL = 1.0
"""Seconds without any message after which the next one starts with a fetch: a hung
fusion resumes on what its socket still held, and a sensor whose later messages were
buffered ahead of the others' (small fixes) would push the window past what is missing
before any sequence number shows the gap. A world that merely paused costs one query."""


class SequenceGaps:
    """Each source's last sequence number; ``missed(source, seq)`` says whether messages
    were missed before this one (its seq skips some: a hung fusion, a cut link, a dropped
    sample; or nothing at all came for ``stall`` s) and a fetch is due (at most one every
    ``interval`` s). A seq that goes back is a restarted source: it starts afresh."""

    def __init__(
        self,
        interval: float = GAP_FETCH_INTERVAL,
        clock: Callable[[], float] = time.monotonic,
        stall: float = STALL,
    ):
        self.interval, self._clock, self.stall = interval, clock, stall
        self._last: dict[str, int] = {}
        self._fetched: float | None = None
        self._heard: float | None = None  # when the last message came
        self.gaps = 0  # gaps noticed
        self.unfetched = 0  # gaps noticed too soon after a fetch

    def missed(self, source: str, seq: int) -> bool:
        now = self._clock()
        heard, self._heard = self._heard, now
        last = self._last.pop(source, None)  # re-inserted: the most recent last
        self._last[source] = seq
        if len(self._last) > MAX_SOURCES:  # many forged ids: forget the least recent
            del self._last[next(iter(self._last))]
        skipped = last is not None and seq > last + 1
        if not skipped and (heard is None or now - heard <= self.stall):
            return False
        self.gaps += 1
        if self._fetched is not None and now - self._fetched < self.interval:
            self.unfetched += 1
            return False
        self._fetched = now
        return True
