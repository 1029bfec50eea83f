"""The real `swarm fusion` process behind a real router, fed by the test's own sessions.

The test plays the observers and gliders itself (its own zenoh client sessions, with
presence tokens where a test needs them), so it depends only on the schemas and keys.
Waits are on output lines, received messages and query replies, with timeouts.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import threading
import time

import msgpack
import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from support import DEFAULT_TIMEOUT, RunningProcess, swarm_command, tcp_endpoint

from estimator import OnlineCoherentSets
from estimator.assembly import glider_particle_id
from estimator.services.fusion_cli import add_arguments, run
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire import keys, schemas
from swarm.wire.presence import declare_presence

pytestmark = pytest.mark.integration

STARTUP_TIMEOUT = 30.0  # a fusion process imports numpy, scipy, sklearn and zenoh
FOV_LEFT = (0.0, 1.2, 0.0, 1.0)
FOV_RIGHT = (0.8, 2.0, 0.0, 1.0)
# The estimator the fusion builds with its defaults (and --seed 0).
ESTIMATOR = {"n_sets": 3, "sigma": 0.75, "eps": 1e-5, "n_features": 100, "random_state": 0}


# --------------------------------------------------------------------------------------
# Helpers


@pytest.fixture(scope="module")
def gyre():
    """150 double-gyre particles at 31 times t = 0, 0.5, ..., 15 (noise-free truth)."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 150, np.random.default_rng(7))
    times = np.arange(31) * 0.5
    trajectory = advect(flow, x0, times)
    trajectory.flags.writeable = False
    return times, trajectory


def start_fusion(start_process, router, tmp_path, *args: str):
    stats = tmp_path / "fusion-stats.json"
    process = start_process(
        swarm_command("fusion", "-e", router.endpoint, "--no-shm", "--out", str(stats), *args),
        ready="fusion ready",
        timeout=STARTUP_TIMEOUT,
        name="fusion",
    )
    return process, stats


def stop_fusion(process: RunningProcess, stats_path, sig=signal.SIGINT) -> dict:
    code = process.stop(sig)
    assert code == 0, f"fusion exited with {code}; output:\n{process.output}"
    return json.loads(stats_path.read_text())


def wait_matched(publisher) -> None:
    """Wait until a subscriber (the fusion's, through the router) matches ``publisher``."""
    matched = threading.Event()
    listener = publisher.declare_matching_listener(lambda m: m.matching and matched.set())
    assert publisher.matching_status.matching or matched.wait(DEFAULT_TIMEOUT)
    listener.undeclare()


class Source:
    """An observer (or glider) played by the test: its own session, optionally a token."""

    def __init__(self, open_client, router, role, source_id, *, presence=True, session=None):
        self.session = session or open_client(router.endpoint)
        self.role, self.id = role, source_id
        key = keys.observations_key(source_id) if role == "observer" else None
        key = key or keys.glider_fix_key(source_id)
        self.key = key
        self.token = declare_presence(self.session, role, source_id) if presence else None
        self.publisher = self.session.declare_publisher(key, encoding=schemas.ENCODING)
        wait_matched(self.publisher)
        self.seq = 0
        self.stamps: dict[float, float] = {}

    def observe(self, t, ids, positions, fov=FOV_LEFT) -> None:
        self.seq += 1
        stamp = time.time()
        self.stamps[t] = stamp
        message = schemas.ObservationBatch(
            observer=self.id,
            seq=self.seq,
            t=t,
            stamp=stamp,
            ids=np.asarray(ids, dtype=np.int64),
            positions=np.asarray(positions, dtype=float),
            field_of_view=fov,
        )
        self.publisher.put(message.to_bytes())

    def fix(self, t, position) -> None:
        self.seq += 1
        message = schemas.GliderFix(
            glider=self.id,
            seq=self.seq,
            t=t,
            stamp=time.time(),
            position=tuple(position),
            velocity=(0.0, 0.0),
        )
        self.publisher.put(message.to_bytes())

    def put_raw(self, payload: bytes) -> None:
        self.publisher.put(payload)


