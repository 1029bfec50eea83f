"""Several hosts on one machine: network namespaces, one `swarm router` each, linked by veths.

Three "hosts", as in deploy/multihost.md: A (shore: router A, the world, a listener), B
(air: router B, observer ob), C (sea: router C, observer oc). Each host is a network
namespace of its own (``ip netns add``) with its loopback up; A is linked to B and to C by
a veth pair each, with 10.x addresses that exist only on those veths. Routers B and C
connect to router A; every process is a client of its own host's router, started inside
its namespace with ``ip netns exec``. The world's truths cross to B and C, the observers'
batches come back to A, where the listener (this file run as a script) prints every batch
and every presence change it hears.

Then C's link goes down (``ip link set ... down``): A notices (observer oc and router C
leave, within the routers' 2 s lease), B carries on (its batches keep arriving), and when
the link comes back up router C reconnects by itself, oc rejoins and its batches flow to A
again. Everything is created with names unique to the test run and deleted afterwards,
whatever happens. Needs root and ``ip netns`` (skipped, saying which, otherwise).
"""

from __future__ import annotations

import os
import sys
import time

import pytest
from support.netns import Hosts, netns_unavailable

LEASE_MS = 2000
WAIT = 30.0  # generous: a loaded 2-core machine; passing runs take a few seconds
STARTUP = 60.0
PORT = 7447
SCRIPT = os.path.abspath(__file__)


@pytest.fixture
def hosts():
    why = netns_unavailable()
    if why is not None:
        pytest.skip(why)
    made = Hosts(["a", "b", "c"])
    try:
        made.link("a", "b", 1)
        made.link("a", "c", 2)
        yield made
    finally:
        made.delete()


def swarm(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *args]


LEASE = ("--cfg", f"transport/link/tx/lease:{LEASE_MS}", "--no-shm")
LOCAL = ("-e", f"tcp/127.0.0.1:{PORT}", *LEASE)


@pytest.mark.integration
def test_a_host_cut_off_is_noticed_the_others_carry_on_and_it_rejoins(
    hosts, start_process, record_property
):
    listen = ("-l", f"tcp/0.0.0.0:{PORT}")
    routers = {
        "a": start_process(hosts.argv("a", *swarm("router", "--id", "router-a", *listen, *LEASE)),
                           name="router a"),
        "b": start_process(hosts.argv("b", *swarm("router", "--id", "router-b", *listen, "-e",
                           f"tcp/{hosts.address['ab']}:{PORT}", *LEASE)), name="router b"),
        "c": start_process(hosts.argv("c", *swarm("router", "--id", "router-c", *listen, "-e",
                           f"tcp/{hosts.address['ac']}:{PORT}", *LEASE)), name="router c"),
    }  # fmt: skip
    for name, router in routers.items():
        router.wait_for_line(rf"router router-{name} ready", STARTUP)
    hub = routers["a"]
    hub.wait_for_lines([r"joined: router/router-b", r"joined: router/router-c"], WAIT)

    observers = {
        host: start_process(
            hosts.argv(host, *swarm("observer", "--id", f"o{host}", "--fov", "0", "2", "0", "1",
                                    *LOCAL)),
            name=f"observer o{host}",
        )
        for host in ("b", "c")
    }  # fmt: skip
    listener = start_process(
        hosts.argv("a", sys.executable, SCRIPT, "listen"),
        env={**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(SCRIPT))},
        name="listener",
    )  # (run as a script, it imports tests/support as the tests do)
    for host, observer in observers.items():
        observer.wait_for_line(rf"observer o{host} ready", STARTUP)
    listener.wait_for_line("listening", STARTUP)
    hub.wait_for_lines([r"joined: observer/ob", r"joined: observer/oc"], WAIT)
    world = start_process(
        hosts.argv("a", *swarm("world", "--flow", "double_gyre", "--dt", "0.1", "--particles", "50",
                               "--rate", "20", "--steps",
                               "100000", *LOCAL)),
        name="world",
    )  # fmt: skip
    world.wait_for_line("world ready", STARTUP)
    # Both observers on the far hosts sense the world on A, and A hears their batches.
    heard = wait_batches(listener, {"ob", "oc"})

    # Cut C off. A notices it, B carries on.
    cut_at = time.monotonic()
    hosts.set_link("c", up=False)
    listener.wait_for_line(r"left: observer/oc", WAIT)
    noticed_s = time.monotonic() - cut_at
    hub.wait_for_line(r"left: router/router-c", WAIT)
    before = heard["ob"]
    after = wait_batches(listener, {"ob"}, after=before + 1.0)  # a second of world time more
    assert after["ob"] > before
    assert noticed_s < LEASE_MS / 1000 * 3 + 5.0, f"noticed after {noticed_s:.1f} s"
    # No batch of oc reaches A while the link is down (the observer itself keeps running).
    assert observers["c"].returncode is None

    # Bring the link back: router C reconnects by itself, oc rejoins, its batches flow again.
    last_oc = heard["oc"]
    up_at = time.monotonic()
    hosts.set_link("c", up=True)
    hub.wait_for_line(r"joined: router/router-c", WAIT)
    listener.wait_for_line(r"joined: observer/oc", WAIT)
    back = wait_batches(listener, {"oc", "ob"}, after=max(after["ob"], last_oc))
    assert back["oc"] > last_oc
    rejoined_s = time.monotonic() - up_at
    record_property("cut_noticed_s", round(noticed_s, 3))
    record_property("rejoined_with_data_s", round(rejoined_s, 3))
    print(f"netns: cut noticed after {noticed_s:.2f} s; data again {rejoined_s:.2f} s after up")

    for process in (world, listener, *observers.values(), *routers.values()):
        code = process.stop()
        assert code == 0, f"{process.name} exited with {code}:\n{process.output[-2000:]}"


def wait_batches(listener, sources: set[str], after: float = -1.0) -> dict[str, float]:
    """Wait for a batch from each source with a world time > ``after``; the latest times."""
    latest: dict[str, float] = {}
    deadline = time.monotonic() + WAIT
    while not all(latest.get(s, -1.0) > after for s in sources):
        m = listener.wait_for_line(r"batch (\w+) t=(\S+)", max(deadline - time.monotonic(), 0.1))
        latest[m.group(1)] = float(m.group(2))
    return latest


def listen() -> int:
    """The listener on host A: prints every batch it hears and every presence change."""
    import threading

    import zenoh

    from swarm.wire import keys, schemas
    from swarm.wire.config import make_config
    from swarm.wire.presence import PresenceWatcher
    from swarm.wire.session import StopSignal

    lock = threading.Lock()

    def say(text: str) -> None:
        with lock:
            print(text, flush=True)

    def on_batch(sample) -> None:
        try:
            batch = schemas.ObservationBatch.from_bytes(sample.payload)
        except schemas.SchemaError as exc:
            say(f"bad batch: {exc}")
            return
        say(f"batch {batch.observer} t={batch.t:.6f}")

    config = make_config("client", connect=[f"tcp/127.0.0.1:{PORT}"], shared_memory=False)
    with StopSignal() as stop, zenoh.open(config) as session:
        watcher = PresenceWatcher(
            session,
            on_join=lambda p: say(f"joined: {p}"),
            on_leave=lambda p: say(f"left: {p}"),
        )
        subscriber = session.declare_subscriber(keys.ALL_OBSERVATIONS, on_batch)
        say("listening")
        stop.wait()
        subscriber.undeclare()
        watcher.close()
    return 0


if __name__ == "__main__":
    if sys.argv[1:] == ["listen"]:
        sys.exit(listen())
    sys.exit(f"usage: {sys.argv[0]} listen")
