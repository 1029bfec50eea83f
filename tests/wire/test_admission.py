"""Time admission (swarm.wire.admission): a jump ahead is held aside until corroborated,
refuted by the old sequence going on, bounded per source; one source cannot move the
clock of the others. No zenoh."""

from __future__ import annotations

import pytest

from swarm.wire.admission import MAX_HELD, Pace, StreamGuard, TimeAdmission


def test_pace_is_the_median_of_recent_positive_increments():
    pace = Pace(size=5)
    assert pace.value is None
    for increment in (1.0, 1.0, 0.0, -3.0, 1e9, 2.0):
        pace.add(increment)
    assert pace.value == 1.5  # 1, 1, 1e9, 2: one wild increment does not move it


def truths(guard, steps, dt=0.1):
    return [guard.offer((s, s * dt), s) for s in steps]


def test_a_stream_goes_on_within_the_bound():
    guard = StreamGuard((1.0, None))
    verdicts = truths(guard, [0, 1, 2, 4, 5, 40])  # lost truths, a short hang
    assert [v.admitted for v in verdicts] == [(0,), (1,), (2,), (4,), (5,), (40,)]
    assert not any(v.held or v.refused for v in verdicts)
    assert guard.offer((40, 4.0), 40).behind and guard.offer((3, 0.3), 3).behind


def test_one_forged_step_is_held_then_refuted_by_the_stream():
    guard = StreamGuard((1.0, None))
    truths(guard, range(10))
    forged = guard.offer((2**62, 0.95), "forged")
    assert forged.held and forged.admitted == ()
    going_on = guard.offer((10, 1.0), 10)
    assert going_on.admitted == (10,) and going_on.refused == ("forged",)
    assert guard.held == 0 and guard.last == (10.0, 1.0)


def test_a_jump_of_time_alone_is_held_too():
    guard = StreamGuard((1.0, None))
    truths(guard, range(10))
    assert guard.offer((10, 1e12), "forged").held  # step fine, t ~1e13 paces ahead


def test_a_real_jump_is_believed_after_confirm_more_samples():
    guard = StreamGuard((1.0, None), confirm=2)
    truths(guard, range(10))
    held = truths(guard, [500, 501])
    assert all(v.held for v in held)
    believed = guard.offer((502, 50.2), 502)
    assert believed.admitted == (500, 501, 502) and believed.refused == ()
    assert guard.offer((503, 50.3), 503).admitted == (503,)


def test_held_samples_are_bounded():
    guard = StreamGuard((1.0, None), confirm=2, max_held=3)
    truths(guard, range(10))
    refused = [guard.offer((10**6 * k, 1e5 * k), k).refused for k in range(1, 6)]
    assert guard.held == 3 and sum(len(r) for r in refused) == 2


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="max_held"):
        StreamGuard((1.0,), confirm=3, max_held=3)
    with pytest.raises(ValueError, match="max_lead"):
        TimeAdmission(max_lead=0)


def feed(admission, sources, times, clock_lag=2):
    """Every source reports every time; the clock follows ``clock_lag`` times behind."""
    for i, t in enumerate(times):
        clock = times[i - clock_lag] if i >= clock_lag else None
        for s in sources:
            assert admission.offer(s, t, (s, t), clock=clock, live=sources).admitted == ((s, t),)
    return times[-1 - clock_lag]


def test_one_source_cannot_move_the_clock_of_the_others():
    admission = TimeAdmission()
    live = ["o1", "o2"]
    clock = feed(admission, live, list(range(0, 100, 10)))
    # A forged run on o1's key, consecutive: held, however many (bounded)...
    verdicts = [admission.offer("o1", 10**9 + 10 * i, i, clock=clock, live=live) for i in range(10)]
    assert all(v.held for v in verdicts) and admission.held == MAX_HELD
    assert sum(len(v.refused) for v in verdicts) == 10 - MAX_HELD
    # ...an unknown id's too...
    assert admission.offer("evil", 2 * 10**9, "e", clock=clock, live=live).held
    # ...and o1's next real time refutes what was held on its key.
    real = admission.offer("o1", 100, "real", clock=clock, live=live)
    assert real.admitted == ("real",) and len(real.refused) == MAX_HELD
    assert admission.held == 1  # evil's, bounded, never corroborated


def test_a_jump_of_a_majority_of_the_sources_is_taken():
    admission = TimeAdmission(confirm=2)
    live = ["o1", "o2", "o3"]
    clock = feed(admission, live, list(range(0, 100, 10)))
    far = 10**6
    assert admission.offer("o1", far, "a", clock=clock, live=live).held
    assert admission.offer("o1", far + 10, "b", clock=clock, live=live).held
    taken = admission.offer("o2", far, "c", clock=clock, live=live)
    assert taken.admitted == ("a", "c", "b") and admission.held == 0


def test_a_single_source_corroborates_itself_and_no_pace_means_no_judgement():
    admission = TimeAdmission(confirm=2)
    assert admission.offer("o1", 10**9, "first", clock=None).admitted == ("first",)
    assert admission.offer("o1", 5, "second", clock=None).admitted == ("second",)
    feed(admission, ["g"], list(range(0, 100, 10)))
    held = [admission.offer("g", 10**6 + 10 * i, i, clock=80, live=["g"]) for i in range(3)]
    assert held[0].held and held[1].held and held[2].admitted == (0, 1, 2)


def test_many_forged_ids_cannot_grow_it():
    admission = TimeAdmission(max_sources=4)
    clock = feed(admission, ["o1"], list(range(0, 100, 10)))
    verdicts = [admission.offer(f"id{k}", 10**9, k, clock=clock) for k in range(6)]
    assert [v.held for v in verdicts] == [True] * 4 + [False] * 2
    assert [v.refused for v in verdicts[4:]] == [(4,), (5,)]
    for k in range(10):  # near times from new ids: remembered, the oldest forgotten
        admission.offer(f"near{k}", 90, k, clock=clock)
    assert len(admission._newest) == 4 and admission.held == 4
