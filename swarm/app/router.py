"""`swarm router`: the zenoh router every process of the swarm connects to.

There is no standalone zenohd on the registries these machines reach, so the router is
the Python package's router mode in a process of our own. It declares its own presence
token, logs who joins and leaves, and runs until SIGINT or SIGTERM, then exits 0.

A secure router (deploy/secure.toml) listens on ``tls/...`` with ``--tls-ca``,
``--tls-cert`` and ``--tls-key`` (mutual TLS: clients without a certificate of that CA are
refused) and enforces access control, given as ``--acl FILE`` (the JSON5
``access_control`` object that ``swarm certs`` writes) or as ``--cfg access_control:...``.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from swarm.wire.config import (
    DEFAULT_ROUTER_ENDPOINT,
    ConfigError,
    add_zenoh_arguments,
    describe_config,
    make_config,
    zenoh_config,
)
from swarm.wire.keys import KeyExprError, validate_id

log = logging.getLogger(__name__)

ROLE = "router"


def router_config(
    listen: Iterable[str] = (DEFAULT_ROUTER_ENDPOINT,),
    *,
    connect: Iterable[str] = (),
    shared_memory: bool | None = None,
    extra: Mapping[str, Any] | None = None,
    cfg: Sequence[tuple[str, str]] = (),
) -> zenoh.Config:
    """A router-mode config listening on ``listen``, multicast scouting off (for tests)."""
    return make_config("router", connect, listen, shared_memory=shared_memory, extra=extra, cfg=cfg)


def serve(
    config: zenoh.Config,
    router_id: str = "router",
    *,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Run a router until SIGINT/SIGTERM (main thread) or ``stop`` is set; returns 0.

    ``ready`` is set once the router listens and its token is declared (for a router
    run in a thread of a test). Raises SessionError if the router cannot start (e.g.
    its port is taken).
    """
    from swarm.wire.presence import PresenceWatcher, declare_presence
    from swarm.wire.session import StopSignal, open_session, run_until_signal

    validate_id(router_id, "router id")
    with StopSignal(event=stop) as stopper, open_session(config) as session:
        token = declare_presence(session, ROLE, router_id)
        lines = PresenceLines()
        watcher = PresenceWatcher(
            session,
            on_join=lambda p: lines.log("joined", p),
            on_leave=lambda p: lines.log("left", p),
        )
        zid = session.info.zid()
        log.info("router %s ready (%s, zid %s)", router_id, describe_config(config), zid)
        if ready is not None:
            ready.set()
        try:
            run_until_signal(stop=stopper)
        finally:
            watcher.close()
            token.undeclare()
    log.info("router %s stopped", router_id)
    return 0


class PresenceLines:
    """The router's join and leave lines, throttled per cause, as the fusion's are: anyone
    may declare 1,000 tokens, and 2,000 lines of them would drown the router's log."""

    def __init__(self, interval: float = 5.0, burst: int = 20):
        from swarm.wire.rejects import LogThrottle

        self._throttle = LogThrottle(interval, burst=burst)

    def log(self, change: str, process: object) -> None:
        left_out = self._throttle.allow(change)
        if left_out is not None:
            more = f" ({left_out} more {change} since, not logged)" if left_out else ""
            log.info("%s: %s%s", change, process, more)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default="router", help="presence id (default: router)")
    parser.add_argument(
        "--acl",
        type=Path,
        metavar="FILE",
        help="access control: a JSON5 file holding zenoh's access_control object "
        "(swarm certs writes one); --cfg access_control:... overrides it",
    )
    add_zenoh_arguments(
        parser,
        default_mode="router",
        default_connect=(),
        default_listen=(DEFAULT_ROUTER_ENDPOINT,),
        mode_flag=False,
    )


def run(args: argparse.Namespace) -> int:
    from swarm.wire.session import SessionError

    try:
        if args.acl is not None:
            try:
                text = args.acl.read_text(encoding="utf-8")
            except OSError as exc:
                raise ConfigError(f"--acl: cannot read {str(args.acl)!r}: {exc}") from None
            args.cfg = [("access_control", text), *args.cfg]
        config = zenoh_config(args)
        _log_security(config)
        return serve(config, args.id)
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    except (ConfigError, KeyExprError) as exc:  # what was asked for is wrong: usage
        log.error("%s", exc)
        return 2


def _log_security(config: zenoh.Config) -> None:
    """One line saying whether mutual TLS and access control are on (they are silent)."""
    try:
        acl = json.loads(config.get_json("access_control"))
        mtls = json.loads(config.get_json("transport/link/tls/enable_mtls"))
    except Exception:  # a key this zenoh does not have: say nothing rather than fail
        return
    if acl.get("enabled"):
        log.info(
            "access control on: default %s, %d rules, %d subjects",
            acl.get("default_permission"),
            len(acl.get("rules") or []),
            len(acl.get("subjects") or []),
        )
    if mtls:
        log.info("mutual TLS on: clients must show a certificate of the CA")
