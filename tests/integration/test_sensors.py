"""The simulated sensors as real processes: router, world, two observers and a glider.

An outside client (as the fusion or an evaluation would be) subscribes to the truth, the
observations and the glider fixes, and checks what each process published against the
truth and against the same computation done here. Waits are on output lines and
received messages with timeouts, never fixed sleeps.
"""

from __future__ import annotations

import itertools
import signal
import threading
from collections import defaultdict
from collections.abc import Callable

import numpy as np
import pytest
from support import DEFAULT_TIMEOUT, swarm_command

from robots import flows
from robots.observer import field_of_view_at
from robots.world import World, WorldSettings
from swarm.wire import keys, schemas
from swarm.wire.presence import PresenceWatcher, Process, live_processes

pytestmark = pytest.mark.integration

# Generous under load: the world alone runs 2 s, each process takes ~1-3 s to start.
TIMEOUT = 3 * DEFAULT_TIMEOUT

PARTICLES, SEED, DT, RATE, STEPS = 200, 1, 0.1, 20.0, 40
LAST_T = STEPS * DT
NOISE, MISS = 0.01, 0.1
FOV1 = (0.2, 1.2, 0.1, 0.9)  # still
FOV2, VELOCITY2 = (0.8, 1.6, 0.2, 0.8), (0.2, 0.05)  # moving, overlapping FOV1 at first
GLIDER_START = (0.5, 0.5)
FLOW = flows.DoubleGyre()


