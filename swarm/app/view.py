"""`swarm view`: the live operator view, a web page any browser opens, with no internet.

A zenoh subscriber of the fusion's sets, every sensor role's messages and the planner's
mission statuses; each message is decoded with the channel table's decoder, drawn by
swarm.app.view_entities (pure) and logged to rerun, whose own server (swarm.app.view_rerun,
a child process) serves the web viewer (``--web-port``) and the data (``--grpc-port``) on
``--bind`` (loopback unless asked). The newest message of each key is drawn ``--rate``
times a second; a malformed one is counted and skipped. Runs until SIGINT/SIGTERM;
docs/view.md says how to open it.
"""

from __future__ import annotations

import argparse
import functools
import logging
import threading
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from swarm.app import view_entities as ve
from swarm.app import view_rerun as vr
from swarm.wire import keys, roles, schemas
from swarm.wire.rejects import RejectCounter

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

INSTALL_HINT = "swarm view needs the view extra: pip install 'flowswarm[view]' (rerun-sdk)"


# --------------------------------------------------------------------------------------
# What the view subscribes to: key, decoder, drawer.


@dataclass(frozen=True)
class Subscription:
    name: str
    key: str
    message: type[schemas.Message]
    draw: Callable[[Any], ve.Frame]


def subscriptions() -> tuple[Subscription, ...]:
    """The sets, each sensor role's channel (swarm.wire.roles), the mission statuses."""
    out = [Subscription("sets", keys.FUSION_SETS_KEY, schemas.CoherentSets, ve.sets_entities)]
    for role in roles.sources():
        assert role.source is not None
        source = role.source
        if source.message is schemas.ObservationBatch:
            draw: Callable[[Any], ve.Frame] = ve.observation_entities
        else:
            draw = functools.partial(ve.fix_entities, layer=f"{role.name}s")
        out.append(Subscription(role.name, source.channel.wildcard(), source.message, draw))
    drifts = ve.DriftTracks()  # the view draws from one thread: no lock needed
    out.append(
        Subscription("mission", keys.ALL_MISSION_STATUS, schemas.MissionStatus, drifts.entities)
    )
    return tuple(out)


# --------------------------------------------------------------------------------------
# The zenoh side.


class Drawer:
    """Decodes, draws and logs one payload of a subscription; a malformed message (or one
    the viewer cannot take) is counted by reason and skipped, never raised."""

    def __init__(self, draw: Callable[[ve.Frame], None] = vr.log_frame):
        self._draw = draw
        self.rejects = RejectCounter(log, "skipped a message")
        self.drawn: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, sub: Subscription, payload: bytes) -> bool:
        try:
            frame = sub.draw(sub.message.from_bytes(payload))
        except schemas.SchemaError as exc:
            self.rejects(f"{sub.name}: {exc.field}", exc)
            return False
        try:
            self._draw(frame)
        except Exception as exc:  # one odd message must not end the view
            self.rejects(f"{sub.name}: not drawn", f"{type(exc).__name__}: {exc}")
            return False
        with self._lock:
            self.drawn[sub.name] = self.drawn.get(sub.name, 0) + 1
        return True

    def status_line(self) -> str:
        with self._lock:
            drawn = ", ".join(f"{k}={v}" for k, v in sorted(self.drawn.items())) or "nothing yet"
        return f"status: drawn {drawn}; skipped={self.rejects.total}"


