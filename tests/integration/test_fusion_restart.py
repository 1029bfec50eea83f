"""The fusion service killed mid-run (SIGKILL) and restarted from its checkpoint ends with
the same coherent sets as a run that was never interrupted (the same labels: ARI 1.0).

Real processes over loopback: router, world, two overlapping observers (noisy, missing
some particles) and a glider, all keeping their default history, and two fusion
services fed the same data: "whole" runs throughout, "restarted" is killed with SIGKILL
once it has fused a second of world, started again with the same flags, resumes
from its checkpoint and catches up from the sensors' history while the world goes on.
Every set either service published for a world time must be the same, the final ones
included, and so must their final checkpoints (the whole estimator state). Waits are on
output lines and received sets, with timeouts.
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from support import swarm_command
from support.resilience import TIMEOUT
from support.sets import SetsRecorder, differences

from estimator import checkpoint as ck
from swarm.wire import keys

pytestmark = pytest.mark.integration

STEPS, RATE, DT = 120, 20.0, 0.1  # 6 s of world at 20 Hz
LAST_T = STEPS * DT  # the world's last time, computed as the world does
KILL_AFTER_T = 1.0  # the restarted fusion is killed once both published sets this late


def both_published_after(t: float):
    return lambda by_t: sum(len(sets) for when, sets in by_t.items() if when >= t) >= 2


def test_a_restarted_fusion_ends_with_the_sets_of_an_uninterrupted_one(
    router, start_process, open_client, tmp_path
):
    connect = ("-e", router.endpoint, "--no-shm")
    recorder = SetsRecorder()
    open_client(router.endpoint).declare_subscriber(keys.FUSION_SETS_KEY, recorder.on_sample)

    def fusion(name: str):
        argv = swarm_command(
            "fusion",
            *connect,
            "--id",
            name,
            "--checkpoint",
            str(tmp_path / f"{name}.ckpt"),
            "--checkpoint-every",
            "5",
            # A wide window: on a loaded machine a sensor may lag a few world times, and a
            # message the uninterrupted service dropped as late while the other was down
            # would be replayed from the history, and the two would differ.
            "--window",
            "20",
            "--out",
            str(tmp_path / f"{name}.json"),
        )
        return start_process(argv, name=name)

    fusions = {name: fusion(name) for name in ("whole", "restarted")}
    sensors = {
        "o1": ("observer", "--fov", "0", "1.2", "0", "1", "--noise", "0.01", "--miss", "0.05"),
        "o2": ("observer", "--fov", "0.8", "2", "0", "1", "--noise", "0.01", "--miss", "0.05"),
        "g1": ("glider", "--flow", "double_gyre", "--start", "0.5", "0.5", "--noise", "0.01"),
    }
    processes = {
        name: start_process(
            swarm_command(kind, *connect, "--id", name, "--seed", str(i), *args), name=name
        )
        for i, (name, (kind, *args)) in enumerate(sensors.items())
    }
    for name, process in processes.items():
        process.wait_for_line(rf"{sensors[name][0]} {name} ready", TIMEOUT)
    joined = [rf"{kind} {name} joined" for name, (kind, *_) in sensors.items()]
    for process in fusions.values():
        process.wait_for_lines(["fusion ready", *joined], TIMEOUT)
    world = start_process(
        swarm_command(
            "world",
            *connect,
            "--flow",
            "double_gyre",
            "--particles",
            "150",
            "--dt",
            str(DT),
            "--rate",
            str(RATE),
            "--steps",
            str(STEPS),
        ),
        ready="world ready",
        timeout=TIMEOUT,
        name="world",
    )

    restarted = fusions["restarted"]
    restarted.wait_for_line("checkpoint written", TIMEOUT)
    recorder.wait(both_published_after(KILL_AFTER_T), f"both fusions at t >= {KILL_AFTER_T}")
    assert restarted.kill() == -signal.SIGKILL

    again = fusion("restarted")
    again.wait_for_line(r"resuming from checkpoint .* t=([\d.]+)", TIMEOUT)
    again.wait_for_line("fusion ready", TIMEOUT)
    replayed = again.wait_for_line(r"history replayed: \d+ messages into (\d+) snapshots")
    assert int(replayed.group(1)) > 0
    caught_up = float(again.wait_for_line(r"caught up: fused the history up to t=(\S+)").group(1))
    world.wait_for_line("world done", TIMEOUT)
    # Sets go out with congestion control "drop": the burst of a replay may lose some on
    # the way to this subscriber (never in the services). If the replay reached the end
    # of the world, the restarted service is done; else its last sets come live.
    done = caught_up == pytest.approx(LAST_T)
    recorder.wait(
        lambda by_t: len(by_t.get(LAST_T, ())) >= (1 if done else 2),
        "the last world time's sets",
    )

    for process in (fusions["whole"], again):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
    for process in (*processes.values(), world):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output

    def stats():
        keep = ("snapshots_fused", "snapshots_skipped", "late_dropped", "rejected", "resumed")
        return {
            name: {
                k: v
                for k, v in json.loads((tmp_path / f"{name}.json").read_text()).items()
                if k in keep
            }
            for name in ("whole", "restarted")
        }

    # Every world time: the sets of both services (and, for times the restarted one
    # replayed, its sets from before the kill too) are the same.
    with recorder.cond:
        by_t = {t: list(sets) for t, sets in recorder.by_t.items()}
    assert max(by_t) == LAST_T
    twice = [t for t, sets in by_t.items() if len(sets) >= 2]
    assert len(twice) >= STEPS // 2
    counters = stats()
    assert counters["restarted"]["resumed"]["replayed_snapshots"] > 0
    assert counters["restarted"]["snapshots_skipped"]["backlog"] == 0, counters
    for t in sorted(twice):
        first, *others = by_t[t]
        for other in others:
            assert differences(first, other) == [], (t, differences(first, other), stats())

    # The final sets, and the whole learned state (written at exit), are the same:
    # running mean, random generator, labels.
    states = {name: ck.load(tmp_path / f"{name}.ckpt") for name in ("whole", "restarted")}
    assert states["whole"].t == states["restarted"].t == LAST_T
    final = [states[name].latest for name in ("whole", "restarted")]
    assert final[0] is not None and final[1] is not None
    assert np.array_equal(final[0].ids, final[1].ids)
    assert np.array_equal(final[0].labels, final[1].labels)
    assert adjusted_rand_score(final[0].labels, final[1].labels) == 1.0
    assert any(np.array_equal(s.labels, final[0].labels) for s in by_t[LAST_T])
    whole, resumed = (states[n].build_estimator(n) for n in ("whole", "restarted"))
    assert states["whole"].fused == states["restarted"].fused >= STEPS - 10
    assert np.array_equal(whole.accumulator_.total, resumed.accumulator_.total)
    assert whole._rng.bit_generator.state == resumed._rng.bit_generator.state
    assert np.array_equal(whole.labels_, resumed.labels_)