class SetsListener:
    """Every CoherentSets the fusion publishes, decoded, in arrival order."""

    def __init__(self, session):
        self._queue: queue.Queue = queue.Queue()
        self.received: list[schemas.CoherentSets] = []
        self._subscriber = session.declare_subscriber(
            keys.FUSION_SETS_KEY,
            lambda s: self._queue.put(schemas.CoherentSets.from_bytes(s.payload)),
        )

    def wait_for(self, predicate, timeout=DEFAULT_TIMEOUT) -> schemas.CoherentSets:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                sets = self._queue.get(timeout=max(left, 0.0))
            except queue.Empty:
                seen = [(s.t, s.step) for s in self.received]
                pytest.fail(f"no matching CoherentSets within {timeout} s; (t, step) seen: {seen}")
            self.received.append(sets)
            if predicate(sets):
                return sets


def query(session, points=None, payload=None):
    """One SetsQuery to the fusion: the decoded SetsReply, or the error text."""
    if payload is None:
        payload = schemas.SetsQuery(points=points).to_bytes()
    replies = list(session.get(keys.FUSION_QUERY_KEY, payload=payload, timeout=DEFAULT_TIMEOUT))
    assert len(replies) == 1, replies
    reply = replies[0]
    if reply.ok is None:
        return reply.err.payload.to_bytes().decode()
    return schemas.SetsReply.from_bytes(reply.ok.payload)


def observe_both(left: Source, right: Source, t: float, positions: np.ndarray) -> None:
    """Publish what two overlapping observers covering the whole domain see."""
    ids = np.arange(len(positions))
    in_left = positions[:, 0] <= FOV_LEFT[1]
    in_right = positions[:, 0] >= FOV_RIGHT[0]
    left.observe(t, ids[in_left], positions[in_left], FOV_LEFT)
    right.observe(t, ids[in_right], positions[in_right], FOV_RIGHT)


def fusion_with_two_observers(start_process, open_client, router, tmp_path, *args: str):
    """A started fusion (with ``args``), its stats file, a session with a SetsListener, and
    observers "left" and "right" it has heard join: (fusion, stats, session, listener, left,
    right)."""
    fusion, stats_path = start_fusion(start_process, router, tmp_path, *args)
    session = open_client(router.endpoint)
    listener = SetsListener(session)
    left = Source(open_client, router, "observer", "left")
    right = Source(open_client, router, "observer", "right")
    fusion.wait_for_lines([r"observer left joined", r"observer right joined"])
    return fusion, stats_path, session, listener, left, right


# --------------------------------------------------------------------------------------
# Tests


