"""`swarm play FILE.mcap`: publish a recording over zenoh again, in recorded time.

Each message goes out on its own key ``(log time - first log time) / --speed`` seconds
after the start, in file order (the recorder writes log times in order); recorded presence
tokens are declared and undeclared at their times, so a fresh ``swarm fusion`` waits for
the same live sources as the live one did and assembles the same snapshots. ``--keys``
selects key expressions; a process's presence is played with its keys
(``fleet/observer/**`` plays ``fleet/presence/observer/<id>`` too). A file that a crash cut
short is played up to its last whole chunk. ``read_recording`` and ``play`` are zenoh-free;
``serve`` publishes. docs/recording.md.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from swarm.wire import keys, recording, schemas

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
LINGER = 1.0  # s the session stays open after the last message


class RecordingError(ValueError):
    """A file that is not a recording this command can play."""


@dataclass(frozen=True)
class Recorded:
    """One recorded message: its key, whether it is a presence event, payload, log time."""

    key: str
    presence: bool
    payload: bytes
    log_ns: int
    encoding: str  # the zenoh encoding to publish it with


@dataclass
class ReadReport:
    """What reading found: messages per key, and whether the file ended early."""

    counts: dict[str, int] = field(default_factory=dict)
    truncated: str | None = None  # why reading stopped before the footer


def check_mcap(path: Path) -> None:
    """RecordingError unless ``path`` starts with the MCAP magic (OSError if unreadable)."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(
            f"{path} is not an MCAP file (no MCAP magic at its start); "
            "make one with swarm record or swarm up --record"
        )


def read_recording(path: Path, report: ReadReport) -> Iterator[Recorded]:
    """Every message of ``path`` in file order. A file without its footer (the recorder
    was killed) is read up to its last whole record; ``report.truncated`` says so."""
    from mcap.reader import NonSeekingReader

    check_mcap(path)
    with open(path, "rb") as f:
        messages = NonSeekingReader(f).iter_messages(log_time_order=False)
        while True:
            try:
                _, channel, message = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # struct, zstd and mcap errors of a cut-off record
                report.truncated = f"{type(exc).__name__}: {exc}"
                return
            presence = channel.metadata.get("zenoh") == recording.LIVELINESS
            if channel.message_encoding == recording.MESSAGE_ENCODING:
                encoding = schemas.ENCODING
            else:
                encoding = channel.metadata.get("zenoh_encoding", channel.message_encoding)
            report.counts[channel.topic] = report.counts.get(channel.topic, 0) + 1
            yield Recorded(channel.topic, presence, message.data, message.log_time, encoding)


def selected(item: Recorded, key_exprs: Sequence[str]) -> bool:
    """Whether ``--keys`` selects ``item``: its key matches one, or it is the presence of
    a process whose keys one covers."""
    if any(recording.key_intersects(e, item.key) for e in key_exprs):
        return True
    if not item.presence or not keys.PRESENCE.matches(item.key):
        return False
    owner = recording.owner_prefix(item.key)
    return any(recording.key_intersects(e, owner) for e in key_exprs)


class Stop(Protocol):
    """A threading.Event or a swarm.wire.session.StopSignal."""

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


@dataclass
class PlayStats:
    published: int = 0
    behind_s: float = 0.0  # the most a message went out after its time
    elapsed_s: float = 0.0


