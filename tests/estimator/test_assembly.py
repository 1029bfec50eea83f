"""Snapshot assembly (estimator.assembly) and the fusion's pure parts (estimator.fuser, the
CLI's checks): checks at the boundary, grouping by time, merging, the window, late and duplicate
messages, the tracked particles, and the estimator step behind the service. No zenoh.
Over 600 lines: the assembler's rules are tested one by one, in the order docs/fusion.md
states them."""

from __future__ import annotations

import argparse
import hashlib
import logging

import msgpack
import numpy as np
import pytest

from estimator import OnlineCoherentSets
from estimator.assembly import (
    GLIDER_ID_BASE,
    REJECT_REASONS,
    Rejected,
    SnapshotAssembler,
    decode_glider_fix,
    decode_observations,
    glider_particle_id,
    rejection_reason,
    source_name,
    time_key,
)
from estimator.fuser import Fuser, summarise_ms
from estimator.services.fusion_cli import add_arguments, run
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire import keys, schemas
from swarm.wire.schemas import GliderFix, ObservationBatch, SchemaError

FOV = (0.0, 2.0, 0.0, 1.0)


def batch(observer, t, ids, positions=None, stamp=100.0, seq=0):
    ids = np.asarray(ids, dtype=np.int64)
    if positions is None:
        positions = np.column_stack([ids * 0.01, ids * 0.001])
    return ObservationBatch(
        observer=observer,
        seq=seq,
        t=t,
        stamp=stamp,
        ids=ids,
        positions=np.asarray(positions, dtype=float),
        field_of_view=FOV,
    )


def fix(glider, t, position=(0.5, 0.5), stamp=100.0):
    return GliderFix(
        glider=glider, seq=0, t=t, stamp=stamp, position=position, velocity=(np.nan, np.nan)
    )


def rejected(reason):
    return pytest.raises(Rejected, match=rf"^{reason}:")


# --------------------------------------------------------------------------------------
# Glider ids, sources, times


def test_glider_particle_id_is_stable_and_above_world_ids():
    a = glider_particle_id("g1")
    assert a == glider_particle_id("g1")  # stable in a run (and across runs: no hash())
    digest = hashlib.blake2b(b"g1", digest_size=8, person=b"flowswarm glider").digest()
    assert a == 2**40 + int.from_bytes(digest, "big") % (2**63 - 2**40)  # the documented map
    # Pinned: other processes (planner, evaluation) recompute these ids; never change them.
    assert a == 6058646851830029990
    assert glider_particle_id("glider-north-03") == 2134003482345365177
    ids = {glider_particle_id(f"g{i}") for i in range(1000)}
    assert len(ids) == 1000
    assert min(ids) >= GLIDER_ID_BASE > schemas.MAX_PARTICLES
    assert max(ids) <= schemas.INT64_MAX


@pytest.mark.parametrize("bad", ["", "a/b", "*", "@g", 7], ids=repr)
def test_glider_particle_id_refuses_what_is_not_an_id(bad):
    with pytest.raises(keys.KeyExprError):
        glider_particle_id(bad)


def test_other_fix_roles_get_their_own_particle_ids():
    """A fix role added to the role table (the drifter) hashes its whole source name: no
    clash with a glider of the same id, and a glider keeps the id it always had."""
    from estimator.assembly import fix_particle_id

    assert fix_particle_id("glider/g1") == glider_particle_id("g1")
    drifter = fix_particle_id("drifter/g1")
    assert drifter != glider_particle_id("g1") and drifter >= GLIDER_ID_BASE
    with pytest.raises(keys.KeyExprError):
        fix_particle_id("drifter/a b")


def test_source_names():
    assert source_name(batch("o1", 0.0, [1])) == "observer/o1"
    assert source_name(fix("g1", 0.0)) == "glider/g1"
    with pytest.raises(TypeError):
        source_name("o1")


def test_times_equal_within_the_quantum_are_one_time():
    assert time_key(0.1 * 3) == time_key(0.3)
    assert time_key(2.0) != time_key(2.0 + 2e-6)
    assert time_key(-1.5) == -1_500_000


# --------------------------------------------------------------------------------------
# Checks at the boundary


