"""The router killed (SIGKILL) and started again on the same port: every client reconnects
by itself and coherent sets flow again, without restarting any client.

Real processes over loopback: router, world, observer and fusion, the processes with
swarm.wire.presence.LIVENESS_SETTINGS (their ``connect/retry``); the test's own subscriber
keeps zenoh's default retry. Each process logs "zenoh: lost router" and "zenoh:
connected to router" (swarm.wire.session); the reconnection times are printed (``pytest -s``).
Waits are on output lines and received sets, with timeouts.
"""

from __future__ import annotations

import signal
import threading
import time

import pytest
from support import swarm_command
from support.resilience import TIMEOUT, liveness_flags, logged_at

from swarm.wire import keys, schemas
from swarm.wire.session import watch_routers

pytestmark = pytest.mark.integration


class LatestSets:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.latest: schemas.CoherentSets | None = None

    def on_sample(self, sample) -> None:
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.latest = sets
            self.cond.notify_all()

    def wait_after(self, t: float, timeout: float = TIMEOUT) -> schemas.CoherentSets:
        """The first sets received for a world time later than ``t``."""
        with self.cond:
            assert self.cond.wait_for(
                lambda: self.latest is not None and self.latest.t > t, timeout
            ), f"no sets after t={t} within {timeout} s (latest {self.latest and self.latest.t})"
            return self.latest


def test_clients_reconnect_to_a_restarted_router(router, start_process, open_client):
    connect = ("-e", router.endpoint, "--no-shm", *liveness_flags())
    sets = LatestSets()
    session = open_client(router.endpoint)  # zenoh's default connect/retry
    session.declare_subscriber(keys.FUSION_SETS_KEY, sets.on_sample)
    reconnected = threading.Event()
    listener = watch_routers(session, lambda zid, up: up and reconnected.set())

    clients = {
        "fusion": start_process(swarm_command("fusion", *connect), name="fusion"),
        "observer": start_process(
            swarm_command("observer", *connect, "--id", "o1", "--fov", "0", "2", "0", "1"),
            name="observer",
        ),
    }
    clients["fusion"].wait_for_lines(["fusion ready", "observer o1 joined"], TIMEOUT)
    clients["world"] = start_process(
        swarm_command(
            "world", *connect, "--flow", "double_gyre", "--particles", "100", "--dt", "0.1",
            "--rate", "20", "--steps", "100000",
        ),
        ready="world ready",
        timeout=TIMEOUT,
        name="world",
    )  # fmt: skip
    before = sets.wait_after(0.5)
    pids = {name: process.pid for name, process in clients.items()}

    assert router.process.kill() == -signal.SIGKILL
    for process in clients.values():
        process.wait_for_line("zenoh: lost router", TIMEOUT)
    new_router = start_process(
        swarm_command("router", "--id", "test-router", "-l", router.endpoint, "--no-shm"),
        name="router again",
    )
    up_at = logged_at(new_router.wait_for_line("router test-router ready", TIMEOUT).string)
    up = time.monotonic()
    delays = {}
    for name, process in clients.items():
        line = process.wait_for_line("zenoh: connected to router", TIMEOUT).string
        delays[name] = logged_at(line) - up_at
    clients["fusion"].wait_for_line("observer o1 joined", TIMEOUT)
    after = sets.wait_after(before.t + 0.5)  # the world went on; sets flow again
    assert reconnected.wait(TIMEOUT)
    flowing = time.monotonic() - up

    print(
        "\nreconnected after the new router's ready line: "
        + ", ".join(f"{name} {t:.3f} s" for name, t in delays.items())
        + f"; sets again at the test's client (zenoh's default retry) {flowing:.2f} s"
    )
    assert after.ids.size == before.ids.size  # same tracking: the fusion was not restarted
    assert {name: process.pid for name, process in clients.items()} == pids
    assert all(process.returncode is None for process in clients.values())
    listener.undeclare()
    for process in (clients["world"], clients["observer"], clients["fusion"], new_router):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