def play(
    items: Iterator[Recorded],
    publish: Callable[[Recorded], None],
    *,
    speed: float = 1.0,
    stop: Stop | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> PlayStats:
    """Publish ``items``, each ``(log time - first) / speed`` s after the first; a message
    that is late goes out at once (nothing is skipped). Stops early when ``stop`` is set."""
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"--speed must be a positive number, got {speed}")
    stop = stop if stop is not None else threading.Event()
    stats = PlayStats()
    started = clock()
    first: int | None = None
    for item in items:
        first = item.log_ns if first is None else first
        delay = started + (item.log_ns - first) / 1e9 / speed - clock()
        if delay > 0 and stop.wait(delay):
            break
        if stop.is_set():
            break
        stats.behind_s = max(stats.behind_s, -delay)
        publish(item)
        stats.published += 1
    stats.elapsed_s = clock() - started
    return stats


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="a recording")
    parser.add_argument(
        "--speed", type=float, default=1.0, help="times recorded time (1: as recorded)"
    )
    parser.add_argument(
        "--keys",
        nargs="+",
        metavar="KEY",
        help="play only these key expressions (default: every key); a process's presence "
        "token is played with its keys",
    )
    parser.add_argument(
        "--linger",
        type=float,
        default=LINGER,
        help="seconds to stay connected after the last message, so it is delivered",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        if not (math.isfinite(args.speed) and args.speed > 0):
            raise ValueError(f"--speed must be a positive number, got {args.speed}")
        if not (math.isfinite(args.linger) and args.linger >= 0):
            raise ValueError(f"--linger must be a number of seconds >= 0, got {args.linger}")
        key_exprs = [str(zenoh.KeyExpr(k)) for k in args.keys or ("**",)]
        conf = zenoh_config(args)
        check_mcap(args.recording)
    except (ValueError, ConfigError) as exc:  # RecordingError is a ValueError
        log.error("%s", exc)
        return 2
    except zenoh.ZError as exc:
        log.error("not a key expression: %s (e.g. fleet/observer/**)", exc)
        return 2
    except OSError as exc:
        log.error("cannot read %s: %s", args.recording, exc)
        return 1
    try:
        return serve(args.recording, conf, key_exprs, speed=args.speed, linger=args.linger)
    except SessionError as exc:
        log.error("%s", exc)
        return 1


def serve(
    path: Path,
    config: Any,
    key_exprs: Sequence[str],
    *,
    speed: float = 1.0,
    linger: float = LINGER,
    stop: threading.Event | None = None,
) -> int:
    """Play ``path`` until it ends (0), or a signal; 2 if ``key_exprs`` selected nothing.
    The session stays open ``linger`` s after the last message."""
    import zenoh

    from swarm.wire.session import StopSignal, open_session, undeclare

    report = ReadReport()
    publishers: dict[str, Any] = {}
    tokens: dict[str, Any] = {}
    with StopSignal(event=stop) as stopper, open_session(config) as session:

        def publish(item: Recorded) -> None:
            if item.presence:
                alive = recording.presence_alive(item.payload)
                if alive and item.key not in tokens:
                    tokens[item.key] = session.liveliness().declare_token(item.key)
                elif not alive:
                    undeclare(tokens.pop(item.key, None))
                return
            publisher = publishers.get(item.key)
            if publisher is None:
                publisher = publishers[item.key] = session.declare_publisher(
                    item.key,
                    encoding=item.encoding,
                    congestion_control=zenoh.CongestionControl.BLOCK,  # lose nothing
                    reliability=zenoh.Reliability.RELIABLE,
                )
            publisher.put(item.payload)

        log.info("player ready: %s at %gx (%s)", path, speed, " ".join(key_exprs))
        items = (i for i in read_recording(path, report) if selected(i, key_exprs))
        try:
            stats = play(items, publish, speed=speed, stop=stopper)
            # Zenoh drops what a closing session has not sent yet (55 of 164 messages at
            # 100x, measured): stay until the last puts are out.
            stopper.wait(linger)
        except schemas.SchemaError as exc:
            log.error("%s: a recorded presence event is malformed: %s", path, exc)
            return 1
        finally:
            undeclare(*tokens.values(), *publishers.values())
    if report.truncated:
        log.warning("%s ends early (%s): played up to its last whole chunk", path, report.truncated)
    if stats.published == 0 and not stopper.is_set():
        known = ", ".join(sorted(report.counts)) or "nothing"
        log.error(
            "no recorded key matches --keys %s; the file holds: %s", " ".join(key_exprs), known
        )
        return 2
    log.info(
        "play done: %d of %d messages in %.2f s (at most %.3f s behind)",
        stats.published, sum(report.counts.values()), stats.elapsed_s, stats.behind_s,
    )  # fmt: skip
    return 0