def observation_dict(**changes):
    d = batch("o1", 1.0, [0, 1], [[0.1, 0.2], [0.3, 0.4]]).to_dict()
    d.update(changes)
    return d


def packed(d):
    return msgpack.packb(d, use_bin_type=True)


OBS_KEY = keys.observations_key("o1")
FIX_KEY = keys.glider_fix_key("g1")


def test_decode_observations_accepts_a_valid_batch():
    message = batch("o1", 1.0, [3, 4])
    assert decode_observations(OBS_KEY, message.to_bytes()) == message


NAN_POSITIONS = {
    "dtype": "<f8",
    "shape": [2, 2],
    "data": np.array([[0.1, np.nan], [0.3, 0.4]]).tobytes(),
}
HUGE = {"dtype": "<f8", "shape": [10**9, 2], "data": b""}


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1\xff\x00random", "not_msgpack"),
        (batch("o1", 1.0, [1, 2]).to_bytes()[:-7], "not_msgpack"),
        (b"", "not_msgpack"),
        (fix("o1", 1.0).to_bytes(), "wrong_kind"),
        (packed(observation_dict(v=99)), "version"),
        (packed(observation_dict(positions=NAN_POSITIONS)), "non_finite"),
        (packed(observation_dict(t=float("inf"))), "non_finite"),
        (packed(observation_dict(positions=HUGE)), "too_large"),
        (b"\x00" * (schemas.MAX_PAYLOAD_BYTES + 1), "too_large"),
        (packed(observation_dict(seq="one")), "invalid"),
        (packed([1, 2, 3]), "invalid"),
        (batch("o9", 1.0, [1]).to_bytes(), "key_mismatch"),
        (batch("o1", 1.0, [1, GLIDER_ID_BASE]).to_bytes(), "id_in_glider_range"),
    ],
    ids=[
        "random",
        "truncated",
        "empty",
        "wrong-kind",
        "version",
        "nan-position",
        "inf-time",
        "huge-declared-shape",
        "huge-payload",
        "wrong-type",
        "not-a-map",
        "id-mismatch",
        "glider-range",
    ],
)
def test_decode_observations_refuses_with_a_reason(payload, reason):
    assert reason in REJECT_REASONS
    with rejected(reason):
        decode_observations(OBS_KEY, payload)


@pytest.mark.parametrize("key", ["fleet/observer/o1/fix", "fleet/observer/a b/observations"])
def test_decode_observations_refuses_a_bad_key(key):
    with rejected("bad_key"):
        decode_observations(key, batch("o1", 1.0, [1]).to_bytes())


def test_decode_glider_fix():
    message = fix("g1", 2.0)
    assert decode_glider_fix(FIX_KEY, message.to_bytes()) == message
    with rejected("key_mismatch"):
        decode_glider_fix(FIX_KEY, fix("g2", 2.0).to_bytes())
    with rejected("wrong_kind"):
        decode_glider_fix(FIX_KEY, batch("g1", 1.0, [1]).to_bytes())
    with rejected("bad_key"):
        decode_glider_fix(OBS_KEY, message.to_bytes())
    d = message.to_dict()
    d["position"] = [float("nan"), 0.5]
    with rejected("non_finite"):
        decode_glider_fix(FIX_KEY, packed(d))


def test_rejection_reason_of_a_bare_schema_error():
    assert rejection_reason(SchemaError("X.ids", "holds 300000 rows, at most 200000")) == (
        "too_large"
    )
    assert rejection_reason(SchemaError("X.ids", "ids must be unique")) == "invalid"


# --------------------------------------------------------------------------------------
# Grouping, merging and the tracked particles