def test_fused_sets_match_an_in_process_estimator_and_queries_answer(
    router, open_client, start_process, tmp_path, gyre
):
    times, trajectory = gyre
    fusion, stats_path, session, listener, left, right = fusion_with_two_observers(
        start_process, open_client, router, tmp_path
    )
    assert query(session, np.zeros((2, 2))).sets is None  # no sets yet: an empty reply
    # In lockstep, one world step at a time as the world would pace them: two sessions'
    # messages published in a burst can arrive more than a window apart.
    for k, (t, positions) in enumerate(zip(times, trajectory, strict=True)):
        observe_both(left, right, float(t), positions)
        if k:
            listener.wait_for(lambda s, t=t: s.t == t)
    final_step = len(times)  # snapshots fused, the reference included
    last = listener.received[-1]
    assert [s.step for s in listener.received] == list(range(2, final_step + 1))

    direct = OnlineCoherentSets(**ESTIMATOR)
    for snapshot in trajectory:
        direct.partial_fit(snapshot)
    assert adjusted_rand_score(direct.labels_, last.labels) >= 0.95
    np.testing.assert_allclose(last.eigenvalues, direct.eigenvalues_, rtol=1e-9)
    assert last.ids.tolist() == list(range(150))
    assert last.t == times[-1] and last.n_observed == 150 and last.n_sets == 3
    np.testing.assert_array_equal(last.positions, trajectory[-1])  # overlap: exact means
    assert dict(last.source_stamps) == {
        "observer/left": left.stamps[times[-1]],
        "observer/right": right.stamps[times[-1]],
    }
    assert last.stamp >= max(last.source_stamps.values())

    # The queryable: the latest sets, and labels at points (the estimator's predict).
    points = np.random.default_rng(1).random((40, 2)) * [2.0, 1.0]
    reply = query(session, points)
    assert reply.sets == last
    assert adjusted_rand_score(direct.predict(points), reply.labels) >= 0.95
    assert query(session).labels is None and query(session).sets == last
    # With probabilities: one row per point, argmax the label; and the confidence published.
    asked = query(session, payload=schemas.SetsQuery(points=points, probabilities=True).to_bytes())
    assert asked.probabilities.shape == (40, 3)
    np.testing.assert_array_equal(asked.probabilities.argmax(axis=1), asked.labels)
    np.testing.assert_array_equal(asked.labels, reply.labels)
    assert last.confidence.shape == (150,) and 0 <= last.confidence.min() <= 1
    refused = query(session, payload=b"\x01not a query")
    assert isinstance(refused, str) and "msgpack" in refused

    stats = stop_fusion(fusion, stats_path)
    assert stats["updates_published"] == final_step - 1
    assert stats["snapshots_assembled"] == final_step
    assert stats["accepted"] == 2 * final_step
    assert stats["rejected"] == {} and stats["late_dropped"] == 0
    assert stats["tracked_particles"] == 150
    assert stats["merged_particles"] > 0
    assert stats["queries"] == {"answered": 5, "refused": 1}
    assert set(stats["update_ms"]) >= {"p50", "p95", "max"}
    assert 0 < stats["update_ms"]["p50"] <= stats["update_ms"]["max"]


def test_with_n_sets_auto_the_sets_message_carries_the_count_in_force(
    router, open_client, start_process, tmp_path, gyre
):
    times, trajectory = gyre
    fusion, stats_path, session, listener, left, right = fusion_with_two_observers(
        start_process, open_client, router, tmp_path, "--n-sets", "auto", "--max-sets", "6"
    )
    direct = OnlineCoherentSets(**{**ESTIMATOR, "n_sets": "auto", "max_sets": 6})
    direct.partial_fit(trajectory[0])
    counts = []
    for k, (t, positions) in enumerate(zip(times, trajectory, strict=True)):
        observe_both(left, right, float(t), positions)
        if k:
            sets = listener.wait_for(lambda s, t=t: s.t == t)
            direct.partial_fit(positions)
            assert sets.n_sets == direct.n_sets_ and sets.labels.max() < sets.n_sets
            assert len(sets.eigenvalues) == 7  # max_sets + 1: the gap after 6 is seen
            counts.append(sets.n_sets)
    assert len(set(counts)) > 1  # the count did change over the run, and the message with it
    reply = query(session, np.random.default_rng(2).random((30, 2)) * [2.0, 1.0])
    assert reply.labels.max() < reply.sets.n_sets
    stop_fusion(fusion, stats_path)


def test_the_reference_waits_for_an_observer_that_missed_the_first_time(
    router, open_client, start_process, tmp_path, gyre
):
    # "right" lost the world's step 0: a reference at t = 0 would track only "left"'s
    # particles for the whole run. The reference is t = 0.5, which both reported in.
    times, trajectory = gyre
    fusion, stats_path, _session, listener, left, right = fusion_with_two_observers(
        start_process, open_client, router, tmp_path
    )
    ids = np.arange(150)
    in_left = trajectory[0][:, 0] <= FOV_LEFT[1]
    left.observe(0.0, ids[in_left], trajectory[0][in_left])
    for k in range(1, 5):
        observe_both(left, right, float(times[k]), trajectory[k])
        if k > 1:
            listener.wait_for(lambda s, t=times[k]: s.t == t)
    last = listener.received[-1]
    assert last.ids.tolist() == list(range(150)) and last.n_observed == 150
    fusion.wait_for_lines(
        [r"not a reference: t=0 lacks observer/right", r"reference at t=0.5: tracking 150 "],
    )

    stats = stop_fusion(fusion, stats_path)
    assert stats["tracked_particles"] == 150
    assert stats["snapshots_skipped"]["reference_incomplete"] == 1
    assert stats["reference_fallbacks"] == 0
    assert stats["snapshots_assembled"] == 4 and stats["updates_published"] == 3


