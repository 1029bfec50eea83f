"""The suite's fixtures; the helpers they use are in tests/support/ (``from support import
...``)."""

from __future__ import annotations

import re
import signal
import subprocess
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import pytest
from support import (
    DEFAULT_TIMEOUT,
    RunningProcess,
    client_config,
    pick_free_port,
    pick_free_ports,
    swarm_command,
    tcp_endpoint,
)

# --------------------------------------------------------------------------------------
# Compiled code


@pytest.fixture(scope="session", autouse=True)
def compiled_passes() -> None:
    """Compile the estimator's passes into their cache once, before any test starts a service
    process: on a fresh clone every process would otherwise compile them (seconds each)."""
    from estimator.compiled import warm_up

    warm_up()


# --------------------------------------------------------------------------------------
# Ports


@pytest.fixture
def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return pick_free_port()


@pytest.fixture
def free_ports() -> Callable[[int], list[int]]:
    """``free_ports(n)``: n distinct free TCP ports on 127.0.0.1."""
    return pick_free_ports


# --------------------------------------------------------------------------------------
# Processes


@pytest.fixture
def start_process() -> Iterator[Callable[..., RunningProcess]]:
    """``start_process(argv, ready=None, timeout=..., env=None, name=None)``.

    Starts a RunningProcess and, with ``ready``, waits for a line matching it. Processes
    still running when the test ends are stopped (SIGINT, then SIGKILL).
    """
    started: list[RunningProcess] = []

    def start(
        argv: Sequence[str],
        *,
        ready: str | re.Pattern[str] | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        env: dict[str, str] | None = None,
        name: str | None = None,
    ) -> RunningProcess:
        process = RunningProcess(argv, env=env, name=name)
        started.append(process)
        if ready is not None:
            process.wait_for_line(ready, timeout)
        return process

    yield start
    for process in started:
        if process.returncode is None:
            process.send_signal(signal.SIGINT)
    for process in started:
        try:
            process.popen.wait(DEFAULT_TIMEOUT)
        except subprocess.TimeoutExpired:
            process.popen.kill()
            process.popen.wait()


# --------------------------------------------------------------------------------------
# Zenoh


@dataclass(frozen=True)
class Router:
    """A router process started by the ``router`` fixture."""

    endpoint: str
    port: int
    id: str
    zid: str
    process: RunningProcess


@pytest.fixture
def router(free_port) -> Iterator[Router]:
    """A real ``swarm router`` on its own free port, ready; must exit 0 at teardown.

    A test may stop or kill it itself; the exit code is then the test's business.
    """
    endpoint = tcp_endpoint(free_port)
    process = RunningProcess(
        swarm_command("router", "--id", "test-router", "-l", endpoint, "--no-shm"),
        name=f"router :{free_port}",
    )
    try:
        ready = process.wait_for_line(r"router test-router ready .*zid (\w+)")
    except BaseException:
        process.kill()
        raise
    yield Router(endpoint, free_port, "test-router", ready.group(1), process)
    if process.returncode is None:
        code = process.stop(signal.SIGINT)
        assert code == 0, f"router exited with {code}; output:\n{process.output}"


@pytest.fixture
def open_client() -> Iterator[Callable[..., object]]:
    """``open_client(endpoint, ...) -> zenoh.Session`` in client mode, closed at teardown."""
    import zenoh

    sessions: list[zenoh.Session] = []

    def open_(*endpoints: str, **extra) -> zenoh.Session:
        session = zenoh.open(client_config(*endpoints, **extra))
        sessions.append(session)
        return session

    yield open_
    for session in reversed(sessions):
        session.close()