def test_reference_is_the_sorted_union_and_overlaps_are_averaged():
    asm = SnapshotAssembler(window_steps=0, min_observed=1)
    a = batch("a", 0.0, [5, 1, 3], [[5.0, 0.0], [1.0, 0.0], [3.0, 0.0]], stamp=10.0)
    b = batch("b", 0.0, [3, 7], [[4.0, 2.0], [7.0, 0.0]], stamp=11.0)
    assert asm.add(a) == []
    assert asm.add(b) == []
    assert asm.add(fix("g1", 0.0, (9.0, 9.0), stamp=12.0)) == []
    [snap] = asm.flush()
    g = glider_particle_id("g1")
    assert snap.reference and snap.index == 0 and snap.released_by == "flush"
    assert snap.ids.tolist() == [1, 3, 5, 7, g]  # gliders sort after world particles
    np.testing.assert_array_equal(
        snap.positions, [[1.0, 0.0], [3.5, 1.0], [5.0, 0.0], [7.0, 0.0], [9.0, 9.0]]
    )
    assert snap.n_observed == 5
    assert dict(snap.source_stamps) == {"glider/g1": 12.0, "observer/a": 10.0, "observer/b": 11.0}
    assert asm.counts["merged"] == 1
    assert not snap.positions.flags.writeable and not snap.ids.flags.writeable
    np.testing.assert_array_equal(asm.tracked_ids, snap.ids)


def test_later_snapshots_follow_the_reference_order_with_nan_rows():
    asm = SnapshotAssembler(window_steps=0, min_observed=2)
    asm.add(batch("a", 0.0, [1, 2, 3, 4]))
    [ref] = asm.add(batch("a", 1.0, [4, 2, 9, 8]))  # a later time releases t = 0
    assert ref.reference and ref.t == 0.0
    [snap] = asm.flush()
    assert not snap.reference and snap.index == 1 and snap.t == 1.0
    assert snap.ids is ref.ids
    assert snap.n_observed == 2
    expected = np.full((4, 2), np.nan)
    expected[[1, 3]] = [[0.02, 0.002], [0.04, 0.004]]
    np.testing.assert_array_equal(snap.positions, expected)
    assert asm.counts["untracked"] == 2  # 8 and 9 were not in the reference


def test_glider_first_seen_after_the_reference_is_untracked():
    asm = SnapshotAssembler(window_steps=0, min_observed=1)
    asm.add(batch("a", 0.0, [1, 2]))
    asm.add(batch("a", 1.0, [1]))
    asm.add(fix("late-glider", 1.0))
    [snap] = asm.flush()
    assert snap.ids.tolist() == [1, 2] and snap.n_observed == 1
    assert asm.counts["untracked"] == 1


def test_identical_positions_are_kept_exactly():
    rng = np.random.default_rng(3)
    positions = rng.random((50, 2)) * [2.0, 1.0]
    asm = SnapshotAssembler(min_observed=1)
    asm.add(batch("a", 0.0, np.arange(30), positions[:30]))
    asm.add(batch("b", 0.0, np.arange(20, 50), positions[20:]))
    [snap] = asm.flush()
    np.testing.assert_array_equal(snap.positions, positions)
    assert asm.counts["merged"] == 10


# --------------------------------------------------------------------------------------
# Release: window, completeness, late, duplicates


def test_window_releases_a_time_when_a_later_time_beyond_the_window_arrives():
    asm = SnapshotAssembler(window_steps=2, min_observed=1)
    for t in (0.0, 1.0, 2.0):
        assert asm.add(batch("a", t, [1])) == []
    assert asm.open_times == [0.0, 1.0, 2.0]
    [snap] = asm.add(batch("a", 3.0, [1]))
    assert (snap.t, snap.released_by) == (0.0, "window")
    assert asm.open_times == [1.0, 2.0, 3.0]


def test_far_future_times_are_held_aside_and_never_move_the_fused_time():
    # Issue 15, defect 1: seven far-future times filled the window, the released time
    # went to 1e9 and every real message was late from then on.
    asm = SnapshotAssembler(window_steps=5, min_observed=1)
    reported = []
    asm.set_live(["observer/a", "observer/b"])
    for step in range(10):
        for o in ("a", "b"):
            reported += asm.add(batch(o, step * 0.1, [1, 2]))
    for i in range(7):  # on a's own key, consecutive; and from an unknown id
        assert asm.add(batch("a", 1e9 + i * 0.1, [1])) == []
        assert asm.add(batch("evil", 2e9 * (i + 1), [1])) == []
    assert asm.counts["held"] == 14 and asm.held_aside == 14
    refusals = []
    asm.reject = lambda reason, detail: refusals.append(reason)
    for step in range(10, 20):
        for o in ("a", "b"):
            reported += asm.add(batch(o, step * 0.1, [1, 2]))
    assert [round(s.t, 6) for s in reported] == [round(0.1 * k, 6) for k in range(20)]
    assert asm.counts["late"] == 0 and asm.released_t == pytest.approx(1.9)
    assert refusals == ["time_jump"] * 7 and asm.counts["time_jump"] == 7
    assert asm.held_aside == 7  # the unknown id's: bounded, never corroborated


