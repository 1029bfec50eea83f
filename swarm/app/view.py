"""`swarm view`: the live operator view, a web page any browser opens, with no internet.

A zenoh subscriber of the fusion's sets, every sensor role's messages and the planner's
mission statuses; each message is decoded with the channel table's decoder, drawn by
swarm.app.view_entities (pure) and logged to rerun. rerun's own server (the ``rerun`` CLI
of the rerun-sdk wheel, a child process) serves the web viewer (``--web-port``) and the
data (``--grpc-port``) on ``--bind`` (loopback unless asked). The newest message of each
key is drawn ``--rate`` times a second; a malformed one is counted and skipped. Runs until
SIGINT/SIGTERM; docs/view.md says how to open it.
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

from swarm.app import view_entities as ve
from swarm.wire import keys, roles, schemas
from swarm.wire.rejects import RejectCounter

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

INSTALL_HINT = "swarm view needs the view extra: pip install 'flowswarm[view]' (rerun-sdk)"
SERVER_START_TIMEOUT = 30.0
WILDCARD_BINDS = ("0.0.0.0", "::")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")  # rerun colours its log lines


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
    out.append(
        Subscription("mission", keys.ALL_MISSION_STATUS, schemas.MissionStatus, ve.mission_entities)
    )
    return tuple(out)


# --------------------------------------------------------------------------------------
# The rerun side.


def page_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer, told where its data is (``?url=``)."""
    source = f"rerun+http://{_url_host(host)}:{grpc_port}/proxy"
    return f"http://{_url_host(host)}:{web_port}/?url={quote(source, safe='')}"


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def shown_host(bind: str, host: str | None) -> str:
    """The host name the printed URL uses: ``--host``, else the bind address, else (bound to
    every interface) this machine's name."""
    if host:
        return host
    return socket.gethostname() if bind in WILDCARD_BINDS else bind


