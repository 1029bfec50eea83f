"""Fuzzing running services: every key they subscribe to, bad input first, then valid traffic.

A real router, a real `swarm fusion`, `swarm observer`, `swarm glider` and `swarm boat`.
The test sends hypothesis-generated bad payloads on every key and queryable they listen on:

- ``fleet/observer/<id>/observations`` and ``fleet/glider/<id>/fix`` (the fusion; ids of
  live and unknown sources, payloads of the wrong kind, version, types, NaN and inf,
  declared sizes far beyond the caps, truncated and random bytes, 16 MiB payloads);
- ``fleet/fusion/query`` (the fusion's queryable);
- ``fleet/world/truth`` (the observer and the glider);
- ``fleet/observer/<id>/history`` (the observer's history queryable: bad ``after``);
- ``fleet/boat/<id>/mavlink/in`` (the boat: random bytes, fuzzed MAVLink frames cut
  anywhere, bad CRCs, a megabyte of noise).

Every input is predicted locally with the service's own decoder, so the test knows the
reason each one must be refused for; it then checks, from each service's own counters
(the fusion's stats file, the sensors' and the boat's exit lines), that every bad input was
counted by that reason, that no service's RSS grew beyond a bound while it was flooded,
and that valid traffic afterwards is processed correctly: the test plays the world, the
real observer and glider sense it, the real fusion publishes sets that match the truth
exactly, its queryable answers, the observer's history serves its batches, and a ground
station uploads a mission to the boat and reads it back. Duplicated and late time stamps
close the run. How many inputs were tried is in the pytest summary ("fuzz: inputs tried").
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import Counter

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from support import RunningProcess, swarm_command

from estimator.assembly import Rejected, decode_glider_fix, decode_observations, glider_particle_id
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.app.bench_swarm import read_rss_mb
from swarm.wire import keys, schemas
from swarm.wire.history import parse_after
from swarm.wire.links import Codec
from swarm.wire.mavlink import MissionItem, mavlink

from .strategies import bad_payloads, counted, fuzz_settings, msgpack_values, pack, tried, wire
from .test_decoders import GCS, mavlink_streams

pytestmark = pytest.mark.integration

STARTUP_TIMEOUT = 60.0  # four processes importing numpy, scipy, sklearn and zenoh at once
WAIT = 30.0
RSS_BOUND_MB = 100.0  # growth over the baseline while flooded (16 MiB payloads included)
N_PARTICLES = 30
STEPS = 6
BIG = schemas.MAX_PAYLOAD_BYTES + 1


class RssWatch(threading.Thread):
    """Samples the RSS of some processes every 50 ms until stopped."""

    def __init__(self, processes: dict[str, RunningProcess]):
        super().__init__(daemon=True, name="rss watch")
        self.pids = {name: p.pid for name, p in processes.items()}
        self.baseline = {name: read_rss_mb(pid) or 0.0 for name, pid in self.pids.items()}
        self.peak = dict(self.baseline)
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.05):
            for name, pid in self.pids.items():
                rss = read_rss_mb(pid)
                if rss is not None:
                    self.peak[name] = max(self.peak[name], rss)

    def stop(self) -> dict[str, float]:
        self._halt.set()
        self.join(5.0)
        return {name: self.peak[name] - self.baseline[name] for name in self.pids}


def put_blocking(session, key: str):
    import zenoh

    publisher = session.declare_publisher(
        key,
        encoding=schemas.ENCODING,
        congestion_control=zenoh.CongestionControl.BLOCK,  # every input must arrive
        reliability=zenoh.Reliability.RELIABLE,
    )
    matched = threading.Event()
    listener = publisher.declare_matching_listener(lambda m: m.matching and matched.set())
    assert publisher.matching_status.matching or matched.wait(WAIT), f"nobody hears {key}"
    listener.undeclare()
    return publisher


def exit_line(process: RunningProcess, pattern: str) -> re.Match[str]:
    code = process.stop()
    assert code == 0, f"{process.name} exited with {code}; output:\n{process.output[-4000:]}"
    match = re.search(pattern, process.output, re.MULTILINE)
    assert match, f"no line matching {pattern!r} in:\n{process.output[-4000:]}"
    return match


def counts_of(text: str) -> Counter[str]:
    """The ``{'reason': n, ...}`` a service printed at exit."""
    return Counter({k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", text)})


class Expected:
    """What the services must have counted, predicted with their own decoders."""

    def __init__(self) -> None:
        self.fusion: Counter[str] = Counter()  # by REJECT_REASONS
        self.queries_refused = 0
        self.truths = 0  # bad truths sent (the observer and the glider refuse each)
        self.history_refused = 0
        self.boat = Codec(1, 1)  # fed exactly what the boat is sent, in the same order
        self.boat_bytes = 0

    def observation(self, key: str, payload: bytes) -> bool:
        try:
            decode_observations(key, payload)
        except Rejected as exc:
            self.fusion[exc.reason] += 1
            return True
        return False

    def fix(self, key: str, payload: bytes) -> bool:
        try:
            decode_glider_fix(key, payload)
        except Rejected as exc:
            self.fusion[exc.reason] += 1
            return True
        return False


def start_services(start_process, router, tmp_path):
    ep = ("-e", router.endpoint, "--no-shm")
    stats = tmp_path / "fusion.json"
    procs = {
        "fusion": start_process(
            swarm_command(
                "fusion", *ep, "--out", str(stats), "--status-every", "0.2",
                "--min-observed", "3", "--n-features", "20",
            ),
            name="fusion",
        ),
        "observer": start_process(
            swarm_command("observer", "--id", "o1", "--fov", "0", "2", "0", "1", *ep),
            name="observer",
        ),
        "glider": start_process(
            swarm_command("glider", "--id", "g1", "--flow", "double_gyre",
                          "--start", "0.5", "0.5", *ep),
            name="glider",
        ),
        "boat": start_process(swarm_command("boat", "--id", "1", *ep), name="boat"),
    }  # fmt: skip
    for name, pattern in (
        ("fusion", "fusion ready"),
        ("observer", "observer o1 ready"),
        ("glider", "glider g1 ready"),
        ("boat", "boat 1 ready"),
    ):
        procs[name].wait_for_line(pattern, STARTUP_TIMEOUT)
    return procs, stats


def wait_output(process: RunningProcess, *texts: str, timeout: float = WAIT) -> None:
    """Wait until every text has appeared in the output (lines already read included)."""
    with process._cond:  # the reader thread notifies on every line
        ok = process._cond.wait_for(lambda: all(t in "".join(process._lines) for t in texts),
                                    timeout)  # fmt: skip
    assert ok, f"{process.name}: no {texts} within {timeout} s:\n{process.output[-3000:]}"


def upload_when_free(station, items, timeout: float = WAIT) -> int:
    """Upload ``items``; while a fuzzed upload from another system holds the boat (ours is
    denied until the vehicle gives that one up, after (max_retries + 1) x item_timeout =
    16 s without items), ask again every 0.5 s."""
    from planner.ground import MissionRejected

    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while True:
        try:
            return station.upload(items)
        except MissionRejected as exc:
            if exc.result != mavlink.MAV_MISSION_DENIED or time.monotonic() > deadline:
                raise
        pause.wait(0.5)


def big_inputs(rng: np.random.Generator) -> list[bytes]:
    """Payloads of several MiB: over the cap, or under it and declaring far too much."""
    obj = wire("observation_batch")
    obj["positions"] = {"dtype": "<f8", "shape": [199_999, 2], "data": rng.bytes(8 * 2 * 199_990)}
    return [rng.bytes(BIG), pack(obj), b"\x92" + rng.bytes(4 * 2**20)]


def test_services_count_every_bad_input_and_then_process_valid_traffic(
    router, open_client, start_process, tmp_path
):
    import zenoh

    from planner.ground import GroundStation
    from planner.links import ZenohLink

    procs, stats_path = start_services(start_process, router, tmp_path)
    fusion, observer, glider, boat = (procs[n] for n in ("fusion", "observer", "glider", "boat"))
    wait_output(fusion, "observer o1 joined", "glider g1 joined")
    session = open_client(router.endpoint)
    truth_pub = put_blocking(session, keys.WORLD_TRUTH_KEY)
    obs_keys = [keys.observations_key("o1"), keys.observations_key("unknown-observer")]
    fix_keys = [keys.glider_fix_key("g1"), keys.glider_fix_key("unknown-glider")]
    obs_pubs = {k: put_blocking(session, k) for k in obs_keys}
    fix_pubs = {k: put_blocking(session, k) for k in fix_keys}
    boat_pub = put_blocking(session, keys.boat_mavlink_in_key("1"))
    history_key = keys.observer_history_key("o1")
    expected = Expected()
    watch = RssWatch(procs)
    watch.start()

    def send_truth(payload: bytes) -> None:
        with pytest.raises(schemas.SchemaError):
            schemas.WorldTruth.from_bytes(payload)
        truth_pub.put(payload)
        expected.truths += 1

    def send_boat(payload: bytes) -> None:
        expected.boat.decode_sample(payload)  # one zenoh sample, as the boat reads it
        expected.boat_bytes += len(payload)
        boat_pub.put(payload)

    def query_fusion(payload: bytes) -> None:
        replies = list(session.get(keys.FUSION_QUERY_KEY, payload=payload, timeout=WAIT))
        assert len(replies) == 1 and replies[0].err is not None, replies
        expected.queries_refused += 1

    # Big inputs first: the memory bound is about these.
    rng = np.random.default_rng(0)
    bigs = big_inputs(rng)
    for payload in bigs:
        for key, pub in obs_pubs.items():
            assert expected.observation(key, payload)
            pub.put(payload)
        assert expected.fix(fix_keys[0], payload)
        fix_pubs[fix_keys[0]].put(payload)
        send_truth(payload)
        query_fusion(payload)
    send_boat(rng.bytes(2**20))
    big = 5 * len(bigs) + 1  # each on 2 observation keys, a fix key, the truth, a query
    tried("services", big)
    tried("services: big payloads", big)

    # Then hypothesis: one bad input per example, on a key drawn each time.
    def alive() -> None:
        for name, process in procs.items():
            assert process.returncode is None, f"{name} died:\n{process.output[-4000:]}"

    @counted("services", 250)
    @fuzz_settings(250)
    @given(data=st.data())
    def send_bad(data):
        target = data.draw(st.sampled_from(["obs", "fix", "truth", "query", "history", "boat"]))
        any_kind = st.sampled_from(sorted(schemas.MESSAGES))
        if target == "obs":
            key = data.draw(st.sampled_from(obs_keys))
            kind = data.draw(st.sampled_from(["observation_batch"] * 3) | any_kind)
            payload = data.draw(bad_payloads(kind))
            assume(expected.observation(key, payload))  # a refusal: its reason is counted
            obs_pubs[key].put(payload)
        elif target == "fix":
            key = data.draw(st.sampled_from(fix_keys))
            payload = data.draw(bad_payloads(data.draw(st.just("glider_fix") | any_kind)))
            assume(expected.fix(key, payload))
            fix_pubs[key].put(payload)
        elif target == "truth":
            payload = data.draw(bad_payloads(data.draw(st.just("world_truth") | any_kind)))
            try:
                schemas.WorldTruth.from_bytes(payload)
            except schemas.SchemaError:
                send_truth(payload)
            else:
                assume(False)
        elif target == "query":
            payload = data.draw(bad_payloads("sets_query") | msgpack_values.map(pack))
            assume(payload)  # an empty payload is the plain query "the latest sets"
            try:
                schemas.SetsQuery.from_bytes(payload)
            except schemas.SchemaError:
                query_fusion(payload)
            else:
                assume(False)
        elif target == "history":
            value = data.draw(st.text("0123456789.e-+nainfx _", min_size=1, max_size=12))
            try:
                parse_after(value)
            except ValueError:
                replies = list(session.get(f"{history_key}?after={value}", timeout=WAIT))
                assert [r.err is not None for r in replies] == [True], replies
                expected.history_refused += 1
            else:
                # A valid time: answered (nothing kept yet).
                assert not [r for r in session.get(f"{history_key}?after={value}", timeout=WAIT)
                            if r.err is not None]  # fmt: skip
        else:
            chunks = data.draw(mavlink_streams() | st.lists(st.binary(max_size=300), max_size=3))
            assume(chunks)
            for chunk in chunks:
                send_boat(chunk)
        tried("services")
        tried(f"services: {target}")
        alive()

    send_bad()
    # Clean MAVLink state: whatever partial frame the noise left is completed and refused.
    send_boat(bytes(300))
    alive()
    assert sum(expected.fusion.values()) > 50 and expected.truths >= 5  # every key had its share
    total = sum(expected.fusion.values())
    fusion.wait_for_line(rf"rejected={total} ", WAIT)  # all of them in, none more
    growth = watch.stop()
    for name, grew in growth.items():
        assert grew < RSS_BOUND_MB, f"{name} grew {grew:.0f} MiB while flooded ({growth})"

    # ------------------------------------------------------------------ valid traffic
    flow = DoubleGyre()
    x0 = uniform_particles(flow, N_PARTICLES, np.random.default_rng(3))
    times = np.arange(STEPS + 1) * 0.1
    trajectory = advect(flow, x0, times)
    received: list[schemas.CoherentSets] = []
    got_sets = threading.Condition()

    def on_sets(sample) -> None:
        with got_sets:
            received.append(schemas.CoherentSets.from_bytes(sample.payload))
            got_sets.notify_all()

    sensed: list[tuple[str, float]] = []

    def on_sensed(sample) -> None:
        message = schemas.decode(
            "glider_fix" if "glider" in str(sample.key_expr) else "observation_batch",
            sample.payload,
        )
        with got_sets:
            sensed.append((str(sample.key_expr), message.t))
            got_sets.notify_all()

    subscribers = [
        session.declare_subscriber(keys.FUSION_SETS_KEY, on_sets),
        session.declare_subscriber(keys.observations_key("o1"), on_sensed),
        session.declare_subscriber(keys.glider_fix_key("g1"), on_sensed),
    ]
    for step, (t, positions) in enumerate(zip(times, trajectory, strict=True)):
        truth = schemas.WorldTruth(t=float(t), step=step, ids=np.arange(N_PARTICLES),
                                   positions=positions)  # fmt: skip
        truth_pub.put(truth.to_bytes())
        # One world step at a time, as the world paces them: the observer and the glider
        # report it, then (after the reference) the fusion publishes its sets.
        with got_sets:
            assert got_sets.wait_for(
                lambda t=t, step=step: (
                    sum(u == t for _, u in sensed) == 2
                    and (step == 0 or any(s.t == t for s in received))
                ),
                WAIT,
            ), f"t={t}: sensed {sensed}, sets {[s.t for s in received]}\n{fusion.output[-3000:]}"
    last = received[-1]
    assert last.t == times[-1] and last.step == STEPS + 1
    assert last.ids.tolist() == [*range(N_PARTICLES), glider_particle_id("g1")]
    assert last.n_observed == N_PARTICLES + 1
    np.testing.assert_array_equal(last.positions[:N_PARTICLES], trajectory[-1])
    assert dict(last.source_stamps).keys() == {"observer/o1", "glider/g1"}
    for subscriber in subscribers:
        subscriber.undeclare()

    # The queryable answers a valid query with the latest sets and a label per point.
    replies = list(
        session.get(keys.FUSION_QUERY_KEY, payload=schemas.SetsQuery(points=x0[:5]).to_bytes(),
                    timeout=WAIT)
    )  # fmt: skip
    reply = schemas.SetsReply.from_bytes(replies[0].ok.payload)
    assert reply.sets == last and reply.labels.shape == (5,)
    # The observer's history serves the batches it published after t = 0 (one reply per
    # batch, all on one key: no consolidation).
    history = [
        schemas.ObservationBatch.from_bytes(r.ok.payload)
        for r in session.get(
            f"{history_key}?after=0", timeout=WAIT, consolidation=zenoh.ConsolidationMode.NONE
        )
        if r.ok is not None
    ]
    assert [b.t for b in history] == times[1:].tolist()
    # The boat takes a mission from a ground station and gives it back.
    items = [
        MissionItem(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_WAYPOINT, x=1.0, y=2.0),
        MissionItem(1, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_LOITER_TIME,
                    (5.0, 0.0, 0.0, 0.0), x=2.0, y=3.0),
    ]  # fmt: skip
    link = ZenohLink(session, "1", *GCS)
    try:
        station = GroundStation(link, target_system=1, timeout=1.0, retries=10)
        assert upload_when_free(station, items) == 2
        back = station.download()
        assert len(back) == 2 and all(a.close_to(b) for a, b in zip(items, back, strict=True))
    finally:
        link.close()

    # Duplicated and late time stamps, from the live observer's key.
    def batch(t: float) -> bytes:
        return schemas.ObservationBatch(
            observer="o1", seq=0, t=t, stamp=time.time(), ids=np.arange(3),
            positions=x0[:3], field_of_view=(0.0, 2.0, 0.0, 1.0),
        ).to_bytes()  # fmt: skip

    o1 = obs_pubs[obs_keys[0]]
    o1.put(batch(0.0))  # released long ago: late
    # A new time, open until the glider reports it (near the fused time: one far ahead
    # would be held aside, swarm.wire.admission), then the same source again: duplicate.
    o1.put(batch(1.0))
    o1.put(batch(1.0))
    fusion.wait_for_line(rf"rejected={total + 2} ", WAIT)

    # ------------------------------------------------------------------ the counters
    code = fusion.stop()
    assert code == 0, f"fusion exited with {code}:\n{fusion.output[-4000:]}"
    stats = json.loads(stats_path.read_text())
    assert stats["rejected"] == dict(expected.fusion + Counter(late=1, duplicate=1))
    assert stats["queries"] == {"answered": 1, "refused": expected.queries_refused}
    assert stats["accepted"] == 2 * (STEPS + 1) + 1
    assert stats["updates_published"] == STEPS
    assert stats["estimator_errors"] == 0 and stats["unprocessed_at_exit"] == 0

    m = exit_line(observer, r"observer o1 stopped: (\d+) batches published, (\d+) truths "
                            r"received, rejected (.*)$")  # fmt: skip
    rejected = counts_of(m.group(3))
    assert int(m.group(1)) == STEPS + 1 and int(m.group(2)) == expected.truths + STEPS + 1
    assert rejected["malformed"] + rejected["queue_full"] == expected.truths, rejected
    assert observer.output.count("refused a history query") == expected.history_refused

    m = exit_line(glider, r"glider g1 stopped: (\d+) fixes published, (\d+) truths received "
                          r"\((\d+) superseded\), rejected (.*)$")  # fmt: skip
    assert int(m.group(1)) == STEPS + 1 and int(m.group(2)) == expected.truths + STEPS + 1
    assert counts_of(m.group(4))["malformed"] + int(m.group(3)) == expected.truths

    m = exit_line(boat, r"boat 1 stopped .* (\d+) uploads; bad frames (\d+); rejected (.*)$")
    assert int(m.group(1)) >= 1
    assert int(m.group(2)) == expected.boat.bad_frames > 0
