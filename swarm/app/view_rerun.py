"""The rerun side of the live view: its server, the page's URL, the layout, and entities as
rerun archetypes.

The server is the ``rerun`` program of the rerun-sdk wheel run as a child (``rerun
--serve-web``): unlike the SDK's own servers it takes a bind address, so the view can
listen on loopback only. rerun is imported only when a function needs it, so the rest of
the view (and its tests) load without the optional extra. docs/view.md says why rerun.
"""

from __future__ import annotations

import ctypes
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
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import quote

from swarm.app import view_entities as ve

log = logging.getLogger(__name__)

SERVER_START_TIMEOUT = 30.0
WILDCARD_BINDS = ("0.0.0.0", "::")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")  # rerun colours its log lines
_LOUD = re.compile(r"\b(WARN|ERROR)\b")


def grpc_url(host: str, grpc_port: int) -> str:
    """Where the data is: the server's gRPC proxy, as the SDK and the page name it."""
    return f"rerun+http://{url_host(host)}:{grpc_port}/proxy"


def page_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer, told where its data is (``?url=``)."""
    return f"http://{url_host(host)}:{web_port}/?url={quote(grpc_url(host, grpc_port), safe='')}"


def url_host(host: str) -> str:
    """A host as a URL writes it (an IPv6 address in brackets)."""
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
        env = {**os.environ, "XDG_CONFIG_HOME": self._config, "XDG_DATA_HOME": self._config}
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
            preexec_fn=_die_with_parent,  # before any zenoh thread exists: safe to fork
        )
        self._stderr: deque[str] = deque(maxlen=20)  # its last words, for an error message
        self._reader = threading.Thread(target=self._read, name="rerun-log", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stderr is not None
        for raw in self.popen.stderr:
            line = _ANSI.sub("", raw.rstrip())
            self._stderr.append(line)
            # Its own warnings and errors reach the view's log; the rest only with -v.
            log.log(logging.WARNING if _LOUD.search(line) else logging.DEBUG, "rerun: %s", line)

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
                said = self._stderr[-1] if self._stderr else "nothing"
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


def connect(server: RerunServer) -> Callable[[], None]:
    """Log to ``server`` from now on: the layout, then the map's y flip (north up: rerun's 2-D
    views draw y downwards). Returns the function that flushes and disconnects."""
    import rerun as rr

    rr.init("flowswarm", spawn=False)
    rr.connect_grpc(grpc_url(server.local, server.grpc_port))
    rr.send_blueprint(blueprint(), make_active=True)
    rr.log(ve.MAP, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    return rr.disconnect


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
            draw_order=entity.draw_order,
        )
    if isinstance(entity, ve.Lines):
        return rr.LineStrips2D(
            list(entity.strips),
            colors=list(entity.colours),
            radii=rr.Radius.ui_points(entity.radius),
            labels=list(entity.labels) if entity.labels else None,
            draw_order=entity.draw_order,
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
