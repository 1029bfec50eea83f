"""`swarm get SELECTOR`: ask a queryable once and print its replies decoded, one line
each (``--json``: one JSON object a line), as ``swarm echo`` prints samples.

``swarm get fleet/fusion/query`` prints the fusion's latest sets; ``--point X Y`` adds
points whose sets the reply labels (``--probabilities``: with each point's probability of
every set); ``swarm get 'fleet/observer/o1/history?after=2.5'``
prints an observer's kept batches. The reply's message comes from the channel table.
Exit code 1 when nothing answered or a reply is an error.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

import numpy as np

from swarm.app.echo import check_key, emit, render
from swarm.wire import recording, schemas

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("selector", metavar="SELECTOR", help="key expression[?parameters]")
    parser.add_argument(
        "--point",
        nargs=2,
        type=float,
        action="append",
        metavar=("X", "Y"),
        help="fleet/fusion/query: label this point too (repeatable)",
    )
    parser.add_argument(
        "--probabilities",
        action="store_true",
        help="fleet/fusion/query: each --point's probability of every set too",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait")
    add_zenoh_arguments(parser)


def query_payload(points: list[list[float]] | None, probabilities: bool = False) -> bytes | None:
    """The payload of a sets query with ``points`` (and their probabilities if asked), or
    None (no payload: the latest sets)."""
    if not points:
        if probabilities:
            raise ValueError("--probabilities needs at least one --point")
        return None
    query = schemas.SetsQuery(points=np.array(points, dtype=float), probabilities=probabilities)
    return query.to_bytes()


def reply_message(key: str) -> type[schemas.Message] | None:
    """The message a reply on ``key`` holds: its queryable's reply, or the data it serves."""
    channel = recording.channel_of(key)
    if channel is None:
        return None
    return recording.message_of(channel, reply=True) or recording.message_of(channel)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError, open_session

    key = args.selector.partition("?")[0]
    try:
        check_key(key)
        payload = query_payload(args.point, args.probabilities)
        if not args.timeout > 0:
            raise ValueError(f"--timeout must be positive, got {args.timeout}")
        conf = zenoh_config(args)
    except (ValueError, ConfigError) as exc:  # SchemaError is a ValueError
        log.error("%s", exc)
        return 2
    replies = errors = 0
    try:
        with open_session(conf) as session:
            options: dict[str, Any] = {"timeout": args.timeout}
            if payload is not None:
                options["payload"] = payload
            for reply in session.get(args.selector, **options):
                if reply.ok is None:
                    errors += 1
                    log.error("%s answered an error: %s", key, reply.err.payload.to_bytes()[:500])
                    continue
                sample = reply.ok
                reply_key = str(sample.key_expr)
                line, obj = render(
                    reply_key, sample.payload.to_bytes(), message=reply_message(reply_key)
                )
                emit(line, obj, args.json)
                replies += 1
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    if replies == 0 and errors == 0:
        log.error(
            "no reply to %s within %g s (is its service running? swarm ps)", key, args.timeout
        )
        return 1
    return 1 if errors else 0