def observation_map(**changes) -> bytes:
    d = schemas.ObservationBatch(
        observer="o1",
        seq=0,
        t=0.0,
        stamp=1.0,
        ids=np.arange(2),
        positions=np.zeros((2, 2)),
        field_of_view=FOV_LEFT,
    ).to_dict()
    d.update(changes)
    return msgpack.packb(d, use_bin_type=True)


def fix_map(**changes) -> bytes:
    d = schemas.GliderFix(
        glider="g1", seq=0, t=0.0, stamp=1.0, position=(0.5, 0.5), velocity=(0.0, 0.0)
    ).to_dict()
    d.update(changes)
    return msgpack.packb(d, use_bin_type=True)


def test_malformed_messages_are_counted_and_valid_traffic_goes_on(
    router, open_client, start_process, tmp_path
):
    fusion, stats_path = start_fusion(start_process, router, tmp_path)
    session = open_client(router.endpoint)
    listener = SetsListener(session)
    observer = Source(open_client, router, "observer", "o1", session=session)
    glider = Source(open_client, router, "glider", "g1", session=session)
    other = session.declare_publisher(keys.observations_key("o2"), encoding=schemas.ENCODING)
    wait_matched(other)
    fusion.wait_for_lines([r"observer o1 joined", r"glider g1 joined"])

    valid = schemas.ObservationBatch(
        observer="o1",
        seq=0,
        t=0.0,
        stamp=1.0,
        ids=np.arange(3),
        positions=np.zeros((3, 2)),
        field_of_view=FOV_LEFT,
    ).to_bytes()
    nan = {"dtype": "<f8", "shape": [2, 2], "data": np.array([[np.nan, 0], [0, 0]]).tobytes()}
    huge = {"dtype": "<f8", "shape": [10**9, 2], "data": b""}
    for payload in (
        np.random.default_rng(0).bytes(200),
        valid[:-9],
        glider_fix_payload := fix_map(),
        observation_map(positions=nan),
        observation_map(positions=huge),
    ):
        observer.put_raw(payload)
    other.put(valid)  # payload of o1 on o2's key
    for payload in (
        b"\xff\xfe",
        glider_fix_payload[:5],
        valid,  # an observation batch on a glider key
        fix_map(position=[float("nan"), 0.5]),
        fix_map(glider="g2"),
    ):
        glider.put_raw(payload)

    # Valid traffic afterwards, one world step at a time (the two keys have a subscriber
    # each, and zenoh delivers to different subscribers in no set order).
    rng = np.random.default_rng(3)
    n = 40
    for step in range(8):
        t = step * 0.25
        observer.observe(t, np.arange(n), rng.random((n, 2)) * [2.0, 1.0])
        glider.fix(t, (1.0, 0.5))
        if step:
            listener.wait_for(lambda s, t=t: s.t == t)  # sets keep coming
    last = listener.received[-1]
    assert last.ids.tolist() == [*range(n), glider_particle_id("g1")]
    assert dict(last.source_stamps).keys() == {"observer/o1", "glider/g1"}

    stats = stop_fusion(fusion, stats_path)
    assert stats["rejected"] == {
        "not_msgpack": 4,
        "wrong_kind": 2,
        "non_finite": 2,
        "too_large": 1,
        "key_mismatch": 2,
    }
    assert stats["accepted"] == 16
    assert stats["received"] == 16 + 11
    assert stats["tracked_particles"] == n + 1
    assert stats["updates_published"] == 7
    fusion.wait_for_line(
        r"rejected message \(not_msgpack, 1 so far\)"
    )  # logged, rate-limited, not raised


