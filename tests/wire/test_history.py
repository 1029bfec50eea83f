"""A sensor's bounded history (swarm.wire.history): the bounds, selection by world time, when
an answer is complete, a restarted world, and the ``after`` parameter. No zenoh."""

from __future__ import annotations

import argparse

import pytest

from robots.sensors import add_history_arguments, history_from_args
from swarm.wire.history import History, parse_after


def filled(history, steps, size=10, dt=0.1):
    for step in steps:
        history.append(step * dt, bytes([step % 256]) * size)
    return history


def test_since_gives_every_later_entry_oldest_first():
    h = filled(History(), range(10))
    selection = h.since(0.4)  # 0.4 is 4 * 0.1 rounded differently: the same time
    assert selection.times == tuple(step * 0.1 for step in range(5, 10))
    assert [p[0] for p in selection.payloads] == [5, 6, 7, 8, 9]
    assert selection.complete
    assert h.since(None).times[0] == 0.0 and len(h.since(None)) == 10
    assert len(h.since(5.0)) == 0 and h.since(5.0).complete


def test_the_count_bound_evicts_the_oldest_and_says_what_is_lost():
    h = filled(History(max_items=4), range(10))
    assert len(h) == 4 and h.evicted == 6
    assert h.since(None).times == tuple(step * 0.1 for step in range(6, 10))
    assert not h.since(None).complete
    assert not h.since(0.4).complete  # t = 0.5 was evicted
    assert h.since(0.5).complete  # everything after 0.5 is still there
    assert h.since(0.5).oldest == pytest.approx(0.6)


def test_the_byte_bound_evicts_the_oldest():
    h = filled(History(max_items=100, max_bytes=35), range(6), size=10)
    assert len(h) == 3 and h.nbytes == 30
    assert h.since(None).times == tuple(step * 0.1 for step in range(3, 6))


def test_an_entry_larger_than_the_byte_bound_is_not_kept():
    h = filled(History(max_bytes=50), range(3), size=10)
    h.append(0.3, b"x" * 51)
    assert len(h) == 0 and h.nbytes == 0
    assert not h.since(0.1).complete
    h.append(0.4, b"y")
    assert h.since(0.3).complete and h.since(0.3).payloads == (b"y",)


def test_a_restarted_world_starts_the_history_afresh():
    h = filled(History(max_items=3), range(10))
    h.append(0.0, b"new run")
    assert h.since(None).payloads == (b"new run",)
    assert h.since(None).complete and h.restarts == 1


@pytest.mark.parametrize("bad", [{"max_items": 0}, {"max_bytes": 0}, {"max_items": 2.5}])
def test_bounds_must_be_positive_integers(bad):
    with pytest.raises(ValueError):
        History(**bad)


def test_parse_after():
    assert parse_after(None) is None and parse_after("") is None
    assert parse_after(repr(0.1 + 0.2)) == 0.1 + 0.2  # the exact float round-trips
    for bad in ("abc", "nan", "inf", "1;2"):
        with pytest.raises(ValueError):
            parse_after(bad)


def test_history_flags():
    parser = argparse.ArgumentParser()
    add_history_arguments(parser, "batches")
    h = history_from_args(parser.parse_args([]))
    assert (h.max_items, h.max_bytes) == (256, 64 * 2**20)
    h = history_from_args(parser.parse_args(["--history", "5", "--history-mb", "0.5"]))
    assert (h.max_items, h.max_bytes) == (5, 2**19)
    assert history_from_args(parser.parse_args(["--history", "0"])) is None
    for bad in (["--history", "-1"], ["--history-mb", "0"]):
        with pytest.raises(ValueError, match="--history"):
            history_from_args(parser.parse_args(bad))