def rerun_cli() -> Path:
    """The ``rerun`` program shipped in the rerun-sdk wheel (rerun_cli package)."""
    import rerun_cli  # type: ignore[import-not-found]

    return Path(rerun_cli.__file__).parent / "rerun"


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM it when the view dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class RerunServer:
    """The ``rerun --serve-web`` child: web viewer and gRPC proxy on ``bind``.

    Its analytics are disabled in a config directory of its own (never the user's), so it
    makes no connection beyond the ones the page opens.
    """

    def __init__(self, bind: str, web_port: int, grpc_port: int, memory_limit: str):
        self.bind, self.web_port, self.grpc_port = bind, web_port, grpc_port
        self._config = tempfile.mkdtemp(prefix="swarm-view-")
        env = {**os.environ, "XDG_CONFIG_HOME": self._config}
        exe = str(rerun_cli())
        subprocess.run(
            [exe, "analytics", "disable"], env=env, capture_output=True, timeout=30, check=False
        )
        argv = [exe, "--serve-web", "--bind", bind, "--port", str(grpc_port)]
        argv += ["--web-viewer-port", str(web_port), "--server-memory-limit", memory_limit]
        argv += ["--newest-first"]  # a page opened late shows the present first, then history
        self.popen = subprocess.Popen(
            argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            # Its own session: a Ctrl-C (or the launcher's signal to the view's group) reaches
            # the view only, which flushes its data, then stops the server.
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        self._stderr: list[str] = []
        self._reader = threading.Thread(target=self._read, name="rerun-log", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stderr is not None
        for line in self.popen.stderr:
            self._stderr.append(line.rstrip())
            log.debug("rerun: %s", line.rstrip())

    @property
    def local(self) -> str:
        """Where this process reaches the servers."""
        return "127.0.0.1" if self.bind in WILDCARD_BINDS else self.bind

    def wait_listening(self, timeout: float = SERVER_START_TIMEOUT) -> None:
        """Until both ports accept connections; RuntimeError (with rerun's last words) if it
        exits or takes longer."""
        deadline = time.monotonic() + timeout
        waiting = [self.web_port, self.grpc_port]
        while waiting:
            if self.popen.poll() is not None:
                self._reader.join(2.0)
                said = _ANSI.sub("", self._stderr[-1]) if self._stderr else "nothing"
                raise RuntimeError(
                    f"the rerun server could not serve on {self.bind} ports {self.web_port}/"
                    f"{self.grpc_port}: {said[-300:]} (choose others: --web-port, --grpc-port)"
                )
            if time.monotonic() > deadline:
                raise RuntimeError(f"the rerun server did not listen within {timeout:g} s")
            try:
                with socket.create_connection((self.local, waiting[0]), timeout=0.5):
                    waiting.pop(0)
            except OSError:
                time.sleep(0.1)

    def close(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(10.0)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        shutil.rmtree(self._config, ignore_errors=True)


def blueprint() -> Any:
    """The layout: the map beside the three time series."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            # Origin "/" so that the y flip logged on "world" applies (an origin's own
            # transform does not).
            rrb.Spatial2DView(name="flow", origin="/", contents=[f"/{ve.MAP}/**"]),
            rrb.Vertical(
                rrb.TimeSeriesView(name="dominant eigenvalues", origin=f"/{ve.EIGENVALUES}"),
                rrb.TimeSeriesView(name="fusion latency (ms)", origin=f"/{ve.LATENCY}"),
                rrb.TimeSeriesView(name="boat energy (effort, m^2/s)", origin=f"/{ve.ENERGY}"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def archetype(entity: ve.Entity) -> Any:
    """The rerun archetype of one entity of view_entities."""
    import rerun as rr

    if isinstance(entity, ve.Points):
        return rr.Points2D(
            entity.positions,
            colors=entity.colours,
            radii=rr.Radius.ui_points(entity.radius),
            labels=list(entity.labels) if entity.labels else None,
        )
    if isinstance(entity, ve.Lines):
        return rr.LineStrips2D(
            list(entity.strips),
            colors=list(entity.colours),
            radii=rr.Radius.ui_points(entity.radius),
            labels=list(entity.labels) if entity.labels else None,
        )
    if isinstance(entity, ve.Boxes):
        return rr.Boxes2D(
            mins=entity.mins, sizes=entity.sizes, colors=entity.colour, labels=list(entity.labels)
        )
    if isinstance(entity, ve.Scalar):
        return rr.Scalars(entity.value)
    raise TypeError(f"no archetype for {type(entity).__name__}")


def log_frame(frame: ve.Frame) -> None:
    import rerun as rr

    rr.set_time("stamp", timestamp=frame.stamp)
    for entity in frame.entities:
        if isinstance(entity, ve.Raster):
            # The image's pixels laid on the map: translation and scale from the cell grid.
            rr.log(
                entity.path,
                rr.Transform3D(
                    translation=[*entity.origin, 0.0], scale=[entity.cell, entity.cell, 1.0]
                ),
                rr.Image(entity.rgba, draw_order=ve.REGION_DRAW_ORDER),
            )
        else:
            rr.log(entity.path, archetype(entity))


# --------------------------------------------------------------------------------------
# The zenoh side.


class Drawer:
    """Decodes, draws and logs one payload of a subscription; a malformed message (or one
    the viewer cannot take) is counted by reason and skipped, never raised."""

    def __init__(self, draw: Callable[[ve.Frame], None] = log_frame):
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
        import rerun as rr
    except ImportError:
        log.error("%s", INSTALL_HINT)
        return 2
    try:
        config = zenoh_config(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    with StopSignal(event=stop) as stopper, ExitStack() as stack:
        server = RerunServer(args.bind, args.web_port, args.grpc_port, args.memory_limit)
        stack.callback(server.close)
        try:
            server.wait_listening()
        except RuntimeError as exc:
            log.error("%s", exc)
            return 1
        rr.init("flowswarm", spawn=False)
        rr.connect_grpc(f"rerun+http://{_url_host(server.local)}:{args.grpc_port}/proxy")
        stack.callback(rr.disconnect)
        rr.send_blueprint(blueprint(), make_active=True)
        rr.log(ve.MAP, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # north up
        try:
            session = stack.enter_context(open_session(config))
        except SessionError as exc:
            log.error("%s", exc)
            return 1
        viewer = Viewer(session, args.rate)
        stack.callback(viewer.close)
        url = page_url(shown_host(args.bind, args.host), args.web_port, args.grpc_port)
        log.info("view ready: open %s", url)
        run_until_signal(StatusLogger(viewer, log), period=5.0, stop=stopper)
        log.info("%s", viewer.status_line())
    return 0