def test_a_source_that_is_not_live_cannot_push_out_the_times_of_the_live_ones():
    # Near-future times (within the admission's bound) from an unknown id: they do not
    # count for the window, and it may hold only a window of them alone.
    asm = SnapshotAssembler(window_steps=2, min_observed=1)
    asm.set_live(["observer/a", "observer/b"])
    out = []
    for step in range(5):
        for o in ("a", "b"):
            out += asm.add(batch(o, float(step), [1, 2]))
    out += asm.add(batch("a", 5.0, [1, 2]))  # b has not reported 5 yet
    for k in range(3):
        assert asm.add(batch("evil", 5.1 + 0.1 * k, [1])) == []
    with rejected("too_many_open"):
        asm.add(batch("evil", 5.4, [1]))
    assert asm.add(batch("evil", 5.0, [1])) == []  # in a live source's time: no limit
    out += asm.add(batch("b", 5.0, [1, 2]))
    assert [s.t for s in out] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert set(out[-1].source_stamps) == {"observer/a", "observer/b", "observer/evil"}
    assert asm.counts["late"] == 0 and asm.counts["too_many_open"] == 1


def test_a_jump_every_live_source_makes_is_taken():
    asm = SnapshotAssembler(window_steps=2, min_observed=1)
    asm.set_live(["observer/a", "observer/b"])
    for step in range(10):
        for o in ("a", "b"):
            asm.add(batch(o, float(step), [1, 2]))
    out = []
    for step in range(1000, 1003):  # the fusion was cut off for a long while
        for o in ("a", "b"):
            out += asm.add(batch(o, float(step), [1, 2]))
    assert [s.t for s in out] == [1000.0, 1001.0, 1002.0]
    assert asm.held_aside == 0 and asm.counts["late"] == 0


def test_out_of_order_within_the_window_is_accepted_and_released_in_order():
    asm = SnapshotAssembler(window_steps=3, min_observed=1)
    out = []
    for t in (2.0, 0.0, 3.0, 1.0, 4.0, 6.0, 5.0, 7.0):
        out += asm.add(batch("a", t, [1, 2]))
    out += asm.flush()
    assert [s.t for s in out] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    assert [s.index for s in out] == list(range(8))
    assert asm.counts["late"] == 0 and asm.counts["accepted"] == 8


def test_arrival_order_within_the_window_does_not_change_the_snapshots():
    rng = np.random.default_rng(0)
    messages = [
        batch(o, float(t), ids, rng.random((ids.size, 2)))
        for t in range(6)
        for o, ids in (("a", np.arange(0, 12)), ("b", np.arange(8, 20)))
    ]

    def assemble(order):
        asm = SnapshotAssembler(window_steps=len(messages), min_observed=1)
        for i in order:
            asm.add(messages[i])
        return [(s.t, s.positions.tobytes(), s.n_observed) for s in asm.flush()]

    expected = assemble(range(len(messages)))
    for _ in range(5):
        assert assemble(rng.permutation(len(messages))) == expected


def test_a_message_for_a_released_time_is_late_and_changes_nothing():
    asm = SnapshotAssembler(window_steps=1, min_observed=1)
    for t in (0.0, 1.0, 2.0, 3.0):
        asm.add(batch("a", t, [1]))
    assert asm.open_times == [2.0, 3.0]
    for t in (1.0, 0.0, -5.0):
        with rejected("late"):
            asm.add(batch("b", t, [1]))
    assert asm.counts["late"] == 3
    assert asm.open_times == [2.0, 3.0] and asm.counts["accepted"] == 4
    assert [s.t for s in asm.add(batch("b", 2.0, [2]))] == []  # still open: accepted
    assert asm.counts["accepted"] == 5


