"""Time admission: a jump ahead in a sequence (a world time, a step) is not trusted on one
sample. Pure, no zenoh.

A value far ahead of the reference (more than ``max_lead`` times the sequence's own pace,
the median of its recent increments) is held aside, per source and bounded, until it is
corroborated by further samples; a sample that continues the old sequence refutes what
its source held, and what is refuted or pushed out of the bound is refused.
:class:`StreamGuard` is one publisher's sequence (the world's truths, as each sensor
takes them); :class:`TimeAdmission` many sources against a shared clock (the fusion's
released time), where a jump needs a majority of the live sources. docs/fusion.md
("Time admission") has the rules and why.
"""

from __future__ import annotations

import statistics
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

__all__ = [
    "CONFIRM",
    "MAX_HELD",
    "MAX_LEAD",
    "MAX_SOURCES",
    "PACE_SAMPLES",
    "Pace",
    "StreamGuard",
    "TimeAdmission",
    "Verdict",
]

T = TypeVar("T")

MAX_LEAD = 50.0
"""How far ahead of the reference a value may be, in paces: 50 steps (5 s at 10 Hz) is far
beyond any window the fusion waits over, and a forged jump that gets no further costs
little."""

CONFIRM = 2
"""Further samples that must continue a held jump before it is believed (3 in all)."""

MAX_HELD = 8
"""Samples held aside per source at most; the oldest is refused when one more comes."""

PACE_SAMPLES = 32
"""Recent increments the pace is the median of (one wild increment cannot move it)."""

MAX_SOURCES = 1024
"""Sources a TimeAdmission remembers at most (the least recently heard is forgotten; one
that would hold samples beyond it is refused): many forged ids cannot grow it."""


class Pace:
    """The typical increment of a sequence: the median of its last ``size`` positive ones."""

    def __init__(self, size: int = PACE_SAMPLES):
        self._increments: deque[float] = deque(maxlen=size)

    def add(self, increment: float) -> None:
        if increment > 0:
            self._increments.append(float(increment))

    @property
    def value(self) -> float | None:
        return statistics.median(self._increments) if self._increments else None


@dataclass(frozen=True)
class Verdict(Generic[T]):
    """What to do with an offered sample, and with samples held before it.

    ``admitted``: to process now, oldest first (the sample itself, or a held jump that
    it corroborated, itself included); ``refused``: held samples given up (refuted by
    the old sequence going on, or pushed out of the bound); ``held``: the sample is held
    aside; ``behind``: it is not ahead of the last admitted one (stale, late, a
    restart: the caller's to judge).
    """

    admitted: tuple[T, ...] = ()
    refused: tuple[T, ...] = ()
    held: bool = False
    behind: bool = False


