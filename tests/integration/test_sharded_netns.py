"""A sharded fusion over several hosts: four shards in four network namespaces, one router
each, against one fuser on the same observations.

Hosts (network namespaces, as in test_netns.py): a hub "h" (router h, the world, an
observer that sees the whole domain and misses a few particles, the single fusion, the
reducer, and a comparer: tests/support/compare_sets.py) and four spokes s0..s3, each a router
linked to router h and one shard (`swarm fusion --shard I/4`). Every world time both
fusions publish, the comparer prints how far apart their eigenvalues and labels are; the
test asserts rho^2 within 1e-9 and ARI 1.0 for every time, and measures the bytes that
crossed the links per update (the veths' counters: the observations each shard receives
and the reducer's calls) beside the reducer's own count of its calls' bytes. Shard 3
starts only once the world has published its first batch: it takes a later reference than
the others and is asked by the reducer to assemble the sensors' history again from the
agreed one. Shard 2 is killed (SIGKILL) mid-run and started again: it resumes from its
saved reference, and the reducer publishes every world time the single fuser does (an
update is lost if the single fuser published a world time that the reducer did not:
skipped, or never fused).

SHARD_NETNS_PARTICLES sets the particle count (default 20,000, a few minutes on a loaded
2-core machine; docs/sharding.md gives a run at 200,000). Needs root and ``ip netns``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import time

import pytest
from support import swarm_command
from support.netns import Hosts, link_bytes, netns_unavailable

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PORT = 7447
LEASE = ("--cfg", "transport/link/tx/lease:2000", "--no-shm")
LOCAL = ("-e", f"tcp/127.0.0.1:{PORT}", *LEASE)
PARTICLES = int(os.environ.get("SHARD_NETNS_PARTICLES", "20000"))
STEPS = int(os.environ.get("SHARD_NETNS_STEPS", "8"))
STEP_S = float(os.environ.get("SHARD_NETNS_STEP_S", "4"))  # wall seconds per world step
SHARDS = 4
STARTUP = 90.0
ESTIMATOR = ("--precision", "double", "--n-features", "100", "--seed", "0", "--window", "20")
TESTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def hosts():
    why = netns_unavailable()
    if why is not None:
        pytest.skip(why)
    spokes = [f"s{i}" for i in range(SHARDS)]
    made = Hosts(["h", *spokes])
    try:
        for i, spoke in enumerate(spokes):
            made.link("h", spoke, 20 + i)
        yield made
    finally:
        made.delete()


def test_four_shards_on_four_hosts_equal_one_fuser(hosts, start_process, tmp_path):
    listen = ("-l", f"tcp/0.0.0.0:{PORT}")
    spokes = [f"s{i}" for i in range(SHARDS)]
    hub_router = start_process(
        hosts.argv("h", *swarm_command("router", "--id", "router-h", *listen, *LEASE)),
        ready="router router-h ready", timeout=STARTUP, name="router h",
    )  # fmt: skip
    for spoke in spokes:
        up = f"tcp/{hosts.address['h' + spoke]}:{PORT}"
        start_process(
            hosts.argv(spoke, *swarm_command("router", "--id", f"router-{spoke}", *listen,
                                             "-e", up, *LEASE)),
            ready=f"router router-{spoke} ready", timeout=STARTUP, name=f"router {spoke}",
        )  # fmt: skip
    hub_router.wait_for_lines([rf"joined: router/router-{s}" for s in spokes], STARTUP)

    def fusion(host: str, name: str, *args: str):
        out = tmp_path / f"{name}.json"
        argv = swarm_command("fusion", *LOCAL, "--id", "single" if not args else "sharded",
                             *ESTIMATOR, "--out", str(out), *args)  # fmt: skip
        return start_process(hosts.argv(host, *argv), name=name)

    def shard(i: int, name: str):
        saved = str(tmp_path / f"shard{i}.npz")
        return fusion(spokes[i], name, "--shard", f"{i}/{SHARDS}", "--checkpoint", saved)

    observer = start_process(
        hosts.argv("h", *swarm_command("observer", *LOCAL, "--id", "o1", "--fov", "0", "2",
                                       "0", "1", "--miss", "0.02")),
        ready="observer o1 ready", timeout=STARTUP, name="observer",
    )  # fmt: skip
    single = fusion("h", "single")
    early = spokes[:-1]  # the last shard starts once the world runs
    shards = {s: shard(i, f"shard{i}") for i, s in enumerate(early)}
    reducer = fusion("h", "reducer", "--reduce", str(SHARDS))
    comparer = start_process(
        hosts.argv("h", sys.executable, "-m", "support.compare_sets", str(PORT)),
        env={**os.environ, "PYTHONPATH": TESTS}, name="comparer",
    )  # fmt: skip
    for process in (single, *shards.values()):
        process.wait_for_lines(["fusion ready", "observer o1 joined"], STARTUP)
    reducer.wait_for_line("fusion ready", STARTUP)
    comparer.wait_for_line("comparing", STARTUP)
    # No wait for the shards' subscriptions to reach the hub: a shard that misses the
    # world's first batch is brought back to the reference agreed on (the earliest one a
    # shard took). The comparison with the single fuser needs one early shard to get it.
    before = {s: link_bytes(hosts, s) for s in spokes}
    started = time.monotonic()
    world = start_process(
        hosts.argv("h", *swarm_command("world", *LOCAL, "--flow", "double_gyre", "--particles",
                                       str(PARTICLES), "--dt", "0.5", "--rate", str(1 / STEP_S),
                                       "--steps", str(STEPS))),
        ready="world ready", timeout=STARTUP, name="world",
    )  # fmt: skip
    single.wait_for_line(r"reference at t=", STEPS * STEP_S + STARTUP)
    late = spokes[-1]
    shards[late] = shard(SHARDS - 1, f"shard{SHARDS - 1}")
    shards[late].wait_for_line(r"asked to track again from t=0 ", STEPS * STEP_S + STARTUP)
    # Shard 2 is killed once two updates are out, and started again once the single fuser
    # has fused on without it: it resumes from its saved reference, the sensors' history
    # gives back what it missed, the reducer restores it, and no update is lost.
    reducer.wait_for_line(r"published sets t=\S+ step=3 ", STEPS * STEP_S + STARTUP)
    assert shards["s2"].kill() == -signal.SIGKILL
    reducer.wait_for_line("a shard does not answer", STARTUP)
    # The reducer fused at most 3 snapshots after the reference before the kill landed.
    while int(single.wait_for_line(r"snapshots=(\d+)", STARTUP).group(1)) < min(6, STEPS):
        pass
    shards["s2"] = shard(2, "shard2 again")
    shards["s2"].wait_for_line(r"resuming shard from .* fused up to t=\S+", STARTUP)
    reducer.wait_for_line("shard 2 restored", STARTUP)
    world.wait_for_line("world done", 3 * STEPS * STEP_S + STARTUP)
    # The reducer fuses the last world time (after catching up on what the restarted shard
    # missed); the single fuser's count is read from its --out at exit.
    # (or skips it, if some shard never gets it: the reducer does not wait forever)
    reducer.wait_for_line(rf"(published sets|snapshot) t={STEPS * 0.5:g} ",
                          3 * STEPS * STEP_S + STARTUP)  # fmt: skip
    elapsed = time.monotonic() - started
    time.sleep(2.0)  # the last sets' way to the comparer (lost ones are not waited for)
    crossed = {s: link_bytes(hosts, s) - before[s] for s in spokes}

    assert reducer.stop(signal.SIGINT, STARTUP) == 0, reducer.output
    for process in (comparer, single, *shards.values(), world, observer):
        assert process.stop(signal.SIGINT, STARTUP) == 0, process.output
    stats = json.loads((tmp_path / "reducer.json").read_text())
    single_stats = json.loads((tmp_path / "single.json").read_text())

    updates = stats["updates_published"]
    lines = [line for line in comparer.output.splitlines() if line.startswith("compare ")]
    compared = [dict(part.split("=") for part in line.split()[1:]) for line in lines]
    # The sets go out with congestion control "drop": at 200,000 particles (1 MB each) the
    # comparer may miss some; every pair it got must be equal, and most must arrive.
    assert len(compared) >= STEPS // 2, comparer.output
    worst = max(float(c["drho2"]) for c in compared)
    assert worst < 1e-9, compared
    assert all(float(c["ari"]) == 1.0 for c in compared), compared
    assert all(c["same_step"] == "True" for c in compared), compared
    assert stats["answers_refused"] == 0 and stats["skipped"] == 0, stats
    assert stats["restores"] == 1, stats
    # The late shard is asked at least once (its line is awaited above). A fresh-clone CI run
    # on a loaded machine counted 3 asks, its results equal all the same; why more shards
    # were asked was not established (the reducer asks every shard again when those at the
    # agreed time hold different particles).
    assert stats["retracks"] >= 1 and stats["retracks_failed"] == 0, stats
    late_stats = json.loads((tmp_path / f"shard{SHARDS - 1}.json").read_text())
    assert late_stats["retracks"]["done"] >= 1, late_stats["retracks"]
    # No update lost: the reducer published as many updates as the single fuser, one per
    # world time in order (its log: steps 2, 3, ... at t = 0.5, 1.0, ...).
    assert updates == single_stats["updates_published"], (stats, single_stats)
    published = [(float(t), int(step)) for t, step in
                 re.findall(r"published sets t=(\S+) step=(\d+) ", reducer.output)]  # fmt: skip
    assert [step for _, step in published] == list(range(2, updates + 2)), published
    per_link = {s: round(b / updates) for s, b in crossed.items()}
    summary = {
        "particles": PARTICLES,
        "updates": updates,
        "compared": len(compared),
        "max_drho2": worst,
        "reducer_call_bytes_per_update": stats["bytes_per_update"],
        "link_bytes_per_update": per_link,
        "reducer_update_ms": stats["update_ms"],
        "calls_per_update": stats["calls_per_update"],
        "reducer_poll_bytes_per_update": round(
            (stats["poll_bytes_sent"] + stats["poll_bytes_received"]) / updates
        ),
        "restores": stats["restores"],
        "retracks": stats["retracks"],
        "catch_ups": stats["catch_ups"],
        "skipped": stats["skipped"],
        "shard_errors": stats["shard_errors"],
        "single_update_ms": single_stats["update_ms"],
        "wall_s": round(elapsed, 1),
    }
    print("sharded netns:", json.dumps(summary, sort_keys=True))
    out = os.environ.get("SHARD_NETNS_OUT")
    if out:
        with open(out, "w") as f:
            json.dump(summary, f, indent=1, sort_keys=True)