def test_a_duplicate_is_dropped_and_the_first_message_kept():
    asm = SnapshotAssembler(min_observed=1)
    asm.add(batch("a", 0.0, [1], [[1.0, 1.0]], stamp=1.0))
    with rejected("duplicate"):
        asm.add(batch("a", 0.0, [1], [[2.0, 2.0]], stamp=2.0))
    [snap] = asm.flush()
    assert snap.positions.tolist() == [[1.0, 1.0]]
    assert dict(snap.source_stamps) == {"observer/a": 1.0}
    assert asm.counts["duplicate"] == 1


def test_a_time_every_live_source_reported_is_released_at_once():
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    assert asm.set_live({"observer/a", "observer/b", "glider/g"}) == []
    assert asm.add(batch("a", 0.0, [1])) == []
    assert asm.add(fix("g", 0.0)) == []
    [snap] = asm.add(batch("b", 0.0, [2]))
    assert (snap.t, snap.released_by) == (0.0, "complete")
    assert asm.open_times == []


def test_a_complete_later_time_releases_older_incomplete_ones():
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 0.0, [1]))
    [ref] = asm.add(batch("b", 0.0, [2]))  # the reference: both reported
    assert ref.reference
    asm.add(batch("a", 1.0, [1]))  # b skips t = 1 (e.g. observes every other step)
    asm.add(batch("a", 2.0, [1]))
    out = asm.add(batch("b", 2.0, [2]))
    assert [(s.t, s.released_by) for s in out] == [(1.0, "complete"), (2.0, "complete")]


def test_a_source_leaving_releases_what_waited_for_it():
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 0.0, [1]))
    asm.add(batch("a", 1.0, [1]))
    assert asm.open_times == [0.0, 1.0]
    out = asm.set_live({"observer/a"})
    assert [s.t for s in out] == [0.0, 1.0]
    [snap] = asm.add(batch("a", 2.0, [1]))  # and goes on with the others
    assert snap.t == 2.0 and dict(snap.source_stamps).keys() == {"observer/a"}


def test_no_live_sources_means_no_early_release():
    asm = SnapshotAssembler(window_steps=3, min_observed=1)
    asm.add(batch("a", 0.0, [1]))
    assert asm.set_live(()) == []
    assert asm.open_times == [0.0]


def test_a_message_arriving_after_every_source_left_is_released():
    # A replay's last batch and the end of its presence token race through the router.
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    asm.set_live({"observer/a"})
    asm.add(batch("a", 0.0, [1]))
    asm.set_live(())
    [snap] = asm.add(batch("a", 1.0, [1]))
    assert snap.t == 1.0 and asm.open_times == []


def test_too_many_sources_for_one_time():
    asm = SnapshotAssembler(min_observed=1, max_sources=2)
    asm.add(batch("a", 0.0, [1]))
    asm.add(batch("b", 0.0, [2]))
    with rejected("too_many_sources"):
        asm.add(batch("c", 0.0, [3]))
    assert asm.counts["too_many_sources"] == 1


# --------------------------------------------------------------------------------------
# The reference: every live source in it


def test_the_reference_waits_for_every_live_source():
    # b lost the world's step 0: a reference at t = 0 would never track b's particles.
    asm = SnapshotAssembler(window_steps=10, min_observed=1)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 0.0, [1, 2]))
    asm.add(batch("a", 1.0, [1, 2]))
    out = asm.add(batch("b", 1.0, [3, 4]))  # releases t = 0 (b missing) and t = 1
    assert [(s.t, s.reference) for s in out] == [(1.0, True)]
    assert out[0].ids.tolist() == [1, 2, 3, 4]
    assert dict(out[0].source_stamps).keys() == {"observer/a", "observer/b"}
    assert asm.counts["reference_incomplete"] == 1 and asm.counts["reference_fallback"] == 0
    assert asm.counts["released"] == 2 and asm.counts["assembled"] == 1
    asm.add(batch("a", 2.0, [1, 2]))  # later snapshots need not be complete
    [snap] = asm.set_live({"observer/a"})
    assert (snap.t, snap.reference, snap.index, snap.n_observed) == (2.0, False, 1, 2)


def test_without_presence_the_first_snapshot_is_the_reference():
    asm = SnapshotAssembler(window_steps=0, min_observed=1)  # set_live never called
    asm.add(batch("a", 0.0, [1, 2]))
    [ref] = asm.add(batch("b", 1.0, [3]))
    assert (ref.t, ref.reference, ref.ids.tolist()) == (0.0, True, [1, 2])
    assert asm.counts["reference_incomplete"] == 0


