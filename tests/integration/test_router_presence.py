"""The real router process, clients through it, presence tokens and `swarm ps`.

Every test has its own router on its own free port, multicast scouting off; waits are
on events or output lines with timeouts, never fixed sleeps.
"""

import queue
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from support import DEFAULT_TIMEOUT, REPO_ROOT, client_config, swarm_command, tcp_endpoint

from swarm.app.router import router_config, serve
from swarm.wire import keys, schemas
from swarm.wire.presence import PresenceWatcher, Process, declare_presence, live_processes
from swarm.wire.session import SessionError, StopSignal, open_session, run_until_signal

pytestmark = pytest.mark.integration

# A process that holds a presence token until it is killed.
HOLDER = """
import sys, threading
import zenoh
from swarm.wire.config import make_config
from swarm.wire.presence import declare_presence
with zenoh.open(make_config("client", connect=[sys.argv[1]], shared_memory=False)) as session:
    token = declare_presence(session, "test", "holder")
    print("holding", flush=True)
    threading.Event().wait()
"""


def run_ps(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        swarm_command("ps", *args),
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=DEFAULT_TIMEOUT,
    )


def table_rows(stdout: str) -> list[tuple[str, str]]:
    lines = stdout.splitlines()
    assert lines[0].split() == ["ROLE", "ID"]
    return [tuple(line.split()) for line in lines[1:]]


def test_two_clients_exchange_a_message_through_the_router(router, open_client):
    sender, receiver = open_client(router.endpoint), open_client(router.endpoint)
    # Client mode: each session is connected to this router and to nothing else.
    for session in (sender, receiver):
        assert [str(z) for z in session.info.routers_zid()] == [router.zid]
        assert session.info.peers_zid() == []

    received: queue.Queue = queue.Queue()
    subscriber = receiver.declare_subscriber(
        keys.ALL_OBSERVATIONS, lambda s: received.put((str(s.key_expr), s.payload.to_bytes()))
    )
    publisher = sender.declare_publisher(keys.observations_key("o1"), encoding=schemas.ENCODING)
    # The subscription reaches the sender through the router: wait until it matches.
    # (matching_status is a MatchingStatus object, always truthy: read its .matching.)
    matched = threading.Event()
    listener = publisher.declare_matching_listener(lambda m: m.matching and matched.set())
    assert publisher.matching_status.matching or matched.wait(DEFAULT_TIMEOUT)
    listener.undeclare()

    message = schemas.ObservationBatch(
        observer="o1",
        seq=1,
        t=2.0,
        stamp=time.time(),
        ids=np.arange(500),  # 12 KB: over the shared-memory threshold, which is off
        positions=np.random.default_rng(0).random((500, 2)),
        field_of_view=(0.0, 1.0, 0.0, 1.0),
    )
    publisher.put(message.to_bytes())
    key, payload = received.get(timeout=DEFAULT_TIMEOUT)
    assert keys.observer_from_key(key) == "o1"
    assert schemas.decode("observation_batch", payload) == message
    subscriber.undeclare()


def test_ps_lists_a_client_presence_token(router, open_client):
    session = open_client(router.endpoint)
    token = declare_presence(session, "observer", "o7")
    # Wait until the router knows the token: a watcher on another client hears it.
    # (History and live news come in no set order: wait for both tokens.)
    expected = {Process("observer", "o7"), Process("router", router.id)}
    with PresenceWatcher(open_client(router.endpoint)) as watcher:
        assert watcher.wait_until(lambda live: expected <= live, DEFAULT_TIMEOUT), watcher.live

    result = run_ps("-e", router.endpoint)
    assert result.returncode == 0, result.stderr
    rows = table_rows(result.stdout)
    assert ("observer", "o7") in rows
    assert ("router", router.id) in rows
    assert rows == sorted(rows)

    result = run_ps("-e", router.endpoint, "--role", "observer")
    assert result.returncode == 0, result.stderr
    assert table_rows(result.stdout) == [("observer", "o7")]
    token.undeclare()


