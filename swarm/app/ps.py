"""`swarm ps`: list the live processes of the swarm (their presence tokens).

Connects as a client to the router (default: tcp/127.0.0.1:7447) and does not declare a
token of its own, so it lists only the processes that are really running.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from swarm.wire.config import ConfigError, add_zenoh_arguments, zenoh_config
from swarm.wire.keys import KeyExprError, validate_id

if TYPE_CHECKING:
    from swarm.wire.presence import Process

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--role", help="list only processes of this role")
    parser.add_argument(
        "--timeout", type=float, default=2.0, help="seconds to wait for replies (default: 2)"
    )
    add_zenoh_arguments(parser)


def format_table(processes: Sequence[Process]) -> str:
    """A two-column text table (ROLE, ID), header included."""
    rows = [("ROLE", "ID"), *((p.role, p.id) for p in processes)]
    width = max(len(role) for role, _ in rows)
    return "\n".join(f"{role:<{width}}  {pid}" for role, pid in rows) + "\n"


def run(args: argparse.Namespace) -> int:
    from swarm.wire.presence import live_processes
    from swarm.wire.session import SessionError, open_session

    try:
        if args.role is not None:
            validate_id(args.role, "role")
        conf = zenoh_config(args)
        with open_session(conf) as session:
            processes = live_processes(session, timeout=args.timeout, role=args.role)
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    except (ConfigError, KeyExprError) as exc:  # what was asked for is wrong: usage
        log.error("%s", exc)
        return 2
    sys.stdout.write(format_table(processes))
    sys.stdout.flush()
    return 0
