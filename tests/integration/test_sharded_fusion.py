"""Two shards and a reducer (`swarm fusion --shard I/2`, `--reduce 2`) publish the coherent
sets one fuser does on the same observations: eigenvalues within 1e-9, ARI 1.0.

Real processes over loopback behind one router: the world, two overlapping observers
(noisy, missing some particles), one single fusion and the sharded one (all in double
precision). Both publish on fleet/fusion/sets; the reducer's sets are those without
positions (it never sees them). Waits are on output lines and received sets.

In the second case shard 1 starts only once the world runs: it misses the first batches,
takes a later reference than its peer, and is asked by the reducer to assemble the
sensors' history again from the agreed one (shard 0's, the single fuser's): the sets are
still the single fuser's from its first update on.
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from support import swarm_command
from support.resilience import TIMEOUT
from support.sets import SetsRecorder

from swarm.wire import keys

pytestmark = pytest.mark.integration

STEPS, RATE, DT = 60, 20.0, 0.1  # 3 s of world at 20 Hz
LAST_T = STEPS * DT
ESTIMATOR = ("--precision", "double", "--window", "20", "--n-features", "60", "--seed", "3")


def both_at(t: float):
    return lambda by_t: {s.positions is None for s in by_t.get(t, ())} == {True, False}


def start_fusion(start_process, endpoint: str, tmp_path, name: str, *args: str):
    """A fusion process on the router, its stats in tmp_path/<name>.json: the single fuser
    without args, else a shard or the reducer (every sharded part shares the id)."""
    out = tmp_path / f"{name}.json"
    identity = "sharded" if args else name
    argv = swarm_command("fusion", "-e", endpoint, "--no-shm", "--id", identity,
                         *ESTIMATOR, "--out", str(out), *args)  # fmt: skip
    return start_process(argv, name=name)


@pytest.mark.parametrize("late", [False, True], ids=["together", "shard-1-late"])
def test_two_shards_and_a_reducer_publish_the_single_fusers_sets(
    router, start_process, open_client, tmp_path, late
):
    connect = ("-e", router.endpoint, "--no-shm")
    recorder = SetsRecorder()
    open_client(router.endpoint).declare_subscriber(keys.FUSION_SETS_KEY, recorder.on_sample)

    def fusion(name: str, *args: str):
        return start_fusion(start_process, router.endpoint, tmp_path, name, *args)

    fusions = {
        "single": fusion("single"),
        "shard0": fusion("shard0", "--shard", "0/2"),
    }
    if not late:
        fusions["shard1"] = fusion("shard1", "--shard", "1/2")
    reducer = fusion("reducer", "--reduce", "2")
    sensors = {
        "o1": ("--fov", "0", "1.2", "0", "1", "--noise", "0.01", "--miss", "0.05"),
        "o2": ("--fov", "0.8", "2", "0", "1", "--noise", "0.01", "--miss", "0.05"),
    }
    observers = {
        name: start_process(
            swarm_command("observer", *connect, "--id", name, "--seed", str(i), *args), name=name
        )
        for i, (name, args) in enumerate(sensors.items())
    }
    for name, process in observers.items():
        process.wait_for_line(rf"observer {name} ready", TIMEOUT)
    for process in fusions.values():
        process.wait_for_lines(["fusion ready", "observer o1 joined", "observer o2 joined"],
                               TIMEOUT)  # fmt: skip
    reducer.wait_for_line("fusion ready", TIMEOUT)
    world = start_process(
        swarm_command("world", *connect, "--flow", "double_gyre", "--particles", "300",
                      "--dt", str(DT), "--rate", str(RATE / 2 if late else RATE),
                      "--steps", str(STEPS)),
        ready="world ready", timeout=TIMEOUT, name="world",
    )  # fmt: skip
    if late:
        fusions["single"].wait_for_line(r"reference at t=", TIMEOUT)
        fusions["shard1"] = fusion("shard1", "--shard", "1/2")
        # (Its first reference is a later one: the world runs on while it starts.)
        fusions["shard1"].wait_for_line(r"reference at t=", TIMEOUT)
    world.wait_for_line("world done", TIMEOUT)
    recorder.wait(both_at(LAST_T), "both fusions' sets of the last world time", 2 * TIMEOUT)

    assert reducer.stop(signal.SIGINT, TIMEOUT) == 0, reducer.output
    for process in (*fusions.values(), *observers.values(), world):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
    stats = json.loads((tmp_path / "reducer.json").read_text())
    late_stats = json.loads((tmp_path / "shard1.json").read_text())

    by_t = recorder.snapshot()
    both = sorted(t for t in by_t if both_at(t)(by_t))
    assert len(both) >= STEPS // 2, (len(both), stats)
    # Both started from the same reference: the sharded fusion's first sets are the single's.
    first = min(t for t in by_t if any(s.positions is not None for s in by_t[t]))
    assert both[0] == first, (both[0], first)
    assert stats["retracks"] == (1 if late else 0), stats
    assert late_stats["retracks"]["done"] == (1 if late else 0), late_stats["retracks"]
    worst = 0.0
    for t in both:
        single = next(s for s in by_t[t] if s.positions is not None)
        sharded = next(s for s in by_t[t] if s.positions is None)
        assert np.array_equal(single.ids, sharded.ids)
        assert (single.step, single.n_observed) == (sharded.step, sharded.n_observed)
        worst = max(worst, float(np.abs(single.eigenvalues - sharded.eigenvalues).max()))
        assert adjusted_rand_score(single.labels, sharded.labels) == 1.0, t
    assert worst < 1e-9
    assert stats["shard_errors"] == 0 and stats["answers_refused"] == 0, stats
    print(
        f"sharded fusion ({'shard 1 late' if late else 'together'}): {len(both)} world "
        f"times compared, rho^2 within {worst:.2e}, "
        f"ARI 1.0; {stats['bytes_per_update']} bytes per update between reducer and shards"
    )


def test_a_last_world_time_lost_on_the_way_to_one_shard_is_fetched_not_waited_for(
    router, start_process, open_client, tmp_path
):
    """Shard 1 hangs (SIGSTOP) before the world's last batch, long enough for the router to
    drop its session (a 2 s lease), so that batch never reaches it and no later message
    reveals the gap. The reducer, finding t = 0.4 on shard 0 only and shard 1 making no
    progress, asks shard 1 to catch up; it fetches the batch from the observer's history,
    and the reducer publishes every world time the single fuser does. (Before, the reducer
    waited for shard 1 forever.)"""
    connect = ("-e", router.endpoint, "--no-shm")
    steps, last = 4, 0.4
    recorder = SetsRecorder()
    open_client(router.endpoint).declare_subscriber(keys.FUSION_SETS_KEY, recorder.on_sample)

    def fusion(name: str, *args: str):
        return start_fusion(start_process, router.endpoint, tmp_path, name, *args)

    fusions = {
        "single": fusion("single"),
        "shard0": fusion("shard0", "--shard", "0/2"),
        "shard1": fusion("shard1", "--shard", "1/2", "--cfg", "transport/link/tx/lease:2000"),
    }
    reducer = fusion("reducer", "--reduce", "2", "--catch-up-after", "2")
    observer = start_process(
        swarm_command("observer", *connect, "--id", "o1", "--fov", "0", "2", "0", "1",
                      "--miss", "0.05"),
        ready="observer o1 ready", timeout=TIMEOUT, name="o1",
    )  # fmt: skip
    for process in fusions.values():
        process.wait_for_lines(["fusion ready", "observer o1 joined"], TIMEOUT)
    reducer.wait_for_line("fusion ready", TIMEOUT)
    world = start_process(
        swarm_command("world", *connect, "--flow", "double_gyre", "--particles", "300",
                      "--dt", str(DT), "--rate", "0.2", "--steps", str(steps)),
        ready="world ready", timeout=TIMEOUT, name="world",
    )  # fmt: skip
    reducer.wait_for_line(rf"published sets t={last - DT:g} ", 4 * TIMEOUT)
    fusions["shard1"].send_signal(signal.SIGSTOP)  # the last batch comes 5 s after the one before
    world.wait_for_line("world done", 4 * TIMEOUT)
    time.sleep(1.0)  # the last batch's way to the single fuser and shard 0
    fusions["shard1"].send_signal(signal.SIGCONT)
    reducer.wait_for_line(rf"published sets t={last:g} ", 4 * TIMEOUT)
    recorder.wait(both_at(last), "both fusions' sets of the last world time", 2 * TIMEOUT)

    assert reducer.stop(signal.SIGINT, TIMEOUT) == 0, reducer.output
    for process in (*fusions.values(), observer, world):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
    stats = json.loads((tmp_path / "reducer.json").read_text())
    single = json.loads((tmp_path / "single.json").read_text())
    lagging = json.loads((tmp_path / "shard1.json").read_text())
    assert stats["catch_ups"] >= 1 and lagging["retracks"]["catch_ups"] >= 1, stats
    assert stats["skipped"] == 0 and stats["updates_published"] == single["updates_published"]
    by_t = recorder.snapshot()
    for t in sorted(t for t in by_t if both_at(t)(by_t)):
        one = next(s for s in by_t[t] if s.positions is not None)
        sharded = next(s for s in by_t[t] if s.positions is None)
        assert np.abs(one.eigenvalues - sharded.eigenvalues).max() < 1e-9, t
        assert adjusted_rand_score(one.labels, sharded.labels) == 1.0, t
    print(f"lost last batch: caught up ({stats['catch_ups']} catch-up asked), "
          f"{stats['updates_published']} updates as the single fuser")  # fmt: skip
