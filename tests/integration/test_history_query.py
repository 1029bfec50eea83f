"""A sensor's history queryable (swarm.wire.history.HistoryServer) over a real router: the
selection by ``after``, the order of the replies, the error that says the history is
truncated, a malformed parameter, and what a fusion's wildcard query gets."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh
from support import DEFAULT_TIMEOUT

from swarm.wire import keys, schemas
from swarm.wire.history import History, HistoryServer

pytestmark = pytest.mark.integration


def batch(observer: str, step: int) -> schemas.ObservationBatch:
    return schemas.ObservationBatch(
        observer=observer,
        seq=step,
        t=step * 0.1,
        stamp=1.0,
        ids=np.arange(3),
        positions=np.full((3, 2), float(step)),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    )


def wait_for_queryable(session, key: str) -> None:
    """Wait until ``session`` knows a queryable on ``key`` (its declaration crosses the
    router after the test's other session declared it)."""
    querier = session.declare_querier(key, target=zenoh.QueryTarget.ALL)
    matched = threading.Event()
    listener = querier.declare_matching_listener(lambda m: m.matching and matched.set())
    status = querier.matching_status
    assert getattr(status, "matching", status) or matched.wait(DEFAULT_TIMEOUT), key
    listener.undeclare()
    querier.undeclare()


def ask(session, selector: str):
    replies = list(
        session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=DEFAULT_TIMEOUT,
        )
    )
    ok = [schemas.ObservationBatch.from_bytes(r.ok.payload.to_bytes()) for r in replies if r.ok]
    errors = [r.err.payload.to_bytes().decode() for r in replies if r.ok is None]
    return ok, errors


def test_history_queries_over_the_router(router, open_client):
    sensor, fusion = open_client(router.endpoint), open_client(router.endpoint)
    servers = []
    for observer, bound in (("o1", 4), ("o2", 100)):
        history = History(max_items=bound)
        for step in range(10):
            history.append(batch(observer, step).t, batch(observer, step).to_bytes())
        servers.append(
            HistoryServer(sensor, keys.observer_history_key(observer), history, "batches")
        )
    try:
        for observer in ("o1", "o2"):
            wait_for_queryable(fusion, keys.observer_history_key(observer))
        # o2 keeps all 10: after t = 0.5, steps 6..9, in order, no error.
        ok, errors = ask(fusion, f"{keys.observer_history_key('o2')}?after={0.5!r}")
        assert [b.seq for b in ok] == [6, 7, 8, 9] and errors == []

        # o1 kept the last 4 only: asked for more than it has, it says so.
        ok, errors = ask(fusion, f"{keys.observer_history_key('o1')}?after=0.2")
        assert [b.seq for b in ok] == [6, 7, 8, 9]
        assert len(errors) == 1 and "history truncated" in errors[0]
        assert keys.observer_history_key("o1") in errors[0]

        # The fusion's wildcard query reaches both; every reply is a whole batch.
        ok, errors = ask(fusion, f"{keys.ALL_OBSERVER_HISTORY}?after=0.7")
        assert sorted((b.observer, b.seq) for b in ok) == [
            ("o1", 8),
            ("o1", 9),
            ("o2", 8),
            ("o2", 9),
        ]
        assert errors == []

        ok, errors = ask(fusion, f"{keys.observer_history_key('o2')}?after=soon")
        assert ok == [] and "not a number" in errors[0]
        assert servers[1].refused == 1 and servers[1].answered == 2
    finally:
        for server in servers:
            server.close()
