"""Noticing a gap in a source's input (estimator.services.resume.SequenceGaps) and the
assembler's side of filling it (flush up to a time, ``knows``). No zenoh."""

from __future__ import annotations

import numpy as np

from estimator.assembly import SnapshotAssembler
from estimator.services.resume import SequenceGaps, replay_plan
from swarm.wire.admission import MAX_SOURCES
from swarm.wire.schemas import ObservationBatch


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def batch(observer: str, t: float, seq: int = 0) -> ObservationBatch:
    return ObservationBatch(
        observer=observer,
        seq=seq,
        t=t,
        stamp=1.0,
        ids=np.arange(3),
        positions=np.zeros((3, 2)),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    )


def test_a_skipped_sequence_number_is_a_gap_and_fetches_are_spaced():
    clock = Clock()
    gaps = SequenceGaps(interval=1.0, clock=clock)
    assert [gaps.missed("o1", seq) for seq in (5, 6, 7, 7)] == [False] * 4  # first, in order
    assert gaps.missed("o1", 60)  # 52 missed: fetch
    assert not gaps.missed("o2", 0) and not gaps.missed("o2", 3)  # too soon after the last
    assert (gaps.gaps, gaps.unfetched) == (2, 1)
    clock.now = 1.5
    assert gaps.missed("o2", 9)
    assert not gaps.missed("o1", 0)  # went back: the source restarted, no gap
    assert not gaps.missed("o1", 1)
    clock.now = 10.0  # nothing for 8.5 s (a hung fusion): the next message fetches
    assert gaps.missed("o1", 2) and not gaps.missed("o2", 10)
    for k in range(2000):  # many forged ids: bounded
        gaps.missed(f"id{k}", 0)
    assert len(gaps._last) <= MAX_SOURCES


def test_the_assembler_releases_up_to_a_time_and_knows_what_it_has():
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    for t in (0.0, 1.0, 2.0):
        asm.add(batch("a", t))
    assert [s.t for s in asm.flush(through=1.0)] == [0.0, 1.0]
    assert asm.open_times == [2.0] and asm.released_t == 1.0
    assert asm.knows("observer/a", 0.5) and asm.knows("observer/b", 1.0)  # released
    assert asm.knows("observer/a", 2.0) and not asm.knows("observer/b", 2.0)
    assert not asm.knows("observer/a", 3.0)


def test_a_gap_replay_adds_only_what_the_assembler_lacks():
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    asm.set_live(["observer/a", "observer/b"])
    for t in (0.0, 1.0):
        for o in ("a", "b"):
            asm.add(batch(o, t))
    asm.add(batch("a", 2.0))  # b's 2.0 and both 3.0 were missed
    history = [(f"observer/{o}", batch(o, t)) for o in ("a", "b") for t in (1.0, 2.0, 3.0)]
    missing = [(s, m) for s, m in history if not asm.knows(s, m.t)]
    assert [(s, m.t) for s, m in missing] == [
        ("observer/a", 3.0),
        ("observer/b", 2.0),
        ("observer/b", 3.0),
    ]
    out = []
    for step in replay_plan(missing):
        for source, message in step.messages:
            out += asm.add(message, source)
    assert [s.t for s in out] == [2.0, 3.0] and asm.counts["duplicate"] == 0
