"""The fusion's stage bookkeeping (estimator.stages): stamps in, per-stage samples out."""

import threading

import pytest

from estimator.stages import STAGES, StageClock


def _step(clock, key, base, sources=((0.000, 0.010, 0.012), (0.005, 0.030, 0.031))):
    """Messages of time ``key``: (stamp, arrived, enqueued) offsets from ``base`` s."""
    for stamp, arrived, enqueued in sources:
        clock.arrived(key, base + stamp, base + arrived, base + enqueued)


def test_one_update_gives_each_stage_its_difference():
    clock = StageClock()
    _step(clock, 7, 100.0)
    clock.released(7, 100.040, "complete")
    clock.finished(7, started=100.050, done=100.090, published=100.094)
    s = clock.summary()
    assert list(s)[: len(STAGES)] == list(STAGES)
    assert s["source_to_fusion"]["count"] == 2
    assert s["source_to_fusion"]["max"] == pytest.approx(25.0)  # 0.030 - 0.005
    assert s["decode"]["max"] == pytest.approx(2.0)
    assert s["wait_for_sources"]["p50"] == pytest.approx(19.0)  # 0.031 - 0.012
    assert s["assembler"]["p50"] == pytest.approx(9.0)  # 0.040 - 0.031
    assert s["queue"]["p50"] == pytest.approx(10.0)
    assert s["update"]["p50"] == pytest.approx(40.0)
    assert s["publish"]["p50"] == pytest.approx(4.0)
    assert s["in_fusion"]["max"] == pytest.approx(94.0)  # from the earlier stamp
    assert s["released_by"] == {"complete": 1}


def test_percentiles_are_over_many_updates():
    clock = StageClock()
    for key in range(100):
        base = 10.0 * key
        _step(clock, key, base)
        clock.released(key, base + 0.040, "window" if key % 4 == 0 else "complete")
        update = 0.001 * (key + 1)  # 1 .. 100 ms
        clock.finished(key, base + 0.050, base + 0.050 + update, base + 0.051 + update)
    s = clock.summary()
    assert s["update"]["count"] == 100
    assert s["update"]["p50"] == pytest.approx(50.5)
    assert s["update"]["p95"] == pytest.approx(95.05)
    assert s["update"]["max"] == pytest.approx(100.0)
    assert s["released_by"] == {"complete": 75, "window": 25}


def test_times_never_finished_give_no_samples_and_are_forgotten():
    clock = StageClock(max_open=4)
    _step(clock, 1, 0.0)
    clock.released(1, 0.05, "complete")  # a reference: fused, never published
    _step(clock, 2, 1.0)  # skipped: released to no one
    _step(clock, 3, 2.0)
    clock.released(3, 2.05, "complete")
    clock.finished(3, 2.06, 2.07, 2.08)
    assert clock.summary()["update"]["count"] == 1
    assert not clock._open  # 1 and 2 went with the finish of 3
    _step(clock, 2, 3.0)  # a late message of a time already passed
    assert not clock._open
    for key in range(10, 20):  # never finished: no more than max_open kept
        _step(clock, key, float(key))
    assert list(clock._open) == [16, 17, 18, 19]


def test_a_snapshot_without_live_stamps_is_not_measured():
    clock = StageClock()
    clock.released(5, 1.0, "flush")  # replayed from the history: no arrival stamps
    clock.finished(5, 1.1, 1.2, 1.3)
    s = clock.summary()
    assert all(s[name]["count"] == 0 for name in STAGES)
    assert s["released_by"] == {}


def test_messages_after_the_release_are_not_part_of_the_snapshot():
    clock = StageClock()
    _step(clock, 1, 0.0)
    clock.released(1, 0.040, "window")
    clock.arrived(1, 0.0, 0.5, 0.6)  # too late for the window
    clock.released(1, 0.7, "complete")  # released once only
    clock.finished(1, 0.050, 0.060, 0.061)
    s = clock.summary()
    assert s["source_to_fusion"]["count"] == 2
    assert s["assembler"]["p50"] == pytest.approx(9.0)


def test_history_is_bounded():
    clock = StageClock(history=10)
    for key in range(50):
        _step(clock, key, float(key))
        clock.released(key, key + 0.04, "complete")
        clock.finished(key, key + 0.05, key + 0.06, key + 0.07)
    s = clock.summary()
    assert s["update"]["count"] == 10
    assert s["source_to_fusion"]["count"] == 10


def test_threads_stamping_at_once_lose_nothing():
    clock = StageClock()
    keys = range(200)

    def sender(offset):
        for key in keys:
            clock.arrived(key, key + offset, key + offset + 0.01, key + offset + 0.011)

    threads = [threading.Thread(target=sender, args=(i * 0.001,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for key in keys:
        clock.released(key, key + 0.05, "complete")
        clock.finished(key, key + 0.06, key + 0.07, key + 0.08)
    s = clock.summary()
    assert s["source_to_fusion"]["count"] == 800
    assert s["wait_for_sources"]["max"] == pytest.approx(3.0)


def test_a_flood_of_one_time_is_stamped_only_so_far():
    clock = StageClock(max_per_time=3)
    for i in range(1000):
        clock.arrived(9, 0.0, 0.001 * i, 0.001 * i)
    clock.released(9, 2.0, "complete")
    clock.finished(9, 2.1, 2.2, 2.3)
    s = clock.summary()
    assert s["source_to_fusion"]["count"] == 3
    assert s["wait_for_sources"]["max"] == pytest.approx(2.0)  # the first three only


@pytest.mark.parametrize("sizes", [(0, 1, 1), (1, 0, 1), (1, 1, 0)])
def test_bad_sizes_are_refused(sizes):
    history, max_open, max_per_time = sizes
    with pytest.raises(ValueError, match="must be positive"):
        StageClock(history=history, max_open=max_open, max_per_time=max_per_time)
