"""A lost robot is noticed through presence within 2 s, killed (SIGKILL) or hung
(SIGSTOP), and the fusion service goes on with the others; a hung one that resumes
(SIGCONT) is back, and fused again.

Real processes over loopback: router, world, two observers and the fusion, every client
with swarm.wire.presence.LIVENESS_SETTINGS (a 1 s transport lease: the hung process's own
lease is what the router waits for). The test's own watcher timestamps each leave; the
measured times are printed (``pytest -s``). Waits are on events with timeouts.
"""

from __future__ import annotations

import signal
import threading
import time

import pytest
from support import swarm_command
from support.resilience import TIMEOUT, liveness_flags

from swarm.wire import keys, schemas
from swarm.wire.presence import PresenceWatcher, Process

pytestmark = pytest.mark.integration

NOTICED_WITHIN = 2.0  # seconds, the requirement


class Timeline:
    """Joins and leaves heard by a PresenceWatcher, with time.monotonic() stamps."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.events: list[tuple[float, str, Process]] = []

    def joined(self, process: Process) -> None:
        self._add("join", process)

    def left(self, process: Process) -> None:
        self._add("leave", process)

    def _add(self, kind: str, process: Process) -> None:
        with self.cond:
            self.events.append((time.monotonic(), kind, process))
            self.cond.notify_all()

    def wait(self, kind: str, process: Process, after: float, timeout: float) -> float:
        """The time of the first ``kind`` event of ``process`` after ``after``."""

        def found():
            return next(
                (t for t, k, p in self.events if k == kind and p == process and t >= after), None
            )

        with self.cond:
            assert self.cond.wait_for(lambda: found() is not None, timeout), (
                f"no {kind} of {process} within {timeout} s: {self.events}"
            )
            return found()


class SetsCounter:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.sets: list[schemas.CoherentSets] = []

    def on_sample(self, sample) -> None:
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.sets.append(sets)
            self.cond.notify_all()

    def wait_for(self, predicate, what: str, timeout: float = TIMEOUT) -> None:
        """Wait until ``predicate`` holds for a set received from now on."""
        with self.cond:
            start = len(self.sets)
            assert self.cond.wait_for(
                lambda: any(predicate(s) for s in self.sets[start:]), timeout
            ), f"no sets {what} within {timeout} s"


def sources(sets: schemas.CoherentSets) -> set[str]:
    return set(sets.source_stamps)


def test_a_killed_or_hung_observer_is_noticed_within_2_s(router, start_process, open_client):
    connect = ("-e", router.endpoint, "--no-shm", *liveness_flags())
    timeline = Timeline()
    watcher = PresenceWatcher(
        open_client(router.endpoint), on_join=timeline.joined, on_leave=timeline.left
    )
    counter = SetsCounter()
    open_client(router.endpoint).declare_subscriber(keys.FUSION_SETS_KEY, counter.on_sample)

    fusion = start_process(swarm_command("fusion", *connect), name="fusion")
    box = ("--fov", "0", "2", "0", "1")
    observers = {
        name: start_process(swarm_command("observer", *connect, "--id", name, *box), name=name)
        for name in ("a", "b")
    }
    a, b = Process("observer", "a"), Process("observer", "b")
    assert watcher.wait_until(lambda live: {a, b} <= live, TIMEOUT), watcher.live
    fusion.wait_for_line("fusion ready", TIMEOUT)
    assert watcher.wait_for_join(Process("fusion", "fusion"), TIMEOUT)
    world = start_process(
        swarm_command(
            "world", *connect, "--flow", "double_gyre", "--particles", "100", "--dt", "0.1",
            "--rate", "20", "--steps", "100000",
        ),
        name="world",
    )  # fmt: skip
    counter.wait_for(lambda s: sources(s) == {"observer/a", "observer/b"}, "from a and b")

    # Hung: the router hears nothing from a; it closes a's session after a's lease.
    stopped = time.monotonic()
    observers["a"].send_signal(signal.SIGSTOP)
    hung_noticed = timeline.wait("leave", a, stopped, TIMEOUT) - stopped
    fusion.wait_for_line(r"observer a left", TIMEOUT)
    counter.wait_for(lambda s: sources(s) == {"observer/b"}, "from b alone")

    # Resumed: a reconnects, its token is back and its batches are fused again.
    resumed = time.monotonic()
    observers["a"].send_signal(signal.SIGCONT)
    back = timeline.wait("join", a, resumed, TIMEOUT) - resumed
    fusion.wait_for_line(r"observer a joined", TIMEOUT)
    counter.wait_for(lambda s: "observer/a" in sources(s), "from a again")

    # Killed: its TCP link drops; the router undeclares its token at once.
    killed = time.monotonic()
    assert observers["b"].kill() == -signal.SIGKILL
    kill_noticed = timeline.wait("leave", b, killed, TIMEOUT) - killed
    assert not watcher.is_live(b) and watcher.is_live(a)  # what a planner asks before sending
    assert watcher.live_ids("observer") == {"a"}
    assert watcher.changed_at(b) >= killed
    fusion.wait_for_line(r"observer b left", TIMEOUT)
    counter.wait_for(lambda s: sources(s) == {"observer/a"}, "from a alone")

    print(
        f"\npresence loss noticed: SIGSTOP {hung_noticed:.3f} s, SIGKILL {kill_noticed:.3f} s; "
        f"back after SIGCONT {back:.3f} s"
    )
    assert hung_noticed < NOTICED_WITHIN
    assert kill_noticed < NOTICED_WITHIN
    for process in (world, observers["a"], fusion):
        assert process.stop(signal.SIGINT, TIMEOUT) == 0, process.output
