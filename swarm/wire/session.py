"""What every process of the swarm does the same way: open a session, stop on a signal.

A node enters ``StopSignal`` first, then opens its session (``open_session``), declares
what it needs, logs that it is ready and blocks in ``run_until_signal``; then it closes
everything and exits 0. ``StatusLogger`` is the usual tick: a status line when it changed.
docs/presence.md explains why the signals come first and what the router log lines mean."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, nullcontext
from types import FrameType
from typing import Any

import zenoh

from swarm.wire import errors
from swarm.wire.config import config_value, describe_config

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class SessionError(errors.ActionableError, RuntimeError):
    """A zenoh session that could not be opened (no router, refused, bad listener); its
    message is one line with the fix (swarm.wire.errors)."""


@contextmanager
def open_session(config: zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a zenoh session and close it on exit, whatever happens inside.

    Raises SessionError when zenoh refuses (in client mode: at once if no router
    answers). Do not fork while it is open: the child's session would be dead.
    """
    described = describe_config(config)
    try:
        session = zenoh.open(config)
    except Exception as exc:  # zenoh.ZError, with the reason in its text
        reason = str(exc)
        free = errors.free_tcp_port() if "Address already in use" in reason else None
        connect = config_value(config, "connect/endpoints")
        endpoints = [str(e) for e in connect] if isinstance(connect, list) else []
        raise SessionError(errors.zenoh_open_message(reason, described, endpoints, free)) from None
    log.debug("session %s open (%s)", session.info.zid(), described)
    listener: Any = None
    try:
        listener = watch_routers(session)
    except Exception as exc:  # an older zenoh without transport events: only less logging
        log.debug("no transport events: %s", exc)
    try:
        yield session
    finally:
        if listener is not None:
            try:
                listener.undeclare()
            except Exception as exc:
                log.debug("transport listener undeclare: %s", exc)
        session.close()
        log.debug("session closed")


def watch_routers(
    session: zenoh.Session,
    on_change: Callable[[str, bool], object] | None = None,
    *,
    quiet: bool = False,
) -> object:
    """Log (unless ``quiet``: open_session logs them already) and pass to
    ``on_change(zid, connected)`` every router this session loses or is connected to
    after it opened. Keep the returned listener referenced."""

    def on_event(event: object) -> None:
        try:
            transport = event.transport  # type: ignore[attr-defined]
            if transport.whatami != zenoh.WhatAmI.ROUTER:
                return  # a router's own clients: its presence watcher logs them
            connected = event.kind == zenoh.SampleKind.PUT  # type: ignore[attr-defined]
            zid = str(transport.zid)
            if not quiet:
                if connected:
                    log.info("zenoh: connected to router %s", zid)
                else:
                    log.warning("zenoh: lost router %s", zid)
            if on_change is not None:
                on_change(zid, connected)
        except Exception:  # never raise into zenoh
            log.exception("transport event handler failed")

    return session.info.declare_transport_events_listener(on_event, history=False)


class StopSignal:
    """Notes SIGINT/SIGTERM while installed and remembers which signal came.

    Used as a context manager, it installs its handlers on entry (main thread only;
    elsewhere it only waits on its event) and restores the previous ones on exit. After
    the first signal the previous handlers are back, so a second Ctrl-C forces the
    usual KeyboardInterrupt if shutting down hangs. The handler only records the signal
    (taking a lock there could deadlock with the code it interrupted); ``wait`` polls
    for it every POLL seconds and then sets the event for other threads.
    """

    POLL = 0.05

    def __init__(
        self,
        signals: Iterable[signal.Signals] = STOP_SIGNALS,
        event: threading.Event | None = None,
    ):
        self.signals = tuple(signals)
        self.event = event if event is not None else threading.Event()
        self.received: signal.Signals | None = None
        self._previous: dict[signal.Signals, object] = {}

    def __enter__(self) -> StopSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self._previous[sig] = signal.signal(sig, self._handle)
        else:
            log.debug("not in the main thread: stopping on the event only")
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._restore()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.received = signal.Signals(signum)
        self._restore()

    def _restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous.clear()

    def is_set(self) -> bool:
        if self.received is not None and not self.event.is_set():
            log.info("received %s, stopping", self.received.name)
            self.event.set()
        return self.event.is_set()

    def set(self) -> None:
        """Stop without a signal (tests, another thread)."""
        self.event.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until stopped (True) or ``timeout`` seconds have passed (False)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            left = self.POLL if deadline is None else deadline - time.monotonic()
            if left <= 0:
                return False
            self.event.wait(min(left, self.POLL))
        return True


def run_until_signal(
    tick: Callable[[], object] | None = None,
    period: float = 1.0,
    *,
    stop: StopSignal | threading.Event | None = None,
    signals: Iterable[signal.Signals] = STOP_SIGNALS,
) -> signal.Signals | None:
    """Block until SIGINT/SIGTERM (or ``stop`` is set), calling ``tick()`` every ``period`` s.

    Pass a StopSignal entered before the node announced itself ready, so a signal sent
    right after the ready line is not lost; a plain Event (set by another thread) or
    None installs a StopSignal for the duration of the loop. Ticks keep a fixed rate (no
    drift); when one overruns, the missed ticks are skipped, not bunched. Returns the
    signal that stopped the loop, or None if the event did.
    """
    if period <= 0:
        raise ValueError(f"period must be positive, got {period}")
    scope = nullcontext(stop) if isinstance(stop, StopSignal) else StopSignal(signals, stop)
    with scope as stopper:
        next_tick = time.monotonic()
        while not stopper.is_set():
            if tick is None:
                stopper.wait()
                break
            tick()
            next_tick += period
            now = time.monotonic()
            if next_tick < now:
                skipped = int((now - next_tick) // period) + 1
                log.debug("tick overran: skipping %d tick(s)", skipped)
                next_tick += skipped * period
            stopper.wait(next_tick - now)
        return stopper.received


class StatusLogger:
    """A tick for ``run_until_signal``: logs ``service.status_line()`` unless it is the line
    logged last (nothing new: stay quiet)."""

    def __init__(self, service: Any, logger: logging.Logger = log):
        self._service, self._logger, self._last = service, logger, ""

    def __call__(self) -> None:
        line = self._service.status_line()
        if line != self._last:
            self._logger.info("%s", line)
            self._last = line


def undeclare(*entities: Any) -> None:
    """Undeclare zenoh entities (publishers, subscribers, queryables, tokens) in order,
    skipping None; one that fails (its session already closed) is logged, not raised."""
    for entity in entities:
        if entity is None:
            continue
        try:
            entity.undeclare()
        except Exception as exc:  # the session may be closed already
            log.debug("undeclare %s: %s", type(entity).__name__, exc)