def test_an_observer_that_leaves_is_noticed_and_fusion_goes_on(
    router, open_client, start_process, tmp_path, gyre
):
    times, trajectory = gyre
    fusion, stats_path, _session, listener, left, right = fusion_with_two_observers(
        start_process, open_client, router, tmp_path
    )
    for k, (t, positions) in enumerate(zip(times[:5], trajectory[:5], strict=True)):
        observe_both(left, right, float(t), positions)
        if k:
            listener.wait_for(lambda s, t=t: s.t == t)

    right.session.close()  # the process dies: its token goes with its session
    fusion.wait_for_line(r"observer right left")
    ids = np.arange(150)
    for t, positions in zip(times[5:10], trajectory[5:10], strict=True):
        seen = positions[:, 0] <= FOV_LEFT[1]
        left.observe(float(t), ids[seen], positions[seen])
    # With the window of 5, t = 2.5 .. 4.5 would all still wait for "right": they are
    # released because "right" left (every live source has reported).
    last = listener.wait_for(lambda s: s.t == times[9])
    assert dict(last.source_stamps).keys() == {"observer/left"}
    seen = trajectory[9][:, 0] <= FOV_LEFT[1]
    assert last.n_observed == seen.sum() < 150
    assert np.isnan(last.positions[~seen]).all()
    np.testing.assert_array_equal(last.positions[seen], trajectory[9][seen])

    stats = stop_fusion(fusion, stats_path)
    assert stats["updates_published"] == 9
    assert stats["late_dropped"] == 0 and stats["rejected"] == {}
    assert stats["sources"] == {
        "live": ["observer/left"],
        "seen": ["observer/left", "observer/right"],
    }


def test_late_messages_beyond_the_window_are_dropped_and_counted(
    router, open_client, start_process, tmp_path
):
    # No presence tokens: only the window releases snapshots.
    fusion, stats_path = start_fusion(
        start_process, router, tmp_path, "--window", "2", "--min-observed", "5"
    )
    session = open_client(router.endpoint)
    listener = SetsListener(session)
    o1 = Source(open_client, router, "observer", "o1", presence=False, session=session)
    o3 = Source(open_client, router, "observer", "o3", presence=False, session=session)
    rng = np.random.default_rng(5)
    ids = np.arange(20)

    def publish(source, t):
        source.observe(t, ids, rng.random((20, 2)) * [2.0, 1.0])

    for t in range(6):  # window 2: t = 3, 4, 5 stay open, 0 .. 2 are released
        publish(o1, float(t))
    listener.wait_for(lambda s: s.t == 2.0)
    publish(o3, 1.0)  # late: t = 1 is released
    publish(o3, 4.0)  # within the window: merged into t = 4
    publish(o1, 6.0)  # releases t = 3
    publish(o1, 7.0)  # releases t = 4
    sets = listener.wait_for(lambda s: s.t == 4.0)
    assert dict(sets.source_stamps).keys() == {"observer/o1", "observer/o3"}
    assert [s.t for s in listener.received] == [1.0, 2.0, 3.0, 4.0]

    stats = stop_fusion(fusion, stats_path, signal.SIGTERM)
    assert stats["late_dropped"] == 1
    assert stats["rejected"] == {"late": 1}
    assert stats["accepted"] == 9
    assert stats["snapshots_assembled"] == 5 and stats["open_times"] == 3
    fusion.wait_for_line(r"rejected message \(late, 1 so far\): observer/o3 at t=1")


def test_without_a_router_fusion_exits_1_at_once(free_port, caplog):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    started = time.monotonic()
    assert run(parser.parse_args(["-e", tcp_endpoint(free_port)])) == 1
    assert time.monotonic() - started < 5.0
    assert "no zenoh router answers at" in caplog.text
