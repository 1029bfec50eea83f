"""Recording and replay with real processes over loopback, read with the real `mcap` reader.

`swarm up deploy/small.toml --record R.mcap` writes a channel for every key the run used
and every sets message the fusion published; `swarm play R.mcap` of the observers' and
the glider's keys (their presence tokens come with them) into a fresh `swarm fusion` with
the scenario's flags gives the live run's final sets (ARI 1.0, the same eigenvalues), read
back with `swarm get fleet/fusion/query`; a SIGKILLed `swarm record` leaves a file that
holds everything but its open chunk and still plays; `swarm echo` prints decoded sets of
a running scenario; bad input is refused in one line with exit code 2.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from sklearn.metrics import adjusted_rand_score
from support import REPO_ROOT, RunningProcess, pick_free_port, swarm_command, tcp_endpoint

from swarm.app import play
from swarm.app import scenario as scenario_mod
from swarm.wire import recording, schemas

pytestmark = pytest.mark.integration

SMALL = REPO_ROOT / "deploy" / "small.toml"
RUN_TIMEOUT = 120.0
# Replay speed of the equality test; REPLAY_SPEED=10 pytest ... measures another
# (docs/recording.md: equal at 1x and 10x; at 100x the fusion's window decides).
SPEED = os.environ.get("REPLAY_SPEED", "1")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, dict]:
    """The small scenario run once with --record: (the recording, the run's summary)."""
    folder = tmp_path_factory.mktemp("record")
    out, summary = folder / "R.mcap", folder / "small.json"
    endpoint = tcp_endpoint(pick_free_port())
    argv = swarm_command("up", str(SMALL), "--router", endpoint, "--record", str(out))
    up = RunningProcess([*argv, "--out", str(summary)], name="swarm up --record")
    assert up.wait(RUN_TIMEOUT) == 0, up.output[-4000:]
    return out, json.loads(summary.read_text())


def _sets(path: Path) -> list[schemas.CoherentSets]:
    with open(path, "rb") as f:
        messages = make_reader(f).iter_messages(topics=["fleet/fusion/sets"])
        return [schemas.CoherentSets.from_bytes(m.data) for _, _, m in messages]


def test_up_record_has_a_channel_for_every_key_and_every_sets_message(recorded):
    path, summary = recorded
    scenario = scenario_mod.load(SMALL)
    with open(path, "rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
    assert info is not None, "the recorder did not finish the file"
    channels = {c.topic: c for c in info.channels.values()}
    observers = [o.id for o in scenario.observers]
    data = {"fleet/world/truth", "fleet/fusion/sets", "fleet/glider/g1/fix"}
    data |= {f"fleet/observer/{o}/observations" for o in observers}
    presence = {f"fleet/presence/{who}" for who in ("router/router", "world/world",
                "fusion/fusion", "glider/g1", *(f"observer/{o}" for o in observers))}  # fmt: skip
    assert set(channels) == data | presence
    for topic, channel in channels.items():
        schema = info.schemas[channel.schema_id]
        assert channel.message_encoding == "msgpack" and schema.encoding == "jsonschema", topic
        assert schema.name == recording.key_info(topic, presence=topic in presence).schema_name
        assert info.statistics.channel_message_counts[channel.id] > 0, topic
    sets = _sets(path)
    assert len(sets) == summary["fusion"]["updates_published"] > 0
    assert sets[-1].t == pytest.approx(summary["fusion"]["final_sets"]["t"])
    steps = scenario.world.steps + 1  # the world publishes step 0 too
    counts = info.statistics.channel_message_counts
    assert counts[channels["fleet/world/truth"].id] == steps
    # Stopped after the services: it saw each one go (its token history gives the joins).
    events: dict[str, list[bool]] = {t: [] for t in presence}
    for item in play.read_recording(path, play.ReadReport()):
        if item.presence:
            events[item.key].append(recording.presence_alive(item.payload))
    assert events.pop("fleet/presence/router/router") == [True]  # stopped after the recorder
    assert all(e == [True, False] for e in events.values()), events
    recorder = next(p for p in summary["processes"] if p["name"] == "recorder")
    assert recorder["ok"] and recorder["exit_code"] == 0
    stats = info.statistics
    print(f"\nrecording: {path.stat().st_size} bytes, {stats.message_count} messages on "
          f"{len(channels)} channels, {len(sets)} sets, {stats.chunk_count} chunks")  # fmt: skip


def test_up_record_in_a_secure_scenario_reads_with_the_monitors_certificate(tmp_path):
    """Mutual TLS and access control: the recorder is let in as the monitor, which may read
    everything, and records every key as over tcp."""
    out = tmp_path / "secure.mcap"
    endpoint = f"tls/localhost:{pick_free_port()}"
    argv = swarm_command("up", str(REPO_ROOT / "deploy" / "secure.toml"), "--router", endpoint,
                         "--certs", str(tmp_path / "certs"), "--record", str(out))  # fmt: skip
    up = RunningProcess(argv, name="swarm up secure --record")
    assert up.wait(RUN_TIMEOUT) == 0, up.output[-4000:]
    with open(out, "rb") as f:
        info = make_reader(f).get_summary()
    assert info is not None
    topics = {c.topic for c in info.channels.values()}
    assert {"fleet/fusion/sets", "fleet/world/truth", "fleet/presence/fusion/fusion"} <= topics
    assert any(t.endswith("/observations") for t in topics)


def _query_sets(endpoint: str) -> schemas.CoherentSets | None:
    got = RunningProcess(swarm_command("get", "fleet/fusion/query", "--json", "-e", endpoint))
    assert got.wait(30.0) == 0, got.output
    line = next(x for x in got.output.splitlines() if x.startswith("{"))
    sets = json.loads(line)["message"]["sets"]
    return None if sets is None else sets


def test_play_into_a_fresh_fusion_gives_the_live_final_sets(recorded, router):
    path, _ = recorded
    live = _sets(path)[-1]
    scenario = scenario_mod.load(SMALL).with_router(router.endpoint)
    fusion_plan = next(p for p in scenario_mod.plan(scenario) if p.role == "fusion")
    fusion = RunningProcess(list(fusion_plan.argv), name="fresh fusion")
    try:
        fusion.wait_for_line(r"fusion ready", 60.0)
        argv = swarm_command(
            "play", str(path), "--speed", SPEED, "--keys", "fleet/observer/**", "fleet/glider/**"
        )
        player = RunningProcess([*argv, "-e", router.endpoint], name="swarm play")
        assert player.wait(60.0) == 0, player.output
        assert "play done" in player.output
        deadline = time.monotonic() + 60.0
        while (replayed := _query_sets(router.endpoint)) is None or replayed["t"] < live.t:
            assert time.monotonic() < deadline, (
                f"replayed fusion stuck at t={replayed and replayed['t']} (live: {live.t}); "
                f"fusion:\n{fusion.output[-4000:]}\nplayer:\n{player.output[-2000:]}"
            )
            time.sleep(0.2)
        labelled = RunningProcess(swarm_command(
            "get", "fleet/fusion/query", "--point", "0.5", "0.5", "--point", "1.5", "0.5",
            "--probabilities", "-e", router.endpoint,
        ))  # fmt: skip
        assert labelled.wait(30.0) == 0, labelled.output
    finally:
        assert fusion.stop(timeout=30.0) == 0, fusion.output
    line = next(x for x in labelled.output.splitlines() if x.startswith("fleet/fusion/query: "))
    assert "sets_reply sets={coherent_sets t=4 " in line and " labels=[" in line, line
    assert " probabilities=" in line, line
    assert replayed["t"] == live.t and replayed["step"] == live.step
    assert replayed["ids"] == live.ids.tolist()
    assert adjusted_rand_score(live.labels, replayed["labels"]) == 1.0
    np.testing.assert_allclose(replayed["eigenvalues"], live.eigenvalues, rtol=1e-12)
    print(f"\nreplay at {SPEED}x: final t={live.t:g} step={live.step}: ARI 1.0, "
          f"eigenvalues {live.eigenvalues}")  # fmt: skip


def test_a_killed_recorder_loses_at_most_its_open_chunk(router, tmp_path, open_client):
    out = tmp_path / "killed.mcap"
    argv = swarm_command("record", "--out", str(out), "--chunk-seconds", "0.2", "fleet/**")
    recorder = RunningProcess([*argv, "-e", router.endpoint], name="swarm record")
    recorder.wait_for_line(r"recorder ready", 30.0)
    session = open_client(router.endpoint)
    publisher = session.declare_publisher("fleet/glider/g1/fix", encoding=schemas.ENCODING)
    time.sleep(0.5)  # the subscription reaches the publisher's session (no sample to wait on)

    def fix(seq: int) -> bytes:
        return schemas.GliderFix(glider="g1", seq=seq, t=0.1 * seq, stamp=time.time(),
                                 position=(0.5, 0.5), velocity=(0.0, 0.0)).to_bytes()  # fmt: skip

    for seq in range(100):
        publisher.put(fix(seq))
        time.sleep(0.005)
    time.sleep(0.6)  # older than a chunk may be: on disk now
    for seq in range(100, 120):
        publisher.put(fix(seq))
    recorder.kill()
    report = play.ReadReport()
    items = [i for i in play.read_recording(out, report) if i.key == "fleet/glider/g1/fix"]
    got = [schemas.GliderFix.from_bytes(i.payload).seq for i in items]
    assert report.truncated is not None  # no footer: it was killed
    assert got[:100] == list(range(100)), got
    assert got == list(range(len(got))) and len(got) <= 120
    print(f"\nkilled recorder: {len(got)} of 120 fixes on disk ({out.stat().st_size} bytes)")
    player = RunningProcess(
        swarm_command("play", str(out), "--speed", "20", "--linger", "0", "-e", router.endpoint)
    )
    assert player.wait(30.0) == 0, player.output
    assert "ends early" in player.output and "play done" in player.output


def test_echo_prints_decoded_sets_of_a_running_scenario(tmp_path):
    endpoint = tcp_endpoint(pick_free_port())
    up = RunningProcess(swarm_command("up", str(SMALL), "--router", endpoint), name="swarm up")
    up.wait_for_line(r"router ready", 60.0)
    text = RunningProcess(
        swarm_command("echo", "fleet/fusion/sets", "--count", "2", "-e", endpoint)
    )
    as_json = RunningProcess(
        swarm_command("echo", "fleet/fusion/sets", "--json", "--count", "1", "-e", endpoint)
    )
    tokens = RunningProcess(
        swarm_command("echo", "fleet/presence/**", "--count", "3", "-e", endpoint)
    )
    assert text.wait(RUN_TIMEOUT) == 0, text.output
    assert as_json.wait(RUN_TIMEOUT) == 0, as_json.output
    assert tokens.wait(RUN_TIMEOUT) == 0, tokens.output
    assert up.wait(RUN_TIMEOUT) == 0, up.output[-3000:]
    alive = [x for x in tokens.output.splitlines() if x.endswith(": alive")]
    assert len(alive) == 3 and all(x.startswith("fleet/presence/") for x in alive), tokens.output
    lines = [x for x in text.output.splitlines() if x.startswith("fleet/fusion/sets: ")]
    assert len(lines) == 2, text.output
    assert all("coherent_sets t=" in x and " labels=[" in x and "n_sets=3" in x for x in lines)
    obj = json.loads(next(x for x in as_json.output.splitlines() if x.startswith("{")))
    message = obj["message"]
    assert obj["key"] == "fleet/fusion/sets" and message["kind"] == "coherent_sets"
    assert len(message["labels"]) == len(message["ids"]) > 0 and message["n_sets"] == 3


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["play", "{notmcap}"], "is not an MCAP file"),
        (["play", "{missing}"], "cannot read"),
        (["echo", "fleet/fusion/set"], "matches no key of the swarm"),
        (["get", "fleet/nowhere"], "matches no key of the swarm"),
        (["get", "fleet/fusion/query", "--probabilities"], "--probabilities needs at least one"),
        (["record", "--out", "{tmp}/r.txt"], "an MCAP file is named FILE.mcap"),
        (["up", str(SMALL), "--record", "{tmp}/r.txt"], "an MCAP file is named FILE.mcap"),
        (["play", "{notmcap}", "--speed", "0"], "--speed must be a positive number"),
    ],
)
def test_bad_input_is_one_line_naming_it(tmp_path, args, says):
    notmcap = tmp_path / "notes.mcap"
    notmcap.write_text("hello")
    names = {"notmcap": notmcap, "missing": tmp_path / "none.mcap", "tmp": tmp_path}
    argv = [a.format(**names) for a in args]
    process = RunningProcess(swarm_command(*argv, "-e", "tcp/127.0.0.1:9") if args[0] != "up"
                             else swarm_command(*argv))  # fmt: skip
    code = process.wait(30.0)
    errors = [x for x in process.output.splitlines() if " ERROR " in x]
    assert len(errors) == 1 and says in errors[0], process.output
    assert code == (1 if "cannot read" in says else 2)
