"""The live pipeline over zenoh: `swarm replay` -> `swarm crowd-live` -> CrowdRegions.

Real processes and a real router on loopback. The replay runs the first 120 s of hotel
at 100 times real time; the crowd service must end with exactly the sets that the same
protocol computes offline from the file (it may skip estimates when behind, never data),
survive malformed input, and exit by itself once the observer has left.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from support import swarm_command

from estimator.crowd import CrowdMonitor, CrowdSettings
from swarm.app.scenario import load as load_scenario
from swarm.app.scenario import plan
from swarm.wire import keys, schemas

END = 120.0
WINDOW = 20


@pytest.mark.integration
def test_replay_to_live_regions_equals_the_offline_protocol(
    router, start_process, open_client, hotel, hotel_dir, tmp_path
):
    out = tmp_path / "live.json"
    crowd = start_process(
        swarm_command(
            "crowd-live", "--id", "t1", "--window", str(WINDOW), "--exit-when-done",
            "--end-grace", "0.5", "--out", str(out), "-e", router.endpoint,
        ),
        ready=r"crowd t1 ready",
        timeout=30.0,
        name="crowd-live",
    )  # fmt: skip
    session = open_client(router.endpoint)
    received: list[schemas.CrowdRegions] = []
    lock = threading.Lock()

    def on_regions(sample) -> None:
        message = schemas.CrowdRegions.from_bytes(sample.payload)
        with lock:
            received.append(message)

    session.declare_subscriber(keys.crowd_regions_key("t1"), on_regions)
    # Bad input first: the service counts it and goes on.
    session.put(keys.observations_key("bad"), b"\xc1 not msgpack")
    replay = start_process(
        swarm_command(
            "replay", "--data", str(hotel_dir), "--id", "cam", "--speed", "100",
            "--end", str(END), "--wait-for", "crowd/t1", "-e", router.endpoint,
        ),
        ready=r"observer cam ready",
        timeout=30.0,
        name="replay",
    )  # fmt: skip
    replay.wait_for_line(r"replay done: \d+ batches", timeout=60.0)
    assert replay.wait(30.0) == 0
    crowd.wait_for_line(r"data ended: exiting", timeout=30.0)
    assert crowd.wait(30.0) == 0

    result = json.loads(out.read_text())
    frames = [f for f in hotel.snapshots() if f[0] < END]
    assert result["stats"]["batches"] == len(frames)
    assert result["stats"]["late"] == 0
    assert result["stats"]["rejected"] == {"not_msgpack": 1}

    settings = CrowdSettings(window=WINDOW)
    monitor = CrowdMonitor(settings, hotel.dt)
    for t, ids, positions in frames:
        monitor.add(t, ids, positions)
    monitor.flush()
    offline = monitor.estimate()
    latest = result["latest"]
    assert latest["t"] == pytest.approx(offline.t)
    assert latest["pedestrians"] == offline.fit.n_pedestrians
    assert {frozenset(s["members"]): s["kind"] for s in latest["sets"]} == {
        frozenset(r.members): r.kind for r in offline.regions
    }

    with lock:
        messages = list(received)
    assert messages, "no CrowdRegions received"
    assert [m.seq for m in messages] == sorted({m.seq for m in messages})
    last = messages[-1]
    assert last.t == pytest.approx(offline.t) and last.source == "t1"
    assert sorted(r.size for r in last.regions) == sorted(len(r.members) for r in offline.regions)
    assert all(m.window_start >= m.t - WINDOW * 4.8 - 1e-6 for m in messages)  # forgetting


def test_hotel_scenario_runs_the_replay_and_the_crowd_service():
    root = Path(__file__).resolve().parents[2]
    scenario = load_scenario(root / "deploy" / "hotel.toml")
    plans = {p.name: p for p in plan(scenario, python="python")}
    assert set(plans) == {"router", "crowd", "observer/hotel-cam"}
    crowd, observer = plans["crowd"].argv, plans["observer/hotel-cam"].argv
    assert crowd[3] == "crowd-live" and "--exit-when-done" in crowd
    assert observer[3] == "replay" and observer[observer.index("--wait-for") + 1] == "crowd/hotel"
    assert plans["crowd"].oneshot and plans["observer/hotel-cam"].oneshot
    # The recording ships with the project, found from the scenario file wherever it runs.
    data = Path(observer[observer.index("--data") + 1])
    assert data == root / "data" / "eth_biwi" / "hotel" and (data / "obsmat.txt").is_file()
    assert scenario.replay is not None and scenario.replay.last_t == pytest.approx(722.4)
    # Its router port is its own among the deploy files.
    port = scenario.router_endpoint.rsplit(":", 1)[1]
    others = [p for p in (root / "deploy").glob("*.toml") if p.name != "hotel.toml"]
    assert others and not [p.name for p in others if f":{port}" in p.read_text()]
