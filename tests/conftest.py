"""Helpers shared by the test suite, above all by the integration tests.

Integration tests start the real processes (``python -m swarm.cli ...``) on loopback,
each test on its own free port, wait for a line of their output or for an event with
a timeout (never a fixed sleep), stop them with a signal and check the exit code:

    def test_something(start_process, free_port):
        router = start_process(swarm_command("router", "-l", f"tcp/127.0.0.1:{free_port}"),
                               ready="ready")
        ...
        assert router.stop() == 0

Or use the ``router`` fixture, which does just that and checks the exit code itself.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# Generous: loaded CI machines are slow; passing tests never wait this long.
DEFAULT_TIMEOUT = 10.0


# --------------------------------------------------------------------------------------
# Ports


def pick_free_ports(count: int = 1, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct TCP ports the OS says are free now on ``host``.

    All sockets stay bound until every port is picked, so the ports are distinct.
    Another process could still take one before the test binds it; that race is rare
    with ephemeral ports and shows up as a clear "address in use" error.
    """
    with ExitStack() as stack:
        ports = []
        for _ in range(count):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            sock.bind((host, 0))
            ports.append(sock.getsockname()[1])
        return ports


def pick_free_port(host: str = "127.0.0.1") -> int:
    return pick_free_ports(1, host)[0]


def pick_free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port the OS says is free now on ``host`` (for a MAVLink udpin/udpout URL)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


@pytest.fixture
def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return pick_free_port()


@pytest.fixture
def free_ports() -> Callable[[int], list[int]]:
    """``free_ports(n)``: n distinct free TCP ports on 127.0.0.1."""
    return pick_free_ports


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


# --------------------------------------------------------------------------------------
# Processes


def swarm_command(*args: str) -> list[str]:
    """argv running ``swarm <args>`` with this interpreter (no installed script needed)."""
    return [sys.executable, "-m", "swarm.cli", *args]


class RunningProcess:
    """A child process whose stdout and stderr (merged) are read line by line.

    Started unbuffered in its own session (a Ctrl-C on pytest does not reach it; the
    fixture stops it). ``wait_for_line`` consumes lines in order: each call looks only
    at lines after the previous match.
    """

    def __init__(
        self,
        argv: Sequence[str],
        *,
        env: dict[str, str] | None = None,
        cwd: Path = REPO_ROOT,
        name: str | None = None,
        stdin: int = subprocess.DEVNULL,
    ):
        self.argv = list(argv)
        self.name = name or " ".join(self.argv[-3:])
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        full_env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO_ROOT), full_env.get("PYTHONPATH")) if p
        )
        self.popen = subprocess.Popen(
            self.argv,
            cwd=cwd,
            env=full_env,
            stdin=stdin,  # subprocess.PIPE for a process the test types into
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        self._lines: list[str] = []
        self._cursor = 0
        self._eof = False
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, name=f"read {self.name}", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    @property
    def output(self) -> str:
        """Everything the process printed so far."""
        with self._cond:
            return "".join(self._lines)

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._cond:
                self._lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait_for_line(
        self, pattern: str | re.Pattern[str], timeout: float = DEFAULT_TIMEOUT
    ) -> re.Match[str]:
        """The match of the first new line matching ``pattern`` (re.search).

        Fails the test, with the output so far, on timeout or if the process exits first.
        """
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._cursor < len(self._lines):
                    line = self._lines[self._cursor]
                    self._cursor += 1
                    if match := regex.search(line):
                        return match
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    break
                self._cond.wait(left)
        why = "exited" if self._eof else f"printed nothing matching within {timeout} s"
        pytest.fail(
            f"{self.name} {why} (waiting for {regex.pattern!r}; exit code "
            f"{self.popen.poll()}); output:\n{self.output}",
            pytrace=False,
        )

    def wait_for_lines(self, patterns: Sequence[str], timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until each pattern has matched a new line, in any order (one deadline)."""
        remaining = list(patterns)
        deadline = time.monotonic() + timeout
        while remaining:
            either = "|".join(f"(?:{p})" for p in remaining)
            line = self.wait_for_line(either, max(deadline - time.monotonic(), 0.1)).string
            remaining = [p for p in remaining if not re.search(p, line)]

    def send_signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def wait(self, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Wait for the exit code; fails the test (after a SIGKILL) on timeout."""
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            pytest.fail(
                f"{self.name} did not exit within {timeout} s (killed); output:\n{self.output}",
                pytrace=False,
            )
        self._reader.join(timeout=1.0)
        return code

    def stop(self, sig: int = signal.SIGINT, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Send ``sig`` (SIGINT: as Ctrl-C) and return the exit code."""
        self.send_signal(sig)
        return self.wait(timeout)

    def kill(self) -> int:
        """SIGKILL: the process gets no chance to clean up (as a crash)."""
        return self.stop(signal.SIGKILL)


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


def client_config(*endpoints: str, **extra):
    """A client-mode zenoh.Config connecting to ``endpoints``: no scouting, no shm.

    ``extra`` maps zenoh keys (with '/' written as '__') to Python values.
    """
    from swarm.wire.config import make_config

    return make_config(
        "client",
        connect=endpoints,
        shared_memory=False,
        extra={key.replace("__", "/"): value for key, value in extra.items()},
    )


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