class Inbox:
    """What the outside client received, decoded in the zenoh callbacks (small messages)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.truths: dict[float, schemas.WorldTruth] = {}
        self.batches: dict[str, list[schemas.ObservationBatch]] = defaultdict(list)
        self.fixes: list[schemas.GliderFix] = []
        self.malformed = 0

    def _add(self, decode: Callable[[bytes], None], sample) -> None:
        with self.cond:
            try:
                decode(sample.payload.to_bytes())
            except schemas.SchemaError:
                self.malformed += 1  # our own garbage, sent to the sensors
            self.cond.notify_all()

    def on_truth(self, sample) -> None:
        def decode(data: bytes) -> None:
            truth = schemas.WorldTruth.from_bytes(data)
            self.truths[truth.t] = truth

        self._add(decode, sample)

    def on_batch(self, sample) -> None:
        def decode(data: bytes) -> None:
            batch = schemas.ObservationBatch.from_bytes(data)
            assert keys.observer_from_key(sample.key_expr) == batch.observer
            self.batches[batch.observer].append(batch)

        self._add(decode, sample)

    def on_fix(self, sample) -> None:
        def decode(data: bytes) -> None:
            fix = schemas.GliderFix.from_bytes(data)
            assert keys.glider_from_key(sample.key_expr) == fix.glider
            self.fixes.append(fix)

        self._add(decode, sample)

    def wait_until(self, predicate: Callable[[], bool], timeout: float = TIMEOUT) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout)


def test_world_observers_and_glider_over_zenoh(router, open_client, start_process):
    client = open_client(router.endpoint)
    inbox = Inbox()
    subscribers = [
        client.declare_subscriber(keys.WORLD_TRUTH_KEY, inbox.on_truth),
        client.declare_subscriber(keys.ALL_OBSERVATIONS, inbox.on_batch),
        client.declare_subscriber(keys.ALL_GLIDER_FIXES, inbox.on_fix),
    ]
    watcher = PresenceWatcher(client)
    zenoh_flags = ("-e", router.endpoint, "--no-shm")

    sensor_args = {
        "o1": ["observer", "--id", "o1", "--fov", *map(str, FOV1)],
        "o2": [
            "observer", "--id", "o2", "--fov", *map(str, FOV2),
            "--fov-velocity", *map(str, VELOCITY2), "--flow", "double_gyre",
        ],
        "g1": ["glider", "--id", "g1", "--flow", "double_gyre", "--start", *map(str, GLIDER_START)],
    }  # fmt: skip
    for name in ("o1", "o2"):
        sensor_args[name] += ["--noise", str(NOISE), "--miss", str(MISS), "--seed", "5"]
    # Start the sensors together (they start in parallel), then wait for each.
    sensors = {
        name: start_process(swarm_command(*args, *zenoh_flags), name=name)
        for name, args in sensor_args.items()
    }
    sensors["o1"].wait_for_line(r"observer o1 ready", TIMEOUT)
    sensors["o2"].wait_for_line(r"observer o2 ready", TIMEOUT)
    sensors["g1"].wait_for_line(r"glider g1 ready", TIMEOUT)

    # Malformed truths are refused and counted, and the sensors carry on. Sending until
    # every sensor has logged one also proves their truth subscriptions are routed.
    garbage = client.declare_publisher(keys.WORLD_TRUTH_KEY, encoding=schemas.ENCODING)
    pause = threading.Event()
    rejected = "rejected world truth (malformed"
    for _ in range(int(TIMEOUT / 0.05)):
        garbage.put(b"\x93not a truth")
        if all(rejected in process.output for process in sensors.values()):
            break
        pause.wait(0.05)  # a polling interval, not a wait for an outcome
    for process in sensors.values():
        assert rejected in process.output, process.output
    garbage.undeclare()

    world = start_process(
        swarm_command(
            "world", "--flow", "double_gyre", "--particles", str(PARTICLES), "--layout", "grid",
            "--seed", str(SEED), "--dt", str(DT), "--rate", str(RATE), "--steps", str(STEPS),
            *zenoh_flags,
        ),
        name="world",
    )  # fmt: skip
    world.wait_for_line(r"world ready: double_gyre, 200 particles", TIMEOUT)
    world.wait_for_line(r"world done: published steps 0\.\.40", TIMEOUT)

    # The last step reaches everyone (a ring of one never drops the newest truth).
    assert inbox.wait_until(
        lambda: (
            LAST_T in inbox.truths
            and all(b and b[-1].t == LAST_T for b in (inbox.batches["o1"], inbox.batches["o2"]))
            and inbox.fixes
            and inbox.fixes[-1].t == LAST_T
        )
    ), (sorted(inbox.truths), {k: [b.t for b in v] for k, v in inbox.batches.items()})

    expected = {
        Process("world", "world"),
        Process("observer", "o1"),
        Process("observer", "o2"),
        Process("glider", "g1"),
        Process("router", router.id),
    }
    assert set(live_processes(client, timeout=5.0)) == expected

    with inbox.cond:
        truths = dict(inbox.truths)
        batches = {name: list(inbox.batches[name]) for name in ("o1", "o2")}
        fixes = list(inbox.fixes)

    check_truths(truths)
    for name, fov0, velocity in (("o1", FOV1, (0.0, 0.0)), ("o2", FOV2, VELOCITY2)):
        check_batches(batches[name], truths, fov0, velocity)
    check_overlap(batches["o1"], batches["o2"])
    check_glider(fixes)

    # Both stop signals mean a clean exit 0.
    stops = [("world", world, signal.SIGTERM), ("g1", sensors["g1"], signal.SIGTERM)]
    stops += [(name, sensors[name], signal.SIGINT) for name in ("o1", "o2")]
    for name, process, sig in stops:
        assert process.stop(sig) == 0, f"{name} exited badly; output:\n{process.output}"
        process.wait_for_line(rf"received {sig.name}, stopping")
    assert watcher.wait_until(lambda live: live == {Process("router", router.id)}, TIMEOUT)
    sensors["o1"].wait_for_line(r"observer o1 stopped: \d+ batches published", TIMEOUT)
    for subscriber in subscribers:
        subscriber.undeclare()
    watcher.close()


def check_truths(truths: dict[float, schemas.WorldTruth]) -> None:
    """Steps 0..K at t = step * dt, each exactly the state computed here from the seed."""
    steps = sorted(truth.step for truth in truths.values())
    assert steps[-1] == STEPS and len(steps) >= STEPS // 2, steps
    here = World(WorldSettings("world", "double_gyre", PARTICLES, "grid", SEED, DT, RATE, STEPS))
    while (expected := here.next_truth()) is not None:
        if expected.t in truths:
            got = truths[expected.t]
            assert got.step == expected.step and got.t == expected.step * DT
            np.testing.assert_array_equal(got.positions, expected.positions)
            np.testing.assert_array_equal(got.ids, np.arange(PARTICLES))


def check_batches(batches, truths, fov0, velocity) -> None:
    """Seen ids are the truth's inside the field of view, within a few sigma of it."""
    assert [b.seq for b in batches] == sorted({b.seq for b in batches})
    assert all(a.t < b.t for a, b in itertools.pairwise(batches))
    matched = inside_total = seen_total = 0
    for batch in batches:
        assert batch.field_of_view == pytest.approx(
            field_of_view_at(fov0, velocity, batch.t, FLOW.bounds)
        )
        truth = truths.get(batch.t)
        if truth is None:  # the client missed this truth (possible under load)
            continue
        matched += 1
        xmin, xmax, ymin, ymax = batch.field_of_view
        x, y = truth.positions[:, 0], truth.positions[:, 1]
        inside = set(truth.ids[(x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)].tolist())
        assert set(batch.ids.tolist()) <= inside
        errors = batch.positions - truth.positions[batch.ids]
        assert np.abs(errors).max() < 5 * NOISE
        inside_total += len(inside)
        seen_total += batch.ids.size
    assert matched >= STEPS // 2
    assert 0.8 < seen_total / inside_total < 0.97  # miss 0.1 over thousands of chances


def check_overlap(first, second) -> None:
    """The two fields of view overlap at first: some particles are seen by both."""
    by_t = {b.t: set(b.ids.tolist()) for b in first}
    common = [len(by_t[b.t] & set(b.ids.tolist())) for b in second if b.t in by_t]
    assert common and max(common) > 0


def check_glider(fixes) -> None:
    """A noise-free glider: fixes advance in t along the flow's path from its start."""
    times = np.array([fix.t for fix in fixes])
    assert (np.diff(times) > 0).all() and times[-1] == LAST_T
    assert [fix.seq for fix in fixes] == list(range(len(fixes)))
    assert fixes[0].position == GLIDER_START  # at the first truth it heard
    path = flows.advect(FLOW, [GLIDER_START], times, rtol=1e-10, atol=1e-12)[:, 0]
    np.testing.assert_allclose([fix.position for fix in fixes], path, atol=1e-3)
    velocities = [FLOW.velocity([p], t)[0] for p, t in zip(path, times, strict=True)]
    np.testing.assert_allclose([fix.velocity for fix in fixes], velocities, atol=1e-2)
