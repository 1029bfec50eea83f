"""The OS processes a launcher supervises: one (:class:`Child`) and groups of them.

A Child runs one ProcessPlan in a session of its own (a Ctrl-C in the terminal reaches
only its launcher), unbuffered and with the repository on its PYTHONPATH, and on Linux
with a parent-death signal: a launcher killed with SIGKILL takes its children with it
(``die_with_parent``); a thread reads
its output, writes each line to a :class:`LineSink` prefixed with the process's name and
matches the plan's ready and done lines. ``wait_ready``, ``stop_group`` and ``kill_all``
act on several at once: ``swarm up`` (swarm.app.launcher) and ``swarm bench soak`` share
them.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from typing import IO, Protocol

from swarm.app import REPO_ROOT
from swarm.app.scenario import ProcessPlan

log = logging.getLogger(__name__)

POLL = 0.05  # seconds between checks of a group's state
KILL_WAIT = 5.0  # seconds to wait after SIGKILL (and after SIGTERM, at most)


PR_SET_PDEATHSIG = 1  # prctl(2)


def _prctl() -> Callable[..., int] | None:
    """libc's prctl, looked up once here, before any fork; None where there is none."""
    if not os.uname().sysname == "Linux":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child get SIGKILL when its parent dies, however it
    dies (the launcher's own stop cannot run after a SIGKILL, and the child's own session
    keeps it from the terminal's signals). Linux ties that signal to the parent *thread*:
    a Child must be started by a thread that outlives it (the launcher's main thread).
    None where prctl is missing: children then outlive a killed launcher."""
    if _PRCTL is None:
        return None
    prctl, parent = _PRCTL, os.getpid()

    def preexec() -> None:  # runs in the child between fork and exec: nothing else here
        prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took hold
            os._exit(1)

    return preexec


class Stop(Protocol):
    """What ends a wait early: a threading.Event or a swarm.wire.session.StopSignal."""

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


class LineSink:
    """Writes ``name | line`` to a stream, one whole line at a time, from any thread."""

    def __init__(self, stream: IO[str], width: int):
        self.stream = stream
        self.width = width
        self._lock = threading.Lock()
        self._broken = False

    def write(self, name: str, line: str) -> None:
        text = f"{name:<{self.width}} | {line.rstrip(chr(10)).rstrip(chr(13))}\n"
        with self._lock:
            if self._broken:
                return
            try:
                self.stream.write(text)
                self.stream.flush()
            except (BrokenPipeError, ValueError, OSError):
                self._broken = True  # keep draining the children, print nothing more


class Child:
    """A started process: its output is read, prefixed and matched line by line."""

    def __init__(self, plan: ProcessPlan, sink: LineSink):
        self.plan = plan
        self.sink = sink
        self.ready = threading.Event()
        self.done = threading.Event()
        self.done_at: float | None = None
        self.eof = threading.Event()
        self.stop_requested = False
        self.signals_sent: list[str] = []
        self.exited_early = False
        self.finished = False  # a oneshot that exited 0 (and was logged)
        self._ready_re = re.compile(plan.ready) if plan.ready else None
        self._done_re = re.compile(plan.done) if plan.done else None
        self.started_at = time.monotonic()
        self.ready_at: float | None = None
        self.popen = subprocess.Popen(
            plan.argv,
            env=environment(plan),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            errors="replace",
            bufsize=1,
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )
        if self._ready_re is None:
            self._mark_ready()
        self._reader = threading.Thread(target=self._read, name=f"out {plan.name}", daemon=True)
        self._reader.start()
        log.debug("started %s (pid %d): %s", plan.name, self.popen.pid, " ".join(plan.argv))

    @property
    def name(self) -> str:
        return self.plan.name

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def _mark_ready(self) -> None:
        if not self.ready.is_set():
            self.ready_at = time.monotonic()
            self.ready.set()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        try:
            for line in self.popen.stdout:
                self.sink.write(self.name, line)
                if self._ready_re is not None and not self.ready.is_set():
                    if self._ready_re.search(line):
                        self._mark_ready()
                if self._done_re is not None and not self.done.is_set():
                    if self._done_re.search(line):
                        self.done_at = time.monotonic()
                        self.done.set()
        except (OSError, ValueError) as exc:
            log.debug("reading %s: %s", self.name, exc)
        finally:
            self.eof.set()

    def send(self, sig: signal.Signals) -> None:
        """Signal the process's group (its own session: the process and its children)."""
        if self.popen.poll() is not None:
            return
        self.signals_sent.append(sig.name)
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def join_output(self, timeout: float = 2.0) -> None:
        self._reader.join(timeout)


def environment(plan: ProcessPlan) -> dict[str, str]:
    """Ours, unbuffered, with the plan's variables and the repository first on PYTHONPATH
    (``python -m swarm.cli`` then works from any directory, installed or not)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **plan.env}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return env


def wait_ready(
    children: Sequence[Child],
    timeout: float,
    stop: Stop,
    check: Callable[[], None] | None = None,
) -> list[Child]:
    """Wait for the ready lines of ``children``; returns those still running without one
    when ``timeout`` seconds have passed or ``stop`` is set (empty: every one is ready or
    has exited). ``check`` runs first at every poll and may raise to end the wait."""
    deadline = time.monotonic() + timeout
    while True:
        if check is not None:
            check()
        waiting = [c for c in children if not c.ready.is_set() and c.poll() is None]
        if not waiting or stop.is_set() or time.monotonic() >= deadline:
            return waiting
        stop.wait(POLL)


def stop_group(children: Sequence[Child], grace: float) -> None:
    """Stop ``children`` together: SIGINT, then SIGTERM to those still running after
    ``grace`` seconds, then SIGKILL after at most KILL_WAIT more; then read the rest of
    their output."""
    for child in children:
        child.stop_requested = True
    escalation = (
        (signal.SIGINT, grace),
        (signal.SIGTERM, min(KILL_WAIT, grace)),
        (signal.SIGKILL, KILL_WAIT),
    )
    for sig, wait in escalation:
        running = [c for c in children if c.poll() is None]
        if not running:
            break
        if sig != signal.SIGINT:
            log.warning(
                "%s still running: sending %s", ", ".join(c.name for c in running), sig.name
            )
        for child in running:
            child.send(sig)
        deadline = time.monotonic() + wait
        while any(c.poll() is None for c in running) and time.monotonic() < deadline:
            time.sleep(POLL)  # not interruptible on purpose: we are stopping already
    for child in children:
        child.join_output()


def kill_all(children: Sequence[Child], wait: float = KILL_WAIT) -> None:
    """SIGKILL every child still running, then wait for each; log those that outlive it."""
    for child in children:
        child.send(signal.SIGKILL)
    for child in children:
        try:
            child.popen.wait(wait)
        except subprocess.TimeoutExpired:
            log.error("%s (pid %d) survived SIGKILL", child.name, child.pid)