def test_live_processes_lists_tokens_through_the_router(router, open_client):
    token = declare_presence(open_client(router.endpoint), "glider", "g1")
    watcher = PresenceWatcher(open_client(router.endpoint), role="glider")
    assert watcher.wait_for_join(Process("glider", "g1"), DEFAULT_TIMEOUT)
    session = open_client(router.endpoint)
    assert live_processes(session, timeout=5.0) == [
        Process("glider", "g1"),
        Process("router", router.id),
    ]
    assert live_processes(session, timeout=5.0, role="glider") == [Process("glider", "g1")]
    assert watcher.live == {Process("glider", "g1")}  # the role filter holds
    token.undeclare()
    assert watcher.wait_for_leave(Process("glider", "g1"), DEFAULT_TIMEOUT)


def test_ps_without_a_router_fails_at_once(free_port):
    started = time.monotonic()
    result = run_ps("-e", tcp_endpoint(free_port))
    assert result.returncode == 1
    # One line with the fix, and none of zenoh's Rust source paths.
    endpoint = tcp_endpoint(free_port)
    assert (
        f"no zenoh router answers at {endpoint}: start one with `swarm router -l {endpoint}`"
        in result.stderr
    )
    assert len(result.stderr.strip().splitlines()) == 1 and ".rs:" not in result.stderr
    assert result.stdout == ""
    assert time.monotonic() - started < 5.0


def test_a_killed_process_token_disappears(router, open_client, start_process):
    holder = Process("test", "holder")
    joined, left = queue.Queue(), queue.Queue()
    watcher = PresenceWatcher(open_client(router.endpoint), on_join=joined.put, on_leave=left.put)
    assert joined.get(timeout=DEFAULT_TIMEOUT) == Process("router", router.id)  # history

    process = start_process([sys.executable, "-c", HOLDER, router.endpoint], ready="holding")
    assert joined.get(timeout=DEFAULT_TIMEOUT) == holder
    assert watcher.wait_for_join(holder, 0)
    router.process.wait_for_line(r"joined: test/holder")

    killed = time.monotonic()
    assert process.kill() == -signal.SIGKILL
    assert left.get(timeout=DEFAULT_TIMEOUT) == holder
    assert time.monotonic() - killed < 3.0  # measured: tens of ms; the lease would be 10 s
    assert holder not in watcher.live
    router.process.wait_for_line(r"left: test/holder")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_router_exits_zero_on_signal(router, open_client, sig):
    session = open_client(router.endpoint)  # a connected client must not delay the exit
    declare_presence(session, "test", "client")
    router.process.wait_for_line(r"joined: test/client")
    assert router.process.stop(sig) == 0
    router.process.wait_for_line(rf"received {sig.name}, stopping")
    router.process.wait_for_line(r"router test-router stopped")


def test_router_on_a_taken_port_exits_1(router, start_process):
    second = start_process(swarm_command("router", "--id", "second", "-l", router.endpoint))
    assert second.wait() == 1
    assert f"{router.endpoint} is already in use" in second.output
    assert "pick a free port, e.g. `--router tcp/127.0.0.1:" in second.output
    assert ".rs:" not in second.output


def test_in_process_router_serves_until_stopped(free_port):
    """serve() in a thread, for tests that want a router without a process."""
    endpoint = tcp_endpoint(free_port)
    stop, ready = threading.Event(), threading.Event()
    result: list[int] = []
    thread = threading.Thread(
        target=lambda: result.append(
            serve(router_config([endpoint]), "inproc", stop=stop, ready=ready)
        )
    )
    thread.start()
    try:
        assert ready.wait(DEFAULT_TIMEOUT)
        with open_session(client_config(endpoint)) as session:
            assert live_processes(session) == [Process("router", "inproc")]
    finally:
        stop.set()
        thread.join(DEFAULT_TIMEOUT)
    assert result == [0]


def test_open_session_raises_session_error_without_router(free_port):
    with pytest.raises(SessionError, match="no zenoh router answers at"):
        with open_session(client_config(tcp_endpoint(free_port))):
            pass


def test_run_until_signal_ticks_at_its_rate_and_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    ticks: list[float] = []
    stop = threading.Event()

    def tick():
        ticks.append(time.monotonic())
        if len(ticks) == 5:
            stop.set()

    assert run_until_signal(tick, period=0.02, stop=stop) is None
    assert len(ticks) == 5
    assert 0.06 <= ticks[-1] - ticks[0] < 1.0
    assert signal.getsignal(signal.SIGTERM) is before


def test_stop_signal_records_the_signal_and_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignal() as stopper:
        signal.raise_signal(signal.SIGTERM)  # caught: does not end the test run
        assert stopper.wait(DEFAULT_TIMEOUT)
        assert stopper.received is signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before
