"""The fusion holds under a hostile clock: far-future observation batches (on an observer's
own key, and from an unknown id), a forged world truth with a huge step, and a fusion
process hung for 5 s (SIGSTOP) lose no update.

Real processes over loopback: router, world, two overlapping observers and the fusion
service(s); the attacks come from a plain zenoh client of the test. Each test counts the
updates the fusion published over the whole world run (its --out counters) and, for the hung
fusion, compares every set with those of a fusion that ran throughout. Waits are on
output lines and received sets, with timeouts.
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest
from support import swarm_command
from support.resilience import TIMEOUT
from support.sets import SetsRecorder, differences

from swarm.wire import keys, schemas

pytestmark = pytest.mark.integration

RATE, DT = 20.0, 0.1
PARTICLES = 150
ATTACK_AFTER_T = 1.0  # the attack starts once the fusion published sets this late
LOST_AT_MOST = 3  # updates a loaded machine may lose to the window (late messages)


def sensors() -> dict[str, tuple[str, ...]]:
    return {
        "o1": ("observer", "--fov", "0", "1.2", "0", "1", "--noise", "0.01"),
        "o2": ("observer", "--fov", "0.8", "2", "0", "1", "--noise", "0.01"),
    }


class Swarm:
    """Router (the fixture's), fusions, two observers, then the world, as real processes."""

    def __init__(self, router, start_process, open_client, tmp_path, fusions, steps, window=5):
        self.window = window  # the fusion's default; wider to compare two fusions exactly
        self.connect = ("-e", router.endpoint, "--no-shm")
        self.start_process, self.tmp_path, self.steps = start_process, tmp_path, steps
        self.last_t = steps * DT  # the world's last time, computed as the world does
        self.client = open_client(router.endpoint)
        self.recorder = SetsRecorder()
        self.client.declare_subscriber(keys.FUSION_SETS_KEY, self.recorder.on_sample)
        self.fusions = {name: self.fusion(name) for name in fusions}
        self.observers = {
            name: start_process(
                swarm_command(kind, *self.connect, "--id", name, "--seed", str(i), *args),
                name=name,
            )
            for i, (name, (kind, *args)) in enumerate(sensors().items())
        }
        for name, process in self.observers.items():
            process.wait_for_line(rf"observer {name} ready", TIMEOUT)
        joined = [rf"observer {name} joined" for name in self.observers]
        for process in self.fusions.values():
            process.wait_for_lines(["fusion ready", *joined], TIMEOUT)
        self.world = start_process(
            swarm_command(
                "world", *self.connect, "--flow", "double_gyre", "--particles", str(PARTICLES),
                "--dt", str(DT), "--rate", str(RATE), "--steps", str(steps),
            ),
            ready="world ready", timeout=TIMEOUT, name="world",
        )  # fmt: skip

    def fusion(self, name: str):
        argv = swarm_command(
            "fusion", *self.connect, "--id", name, "--window", str(self.window),
            "--out", str(self.tmp_path / f"{name}.json"),
        )  # fmt: skip
        return self.start_process(argv, name=name)

    def wait_for_sets_after(self, t: float, count: int = 1) -> None:
        self.recorder.wait(
            lambda by_t: sum(len(s) for when, s in by_t.items() if when >= t) >= count,
            f"{count} sets at t >= {t}",
        )

    def finish(self, count: int = 1) -> dict[str, dict]:
        """Wait for the world's end and (briefly) the last sets; stop all; the stats."""
        self.world.wait_for_line("world done", TIMEOUT)
        # A fusion that stopped fusing never publishes them: do not fail here, the
        # counters say what happened.
        self.recorder.try_wait(lambda by_t: len(by_t.get(self.last_t, ())) >= count, 5.0)
        for process in self.fusions.values():
            assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output[-3000:]
        for process in (*self.observers.values(), self.world):
            assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output[-3000:]
        return {
            name: json.loads((self.tmp_path / f"{name}.json").read_text()) for name in self.fusions
        }


def forged_batch(observer: str, seq: int, t: float) -> bytes:
    ids = np.arange(0, PARTICLES, 3, dtype=np.int64)
    return schemas.ObservationBatch(
        observer=observer,
        seq=seq,
        t=t,
        stamp=time.time(),
        ids=ids,
        positions=np.full((ids.size, 2), 0.5),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    ).to_bytes()


def test_far_future_batches_do_not_stop_the_fusion(router, start_process, open_client, tmp_path):
    swarm = Swarm(router, start_process, open_client, tmp_path, ["fusion"], steps=100)
    swarm.wait_for_sets_after(ATTACK_AFTER_T)
    # Seven far-future times on observer o1's own key (as a stolen certificate allows:
    # consecutive, so they look like a clock that jumped), and seven far apart from an
    # id nobody runs (open mode).
    for i in range(7):
        swarm.client.put(keys.observations_key("o1"), forged_batch("o1", 10_000 + i, 1e9 + i * DT))
        swarm.client.put(keys.observations_key("evil"), forged_batch("evil", i, 2e9 * (i + 1)))
    stats = swarm.finish()["fusion"]
    assert stats["updates_published"] >= swarm.steps - LOST_AT_MOST, stats
    assert stats["late_dropped"] <= LOST_AT_MOST, stats
    assert stats["rejected"].get("time_jump", 0) + stats["held_aside"] == 14, stats
    assert max(swarm.recorder.snapshot()) == swarm.last_t


def test_a_forged_truth_step_does_not_make_later_truths_stale(
    router, start_process, open_client, tmp_path
):
    swarm = Swarm(router, start_process, open_client, tmp_path, ["fusion"], steps=100)
    swarm.wait_for_sets_after(ATTACK_AFTER_T)
    ids = np.arange(PARTICLES, dtype=np.int64)
    forged = schemas.WorldTruth(
        t=1e6, step=2**62, ids=ids, positions=np.full((PARTICLES, 2), 0.5)
    ).to_bytes()
    swarm.client.put(keys.WORLD_TRUTH_KEY, forged)
    stats = swarm.finish()["fusion"]
    assert stats["updates_published"] >= swarm.steps - LOST_AT_MOST, stats
    assert max(swarm.recorder.snapshot()) == swarm.last_t
    for name, process in swarm.observers.items():
        assert "rejected world truth (time_jump" in process.output, (name, process.output)


def test_a_fusion_hung_for_5_s_loses_no_update(router, start_process, open_client, tmp_path):
    swarm = Swarm(
        router, start_process, open_client, tmp_path, ["whole", "hung"], steps=200, window=20
    )
    swarm.wait_for_sets_after(ATTACK_AFTER_T, count=2)
    hung = swarm.fusions["hung"]
    hung.send_signal(signal.SIGSTOP)
    time.sleep(5.0)  # the hang itself is the test's input: 5 s, as in the issue
    hung.send_signal(signal.SIGCONT)
    stats = swarm.finish(count=2)
    for name in ("whole", "hung"):
        assert stats[name]["updates_published"] >= swarm.steps - LOST_AT_MOST, (name, stats)
    assert stats["hung"]["snapshots_fused"] == stats["whole"]["snapshots_fused"], stats
    assert stats["hung"]["snapshots_skipped"]["backlog"] == 0, stats
    by_t = swarm.recorder.snapshot()
    # Every world time both published (the replay's burst may lose some sets on the way
    # to this subscriber: congestion control "drop"), the sets are the same; so are the
    # last ones.
    twice = [t for t, sets in by_t.items() if len(sets) >= 2]
    assert len(twice) >= swarm.steps // 2
    for t in sorted(twice):
        first, *others = by_t[t]
        for other in others:
            assert differences(first, other) == [], (t, differences(first, other))
    assert len(by_t.get(swarm.last_t, ())) == 2, sorted(by_t)[-5:]
    assert "fetching the history after t=" in hung.output
    # Its link closed while it hung: what it published just before may have died there,
    # so it sends its last sets again once back (the soak lost one so, without this).
    assert stats["hung"]["republished_after_reconnect"] > 0, stats["hung"]