@pytest.mark.parametrize(
    ("sizes", "expected", "skipped"),
    [
        ((3, 5, 2), [(1.0, True, 5), (2.0, False, 2)], 1),  # the best, then the newest
        ((3, 3, 3), [(2.0, True, 3)], 2),  # a tie: the latest
        ((5, 3, 4), [(0.0, True, 5), (2.0, False, 4)], 1),  # t = 1 is dropped
    ],
    ids=["best-in-the-middle", "tie", "best-first"],
)
def test_the_reference_falls_back_to_the_best_after_patience(sizes, expected, skipped, caplog):
    # b is live but never reports: after 3 incomplete candidates the best one is taken.
    asm = SnapshotAssembler(window_steps=0, min_observed=1, reference_patience=3)
    asm.set_live({"observer/a", "observer/b"})
    out = []
    with caplog.at_level(logging.INFO, logger="estimator.assembly"):
        for t, size in enumerate(sizes):
            out += asm.add(batch("a", float(t), np.arange(size)))
        assert out == []  # t = 2 is not released yet (window 0)
        out += asm.add(batch("a", 3.0, [0]))
    assert [(s.t, s.reference, s.n_observed) for s in out] == expected
    assert [s.index for s in out] == list(range(len(out)))
    assert asm.counts["reference_fallback"] == 1
    assert asm.counts["reference_incomplete"] == skipped
    assert asm.counts["released"] == 3 == asm.counts["assembled"] + skipped
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "anyway; it lacks observer/b" in warnings[0]
    assert "not a reference: t=0 lacks observer/b" in caplog.text
    [snap] = asm.flush()  # and tracking goes on
    assert (snap.t, snap.reference) == (3.0, False)


def test_a_complete_candidate_ends_the_wait_and_patience_starts_again_after_a_reset():
    asm = SnapshotAssembler(window_steps=0, min_observed=1, reference_patience=2)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 0.0, [1, 2, 3]))  # incomplete: held as the best
    asm.add(batch("a", 1.0, [1]))
    [ref] = asm.add(batch("b", 1.0, [4]))  # t = 1 is complete: no fallback to t = 0
    assert (ref.t, ref.ids.tolist()) == (1.0, [1, 4])
    assert asm.counts["reference_incomplete"] == 1 and asm.counts["reference_fallback"] == 0
    asm.reset_tracking()
    asm.add(batch("a", 2.0, [1]))
    assert asm.add(batch("a", 3.0, [1])) == []  # t = 2: incomplete (1 of 2)
    [new_ref] = asm.add(batch("a", 4.0, [1]))  # t = 3: the 2nd, fallback
    assert (new_ref.t, new_ref.generation, asm.counts["reference_fallback"]) == (3.0, 1, 1)


def test_a_source_that_leaves_before_the_reference_is_no_longer_waited_for():
    asm = SnapshotAssembler(window_steps=0, min_observed=1)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 0.0, [1, 2]))
    assert asm.add(batch("a", 1.0, [1, 2])) == []  # t = 0 released: b missing, skipped
    [ref] = asm.set_live({"observer/a"})  # b left: t = 1 is complete, and a reference
    assert (ref.t, ref.reference, ref.released_by) == (1.0, True, "complete")
    assert asm.counts["reference_incomplete"] == 1 and asm.counts["reference_fallback"] == 0


# --------------------------------------------------------------------------------------
# Skipping, resetting, parameters


def test_snapshots_with_too_few_particles_are_skipped_and_their_time_released():
    asm = SnapshotAssembler(window_steps=0, min_observed=3)
    assert asm.add(batch("a", 0.0, [1, 2])) == []  # too few for a reference
    assert asm.add(batch("a", 1.0, [1, 2, 3, 4])) == []  # releases t = 0: skipped
    assert asm.counts["too_few_observed"] == 1 and asm.tracked_ids is None
    out = asm.add(batch("a", 2.0, [1, 2, 9, 8]))  # releases t = 1: the reference
    out += asm.add(batch("a", 3.0, [1, 2, 3]))  # releases t = 2: 2 tracked seen, skipped
    out += asm.flush()
    assert [(s.t, s.reference, s.index) for s in out] == [(1.0, True, 0), (3.0, False, 1)]
    assert asm.counts["too_few_observed"] == 2
    assert asm.counts["released"] == 4 and asm.counts["assembled"] == 2
    with rejected("late"):
        asm.add(batch("b", 0.0, [1, 2, 3]))


