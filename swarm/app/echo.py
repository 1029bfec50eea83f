"""`swarm echo KEY`: every sample on a key expression, decoded, one line each (as
``ros2 topic echo`` does), or one JSON object a line with ``--json``.

The key's channel in the table (swarm.wire.recording) says how to decode it: a message
of ours is shown field by field (long arrays cut short; ``--json`` gives them whole),
MAVLink frames as their length and first bytes, presence tokens as ``alive``/``gone``.
``render`` is the zenoh-free part, shared with ``swarm get``. The data goes to stdout,
the log to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import time
from typing import Any

import numpy as np

from swarm.wire import fields, recording, schemas

log = logging.getLogger(__name__)

SHOWN = 6  # values of an array shown in a text line before "..."


def render(
    key: str,
    payload: bytes,
    *,
    presence: bool = False,
    message: type[schemas.Message] | None = None,
) -> tuple[str, dict[str, Any]]:
    """(text line, JSON object) of one sample on ``key``; ``message`` overrides the table's."""
    if presence:
        alive = recording.presence_alive(payload)
        return f"{key}: {'alive' if alive else 'gone'}", {"key": key, "alive": alive}
    cls = message if message is not None else recording.key_info(key).message
    if cls is None:
        text = (
            f"{key}: {len(payload)} bytes {payload[:16].hex()}{'...' if len(payload) > 16 else ''}"
        )
        return text, {"key": key, "bytes": payload.hex()}
    try:
        decoded = cls.from_bytes(payload)
    except schemas.SchemaError as exc:
        return f"{key}: not a valid {cls.__name__}: {exc}", {"key": key, "error": str(exc)}
    return f"{key}: {describe(decoded)}", {"key": key, "message": recording.to_json(decoded)}


def describe(record: fields.Record) -> str:
    """``kind field=value ...`` with long arrays cut short."""
    parts = [record.KIND] if isinstance(record, schemas.Message) else []
    for name, _ in fields.kinds_of(type(record)):
        parts.append(f"{name}={_short(getattr(record, name))}")
    return " ".join(parts)


def _short(value: Any) -> str:
    if isinstance(value, fields.Record):
        return "{" + describe(value) + "}"
    if isinstance(value, np.ndarray):
        if value.ndim > 1:
            return f"<{' x '.join(map(str, value.shape))} {value.dtype.name}>"
        return _short(value.tolist())
    if isinstance(value, list | tuple):
        shown = " ".join(_short(v) for v in value[:SHOWN])
        more = f" ... ({len(value)})" if len(value) > SHOWN else ""
        return f"[{shown}{more}]"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, dict) or hasattr(value, "items"):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in value.items()) + "}"
    return str(value)


def emit(line: str, obj: dict[str, Any], as_json: bool) -> None:
    sys.stdout.write((json.dumps(obj) if as_json else line) + "\n")
    sys.stdout.flush()


def check_key(expr: str) -> str:
    """``expr`` if it is a key expression that meets some channel of the table; else
    ValueError naming the known ones."""
    import zenoh

    try:
        expr = str(zenoh.KeyExpr(expr))
    except zenoh.ZError as exc:
        raise ValueError(f"{expr!r} is not a key expression: {exc}") from None
    known = recording.known_patterns()
    if not any(recording.key_intersects(expr, p) for p in known):
        raise ValueError(f"{expr} matches no key of the swarm; known: {', '.join(known)}")
    return expr


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("key", metavar="KEY", help="key expression (e.g. fleet/fusion/sets)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--count", type=int, metavar="N", help="exit after N samples")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        key = check_key(args.key)
        if args.count is not None and args.count < 1:
            raise ValueError(f"--count must be at least 1, got {args.count}")
        conf = zenoh_config(args)
    except (ValueError, ConfigError) as exc:
        log.error("%s", exc)
        return 2
    try:
        return serve(conf, key, as_json=args.json, count=args.count)
    except SessionError as exc:
        log.error("%s", exc)
        return 1


def serve(config: Any, key: str, *, as_json: bool = False, count: int | None = None) -> int:
    """Print samples on ``key`` until a signal (or ``count`` of them); returns 0."""
    import zenoh

    from swarm.wire.session import StopSignal, open_session, undeclare

    # Callbacks only queue (a slow one stalls the session); this thread decodes and prints.
    inbox: queue.Queue[tuple[str, bytes, bool]] = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            inbox.put((str(sample.key_expr), sample.payload.to_bytes(), False))

    def on_token(sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        inbox.put((str(sample.key_expr), recording.presence_payload(alive), True))

    printed = 0
    with StopSignal() as stopper, open_session(config) as session:
        declared = [
            session.declare_subscriber(key, on_sample),
            session.liveliness().declare_subscriber(key, on_token, history=True),
        ]
        log.info("echo ready: %s", key)
        try:
            while not stopper.is_set() and (count is None or printed < count):
                try:
                    sample_key, payload, presence = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                line, obj = render(sample_key, payload, presence=presence)
                obj["received"] = time.time()
                emit(line, obj, as_json)
                printed += 1
        finally:
            undeclare(*declared)
    return 0
