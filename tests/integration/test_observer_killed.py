"""A real observer process killed mid-run (SIGKILL, no clean-up): the fusion service
notices through presence and carries on with the other observer.

Real processes over loopback: router, world, two observers that each cover the whole
box, and the fusion; an outside client counts the published sets. Waits are on output
lines and received messages with timeouts, never fixed sleeps.
"""

from __future__ import annotations

import signal
import threading

import pytest
from support import DEFAULT_TIMEOUT, swarm_command

from swarm.wire import keys, schemas

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT
STEPS, RATE = 400, 20.0  # 20 s of world: far longer than the test needs
BOX = ("0", "2", "0", "1")


class SetsCounter:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.sets: list[schemas.CoherentSets] = []

    def on_sample(self, sample) -> None:
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.sets.append(sets)
            self.cond.notify_all()

    def wait_for(self, count: int, timeout: float = TIMEOUT) -> list[schemas.CoherentSets]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.sets) >= count, timeout), (
                f"only {len(self.sets)} sets of {count} within {timeout} s"
            )
            return list(self.sets)


def test_fusion_carries_on_when_an_observer_is_killed(router, start_process, open_client):
    connect = ("-e", router.endpoint)
    fusion = start_process(
        swarm_command("fusion", *connect, "--n-sets", "3", "--min-observed", "10"),
        ready="fusion ready",
        timeout=TIMEOUT,
        name="fusion",
    )
    observers = {
        name: start_process(
            swarm_command("observer", *connect, "--id", name, "--fov", *BOX, "--seed", seed),
            ready=f"observer {name} ready",
            timeout=TIMEOUT,
            name=name,
        )
        for name, seed in (("a", "1"), ("b", "2"))
    }
    for name in observers:
        fusion.wait_for_line(rf"observer {name} joined", TIMEOUT)
    counter = SetsCounter()
    session = open_client(router.endpoint)
    session.declare_subscriber(keys.FUSION_SETS_KEY, counter.on_sample)
    world = start_process(
        swarm_command(
            "world",
            *connect,
            "--flow",
            "double_gyre",
            "--particles",
            "150",
            "--dt",
            "0.1",
            "--rate",
            str(RATE),
            "--steps",
            str(STEPS),
        ),
        ready="world ready",
        timeout=TIMEOUT,
        name="world",
    )
    counter.wait_for(5)

    assert observers["a"].kill() == -signal.SIGKILL
    fusion.wait_for_line(r"observer a left", TIMEOUT)
    seen_when_killed = len(counter.wait_for(1))

    # Sets keep coming, now from observer b alone, and keep tracking every particle.
    after = counter.wait_for(seen_when_killed + 10)[seen_when_killed:]
    assert all(s.ids.size == after[0].ids.size for s in after)
    assert all(set(s.source_stamps) == {"observer/b"} for s in after[-5:])

    for process in (world, observers["b"], fusion):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