def test_reset_tracking_makes_the_next_snapshot_a_new_reference():
    asm = SnapshotAssembler(window_steps=0, min_observed=1)
    asm.add(batch("a", 0.0, [1, 2]))
    [ref] = asm.add(batch("a", 1.0, [2, 3]))
    assert ref.generation == 0
    asm.reset_tracking()
    [new_ref] = asm.flush()
    assert new_ref.reference and new_ref.generation == 1 and new_ref.index == 0
    assert new_ref.ids.tolist() == [2, 3]


def test_restart_assembles_earlier_times_again_and_takes_the_first_as_the_reference():
    """A shard that took a later reference than its peers starts its assembler again and
    is given the history from the agreed time: that time is the reference, whoever of the
    once-live sources reported in it."""
    asm = SnapshotAssembler(window_steps=0, min_observed=1)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 1.0, [2, 3]))
    [late] = asm.add(batch("b", 1.0, [4]))
    assert late.reference and late.generation == 0
    with rejected("late"):
        asm.add(batch("a", 0.5, [1, 2, 3]))
    asm.restart()
    assert asm.released_t is None and asm.tracked_ids is None and asm.open_times == []
    asm.add(batch("a", 0.5, [1, 2, 3]))
    [ref] = asm.flush(through=0.5)
    assert ref.reference and ref.t == 0.5 and ref.generation == 1 and ref.index == 0
    assert ref.ids.tolist() == [1, 2, 3]
    asm.set_live({"observer/a", "observer/b"})  # the service applies the live set again
    assert asm.add(batch("a", 1.0, [2, 3])) == []
    [again] = asm.add(batch("b", 1.0, [4]))
    assert not again.reference and again.index == 1 and again.n_observed == 2
    assert asm.counts["accepted"] == 5 and asm.counts["late"] == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"window_steps": -1},
        {"window_steps": 1.5},
        {"window_steps": True},
        {"min_observed": 0},
        {"max_sources": 0},
        {"reference_patience": 0},
    ],
    ids=repr,
)
def test_bad_parameters_are_refused_by_name(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        SnapshotAssembler(**kwargs)


def test_empty_batches_count_as_reports():
    asm = SnapshotAssembler(window_steps=5, min_observed=1)
    asm.set_live({"observer/a", "observer/b"})
    asm.add(batch("a", 0.0, [1, 2]))
    [snap] = asm.add(batch("b", 0.0, []))
    assert snap.ids.tolist() == [1, 2]


# --------------------------------------------------------------------------------------
# The estimator step behind the service (estimator.fuser, no zenoh)


@pytest.fixture(scope="module")
def gyre_batches():
    """60 double-gyre particles at 8 times, seen by two overlapping observers."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 60, np.random.default_rng(1))
    trajectory = advect(flow, x0, np.linspace(0.0, 14.0, 8))
    ids = np.arange(60)
    messages = []
    for k, positions in enumerate(trajectory):
        left, right = positions[:, 0] <= 1.2, positions[:, 0] >= 0.8
        t = float(k * 2.0)
        messages.append(batch("left", t, ids[left], positions[left], stamp=float(k)))
        messages.append(batch("right", t, ids[right], positions[right], stamp=float(k) + 0.5))
    return trajectory, messages


def params():
    return {"n_sets": 3, "sigma": 0.75, "eps": 1e-5, "n_features": 40, "random_state": 0}


def test_fuser_matches_an_estimator_fed_the_same_snapshots(gyre_batches):
    trajectory, messages = gyre_batches
    asm = SnapshotAssembler(window_steps=0, min_observed=10)
    fuser = Fuser(OnlineCoherentSets(**params()))
    assert fuser.query(np.zeros((1, 2))).sets is None
    published = []
    for message in messages:
        for snapshot in asm.add(message):
            sets = fuser.fuse(snapshot, stamp=lambda: 123.0)
            assert (sets is None) == snapshot.reference
            if sets is not None:
                published.append(sets)
    for snapshot in asm.flush():
        published.append(fuser.fuse(snapshot, stamp=lambda: 123.0))
    direct = OnlineCoherentSets(**params())
    for snapshot in trajectory:
        direct.partial_fit(snapshot)
    assert len(published) == len(trajectory) - 1 == fuser.fused - 1
    last = published[-1]
    assert [s.step for s in published] == list(range(2, len(trajectory) + 1))
    np.testing.assert_array_equal(last.labels, direct.labels_)
    np.testing.assert_allclose(last.eigenvalues, direct.eigenvalues_)
    np.testing.assert_array_equal(last.positions, trajectory[-1])
    assert last.ids.tolist() == list(range(60)) and last.n_observed == 60
    assert dict(last.source_stamps) == {"observer/left": 7.0, "observer/right": 7.5}
    assert last.stamp == 123.0 and last.t == 14.0
    points = np.array([[0.5, 0.5], [1.5, 0.5], [1.0, 0.05]])
    reply = fuser.query(points)
    assert reply.sets is last
    np.testing.assert_array_equal(reply.labels, direct.predict(points))
    assert reply.probabilities is None
    np.testing.assert_array_equal(last.confidence, direct.confidence_.astype(np.float32))
    asked = fuser.query(points, probabilities=True)
    np.testing.assert_allclose(asked.probabilities, direct.predict_proba(points), atol=1e-6)
    np.testing.assert_array_equal(asked.labels, reply.labels)
    assert fuser.query(None).labels is None
    # Round trip through the wire format: what the service publishes decodes.
    assert schemas.CoherentSets.from_bytes(last.to_bytes()) == last
    assert fuser.update_summary()["count"] == len(published)


def test_fuser_refusal_leaves_the_estimator_unchanged(gyre_batches):
    trajectory, _ = gyre_batches
    asm = SnapshotAssembler(window_steps=0, min_observed=1)
    fuser = Fuser(OnlineCoherentSets(n_sets=3, random_state=0, n_features=10))
    asm.add(batch("a", 0.0, np.arange(2), trajectory[0][:2]))  # 2 particles < 3 sets
    with pytest.raises(ValueError, match="fewer than n_sets"):
        fuser.fuse(asm.flush()[0])
    assert fuser.fused == 0 and not hasattr(fuser.estimator, "solver_")


def test_summarise_ms():
    assert summarise_ms([]) == {"p50": None, "p95": None, "max": None, "mean": None, "count": 0}
    s = summarise_ms(float(x) for x in range(1, 101))
    assert s["p50"] == 50.5 and s["max"] == 100.0 and s["count"] == 100
    assert 95.0 <= s["p95"] <= 96.0


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--min-observed", "2"], "--min-observed"),
        (["--window", "-1"], "--window"),
        (["--reference-patience", "0"], "--reference-patience"),
        (["--n-features", "2"], "--n-features"),
        (["--sigma", "0"], "--sigma"),
        (["--eps", "-1"], "--eps"),
        (["--period-x", "0"], "--period-x"),
        (["--status-every", "0"], "--status-every"),
        (["--id", "a/b"], "--id"),
        (["--out", "/nonexistent-dir/stats.json"], "--out"),
        (["--n-sets", "auto", "--max-sets", "1"], "--max-sets must be at least 2"),
        (["--n-sets", "auto", "--max-sets", "12"], "--min-observed (10) must be at least"),
        (["--n-sets", "auto", "--n-features", "10"], "must exceed --max-sets"),
        (["--n-sets", "auto", "--count-patience", "0"], "--count-patience"),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_cli_refuses_bad_flags_before_opening_a_session(flags, message, caplog):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with caplog.at_level(logging.ERROR, logger="estimator.services.fusion_cli"):
        assert run(parser.parse_args(flags)) == 2  # a usage error
    assert message in caplog.text


def test_cli_n_sets_is_a_count_or_auto():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--n-sets", "auto"]).n_sets == "auto"
    assert parser.parse_args(["--n-sets", "4"]).n_sets == 4
    with pytest.raises(SystemExit):
        parser.parse_args(["--n-sets", "three"])