class LatestByKey:
    """One subscription's mailbox: the newest payload of each key (each observer, each boat).

    The page's viewer ingests data as fast as it draws, which with a software rasterizer is
    a few frames a second: drawing every message of a 10 Hz swarm would leave it minutes
    behind. So the view draws the newest message of each key at ``--rate``, and counts the
    ones it skipped (``superseded``). ``put`` only swaps a reference: a zenoh callback can
    call it without stalling the session.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self.superseded = 0

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            if key in self._latest:
                self.superseded += 1
            self._latest[key] = payload

    def take_all(self) -> list[bytes]:
        with self._lock:
            out = list(self._latest.values())
            self._latest.clear()
        return out


class Viewer:
    """Subscribes to every Subscription (callbacks only keep the newest payload of each
    key) and, from one worker thread, hands them to the Drawer ``rate`` times a second."""

    def __init__(self, session: zenoh.Session, rate: float, drawer: Drawer | None = None):
        self.drawer = drawer if drawer is not None else Drawer()
        self.period = 1.0 / rate
        self._stop = threading.Event()
        self._boxes = [(sub, LatestByKey()) for sub in subscriptions()]
        self._subscribers = [
            session.declare_subscriber(sub.key, _keep_latest(box)) for sub, box in self._boxes
        ]
        self._thread = threading.Thread(target=self._work, name="view", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while not self._stop.wait(self.period):
            for sub, box in self._boxes:
                for payload in box.take_all():
                    self.drawer(sub, payload)

    def status_line(self) -> str:
        superseded = sum(box.superseded for _, box in self._boxes)
        return f"{self.drawer.status_line()} superseded={superseded}"

    def close(self) -> None:
        from swarm.wire.session import undeclare

        undeclare(*self._subscribers)
        self._stop.set()
        self._thread.join(5.0)


def _keep_latest(box: LatestByKey) -> Callable[[Any], None]:
    def on_sample(sample: Any) -> None:
        try:
            box.put(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # a callback must never raise into zenoh
            log.exception("view: cannot keep a sample")

    return on_sample


# --------------------------------------------------------------------------------------
# `swarm up SCENARIO --view`.

VIEW_PROCESS = "view"


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        raise ValueError(message)


def scenario_with_view(scenario: Any, options: str = "") -> Any:
    """``scenario`` (a swarm.app.scenario.Scenario) with the view as one more supervised
    process, a client of its router, given swarm view's ``options`` (one shell-quoted
    string); it runs until Ctrl-C or its duration, not until the world is done, so that the
    page stays open. ScenarioError for options swarm view refuses or a secure scenario."""
    import dataclasses
    import shlex

    from swarm.app.scenario import ScenarioError
    from swarm.app.scenario.model import ProcessSpec

    if scenario.security is not None:
        raise ScenarioError(
            "--view", "not with a [security] scenario: run swarm view with a certificate"
        )
    try:
        argv = shlex.split(options)
        parser = _RaisingParser(prog="swarm view", add_help=False)
        add_arguments(parser)
        parser.parse_args(argv)
    except ValueError as exc:
        raise ScenarioError("--view", f"{exc} (options of swarm view, quoted as one)") from None
    view = ProcessSpec(
        name=VIEW_PROCESS, role="process", swarm="view", args=tuple(argv), ready=r"view ready"
    )
    return dataclasses.replace(scenario, processes=(*scenario.processes, view), until="duration")


# --------------------------------------------------------------------------------------
# The command.


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 1..65535, got {value}")
    return value


def _positive_rate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value <= 100:
        raise argparse.ArgumentTypeError(f"a rate is in (0, 100] Hz, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument(
        "--web-port", type=_port, default=9090, help="port of the web page (default 9090)"
    )
    parser.add_argument(
        "--grpc-port",
        type=_port,
        default=9876,
        help="port the page reads its data from (default 9876); a browser needs both",
    )
    parser.add_argument(
        "--bind",
        default="127.0.0.1",
        metavar="ADDRESS",
        help="address both ports listen on (default 127.0.0.1: this machine only); "
        "--bind 0.0.0.0 lets a browser on another host open the view",
    )
    parser.add_argument(
        "--host",
        metavar="NAME",
        help="host name or address in the printed URL (default: the bind address, or this "
        "machine's name with --bind 0.0.0.0)",
    )
    parser.add_argument(
        "--rate",
        type=_positive_rate,
        default=2.0,
        metavar="HZ",
        help="draw the newest message of each key this often (default 2): a page's viewer "
        "without a GPU keeps up with a few updates a second",
    )
    parser.add_argument(
        "--memory-limit",
        default="25%",
        metavar="SIZE",
        help="history the server keeps for a page opened late, e.g. 2GiB (default 25%% of RAM)",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace, *, stop: threading.Event | None = None) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import (
        SessionError,
        StatusLogger,
        StopSignal,
        open_session,
        run_until_signal,
    )

    if args.web_port == args.grpc_port:
        log.error(
            "--web-port and --grpc-port are both %d: give them different ports", args.web_port
        )
        return 2
    try:
        import rerun  # noqa: F401  (the optional extra)
    except ImportError:
        log.error("%s", INSTALL_HINT)
        return 2
    try:
        config = zenoh_config(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    with StopSignal(event=stop) as stopper, ExitStack() as stack:
        server = vr.RerunServer(args.bind, args.web_port, args.grpc_port, args.memory_limit)
        stack.callback(server.close)
        try:
            server.wait_listening()
        except RuntimeError as exc:
            log.error("%s", exc)
            return 1
        stack.callback(vr.connect(server))
        try:
            session = stack.enter_context(open_session(config))
        except SessionError as exc:
            log.error("%s", exc)
            return 1
        viewer = Viewer(session, args.rate)
        stack.callback(viewer.close)
        url = vr.page_url(vr.shown_host(args.bind, args.host), args.web_port, args.grpc_port)
        log.info("view ready: open %s", url)
        run_until_signal(StatusLogger(viewer, log), period=5.0, stop=stopper)
        log.info("%s", viewer.status_line())
    return 0
