"""Two shards and a reducer (`swarm fusion --shard I/2`, `--reduce 2`) publish the coherent
sets one fuser does on the same observations: eigenvalues within 1e-9, ARI 1.0.

Real processes over loopback behind one router: the world, two overlapping observers
(noisy, missing some particles), one single fusion and the sharded one (all in double
precision). Both publish on fleet/fusion/sets; the reducer's sets are those without
positions (it never sees them). Waits are on output lines and received sets.
"""

from __future__ import annotations

import json
import signal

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


def test_two_shards_and_a_reducer_publish_the_single_fusers_sets(
    router, start_process, open_client, tmp_path
):
    connect = ("-e", router.endpoint, "--no-shm")
    recorder = SetsRecorder()
    open_client(router.endpoint).declare_subscriber(keys.FUSION_SETS_KEY, recorder.on_sample)

    def fusion(name: str, *args: str):
        out = tmp_path / f"{name}.json"
        argv = swarm_command("fusion", *connect, "--id", "sharded" if args else name,
                             *ESTIMATOR, "--out", str(out), *args)  # fmt: skip
        return start_process(argv, name=name)

    fusions = {
        "single": fusion("single"),
        "shard0": fusion("shard0", "--shard", "0/2"),
        "shard1": fusion("shard1", "--shard", "1/2"),
    }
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
                      "--dt", str(DT), "--rate", str(RATE), "--steps", str(STEPS)),
        ready="world ready", timeout=TIMEOUT, name="world",
    )  # fmt: skip
    world.wait_for_line("world done", TIMEOUT)
    recorder.wait(both_at(LAST_T), "both fusions' sets of the last world time", 2 * TIMEOUT)

    assert reducer.stop(signal.SIGINT, TIMEOUT) == 0, reducer.output
    for process in (*fusions.values(), *observers.values(), world):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
    stats = json.loads((tmp_path / "reducer.json").read_text())

    by_t = recorder.snapshot()
    both = sorted(t for t in by_t if both_at(t)(by_t))
    assert len(both) >= STEPS // 2, (len(both), stats)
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
        f"sharded fusion: {len(both)} world times compared, rho^2 within {worst:.2e}, "
        f"ARI 1.0; {stats['bytes_per_update']} bytes per update between reducer and shards"
    )