def _check(max_lead: float, confirm: int, max_held: int) -> None:
    if not max_lead > 0:
        raise ValueError(f"max_lead must be positive, got {max_lead!r}")
    for name, value in (("confirm", confirm), ("max_held", max_held)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if max_held < confirm + 1:
        raise ValueError(f"max_held ({max_held}) must hold confirm + 1 ({confirm + 1}) samples")


@dataclass(order=True)
class _Held(Generic[T]):
    coords: tuple[float, ...]
    item: T = field(compare=False)


class StreamGuard(Generic[T]):
    """One publisher's sequence of coordinates (e.g. a truth's (step, t)), each increasing.

    A sample whose first coordinate is not ahead of the last admitted one is ``behind``.
    One that is ahead of it in some coordinate by more than ``max_lead`` paces of that
    coordinate (``units`` stands in for a pace not measured yet; None: not judged then)
    is held; ``confirm`` further held samples, each within ``max_lead`` paces of the one
    before, admit the whole run. A sample within the bound is admitted and refutes
    everything held.
    """

    def __init__(
        self,
        units: Sequence[float | None],
        *,
        max_lead: float = MAX_LEAD,
        confirm: int = CONFIRM,
        max_held: int = MAX_HELD,
    ):
        _check(max_lead, confirm, max_held)
        self.units = tuple(units)
        self.max_lead, self.confirm, self.max_held = max_lead, confirm, max_held
        self._paces = [Pace() for _ in self.units]
        self._last: tuple[float, ...] | None = None
        self._held: list[_Held[T]] = []

    @property
    def last(self) -> tuple[float, ...] | None:
        return self._last

    @property
    def held(self) -> int:
        return len(self._held)

    def reset(self) -> list[T]:
        """Start afresh (the publisher restarted its sequence); returns what was held."""
        dropped = [h.item for h in self._held]
        self._last, self._held = None, []
        return dropped

    def bound(self, axis: int) -> float | None:
        """How far ahead a value of coordinate ``axis`` may be (None: not judged yet)."""
        pace = self._paces[axis].value
        pace = self.units[axis] if pace is None else pace
        return None if pace is None else self.max_lead * pace

    def _jumps(self, a: tuple[float, ...], b: tuple[float, ...]) -> bool:
        """Whether ``b`` is ahead of ``a`` by more than the bound in some coordinate."""
        for axis, (x, y) in enumerate(zip(a, b, strict=True)):
            limit = self.bound(axis)
            if limit is not None and y - x > limit:
                return True
        return False

    def _admit(self, coords: tuple[float, ...]) -> None:
        if self._last is not None:
            for pace, x, y in zip(self._paces, self._last, coords, strict=True):
                pace.add(y - x)
        self._last = coords

    def offer(self, coords: Sequence[float], item: T) -> Verdict[T]:
        values = tuple(float(c) for c in coords)
        if len(values) != len(self.units):
            raise ValueError(f"expected {len(self.units)} coordinates, got {len(values)}")
        last = self._last
        if last is None or (values[0] > last[0] and not self._jumps(last, values)):
            refuted = tuple(h.item for h in self._held)
            self._held = []
            self._admit(values)
            return Verdict(admitted=(item,), refused=refuted)
        if values[0] <= last[0]:
            return Verdict(behind=True)
        self._held.append(_Held(values, item))
        self._held.sort()
        refused: list[T] = []
        while len(self._held) > self.max_held:
            refused.append(self._held.pop(0).item)
        run = self._run_to_newest()
        if len(run) < self.confirm + 1:
            return Verdict(refused=tuple(refused), held=True)
        refused += [h.item for h in self._held if h not in run]
        self._held = []
        for h in run:
            self._admit(h.coords)
        return Verdict(admitted=tuple(h.item for h in run), refused=tuple(refused))

    def _run_to_newest(self) -> list[_Held[T]]:
        """The held samples that continue one another up to the newest, oldest first."""
        run = [self._held[-1]]
        for h in reversed(self._held[:-1]):
            if h.coords[0] < run[0].coords[0] and not self._jumps(h.coords, run[0].coords):
                run.insert(0, h)
            else:
                break
        return run


class TimeAdmission(Generic[T]):
    """Many sources' times against a shared clock (the fusion's last released time).

    The reference of a source is the clock, or before there is one, the source's own
    newest admitted time. The pace is pooled over every source's increments between its
    admitted times. A time more than ``max_lead`` paces ahead is held (per source, at
    most ``max_held``); held times within ``max_lead`` paces of one another are admitted
    together once there are more than ``confirm`` of them from a majority of the sources
    (the live ones, when known; else those admitted so far): one source alone cannot
    move the clock of the others (unless it is the only one). A source's admitted time
    refutes everything it held.
    """

    def __init__(
        self,
        *,
        max_lead: float = MAX_LEAD,
        confirm: int = CONFIRM,
        max_held: int = MAX_HELD,
        max_sources: int = MAX_SOURCES,
    ):
        _check(max_lead, confirm, max_held)
        self.max_lead, self.confirm, self.max_held = max_lead, confirm, max_held
        self.max_sources = max_sources
        self._pace = Pace()
        self._newest: dict[str, float] = {}
        self._held: dict[str, list[_Held[T]]] = {}

    @property
    def held(self) -> int:
        """Samples held aside now, all sources."""
        return sum(len(v) for v in self._held.values())

    @property
    def bound(self) -> float | None:
        """How far ahead of its reference a time may be (None: no pace measured yet)."""
        pace = self._pace.value
        return None if pace is None else self.max_lead * pace

    def note(self, source: str, t: float) -> None:
        """``source`` sent a message at ``t`` that was taken (admitted, or replayed)."""
        previous = self._newest.pop(source, None)  # re-inserted: the most recent last
        if previous is not None:
            self._pace.add(t - previous)
        self._newest[source] = t if previous is None else max(previous, t)
        if len(self._newest) > self.max_sources:
            del self._newest[next(iter(self._newest))]

    def offer(
        self,
        source: str,
        t: float,
        item: T,
        *,
        clock: float | None,
        live: Iterable[str] | None = None,
    ) -> Verdict[T]:
        """The verdict on ``item`` of ``source`` at time ``t``; ``live`` the live sources
        (None: not known)."""
        reference = clock if clock is not None else self._newest.get(source)
        bound = self.bound
        if reference is None or bound is None or t <= reference + bound:
            refuted = tuple(h.item for h in self._held.pop(source, []))
            self.note(source, t)
            return Verdict(admitted=(item,), refused=refuted)
        if source not in self._held and len(self._held) >= self.max_sources:
            return Verdict(refused=(item,))
        mine = self._held.setdefault(source, [])
        mine.append(_Held((t,), item))
        mine.sort()
        refused = [mine.pop(0).item for _ in range(len(mine) - self.max_held)]
        group = [
            (s, h) for s, held in self._held.items() for h in held if abs(h.coords[0] - t) <= bound
        ]
        pool = set(live or ()) or set(self._newest) | {source}
        backers = {s for s, _ in group if s in pool}
        if len(group) < self.confirm + 1 or len(backers) < len(pool) // 2 + 1:
            return Verdict(refused=tuple(refused), held=True)
        for s, h in group:
            self._held[s].remove(h)
            self.note(s, h.coords[0])
        self._held = {s: v for s, v in self._held.items() if v}
        group.sort(key=lambda pair: pair[1].coords)
        return Verdict(admitted=tuple(h.item for _, h in group), refused=tuple(refused))
