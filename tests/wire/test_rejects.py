"""The one reject counter every service uses (swarm.wire.rejects)."""

from __future__ import annotations

import logging
import threading

from swarm.wire.rejects import LogThrottle, RejectCounter


def test_counts_everything_and_logs_each_reason_at_most_once_per_interval(caplog):
    now = [0.0]
    counter = RejectCounter(
        logging.getLogger("test.rejects"), "rejected thing", interval=5.0, clock=lambda: now[0]
    )
    with caplog.at_level(logging.WARNING, logger="test.rejects"):
        for i in range(10):
            counter("late", f"t={i}")
        counter("not_msgpack", "x" * 10_000)
        now[0] = 4.9
        counter.reject("late", "t=10")  # the same, under the other name
        now[0] = 6.0
        counter("late", "t=11")
    assert counter.counts == {"late": 12, "not_msgpack": 1}
    assert counter.total == 13
    messages = [r.getMessage() for r in caplog.records]
    assert messages[0] == "rejected thing (late, 1 so far): t=0"
    assert messages[1].startswith("rejected thing (not_msgpack, 1 so far): xxx")
    assert len(messages[1]) < 400  # a hostile detail is cut short
    assert messages[2] == "rejected thing (late, 12 so far): t=11 (10 more since the last warning)"
    assert len(messages) == 3


def test_without_a_logger_it_only_counts(caplog):
    counter = RejectCounter(None, "rejected thing")
    with caplog.at_level(logging.DEBUG):
        counter("bad", "x")
    assert counter.counts == {"bad": 1} and not caplog.records


def test_counting_from_many_threads_loses_nothing():
    counter = RejectCounter(None, "rejected thing")

    def flood():
        for _ in range(2000):
            counter("flood", "x")

    threads = [threading.Thread(target=flood) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counter.total == 8000


def test_a_log_throttle_allows_a_burst_per_cause_and_then_says_how_many_it_left_out():
    now = [0.0]
    throttle = LogThrottle(interval=5.0, burst=2, clock=lambda: now[0])
    assert [throttle.allow("joined") for _ in range(1000)][:3] == [0, 0, None]
    assert throttle.allow("left") == 0  # each cause has its own
    now[0] = 5.0
    assert throttle.allow("joined") == 998 and throttle.allow("joined") == 0
    assert throttle.allow("joined") is None
