"""`swarm record`: every sample on the chosen keys, with its times, into an MCAP file.

``RecordingWriter`` is the zenoh-free part: one MCAP channel per key (the first sample of a
key registers it, with the schema swarm.wire.recording derives from the channel table),
log time = receive time, publish time = the sample's zenoh timestamp, and a chunk closed,
flushed and fsynced every CHUNK_BYTES or CHUNK_SECONDS, so that a crash loses at most the
chunk being filled. ``serve`` is the zenoh shell: callbacks only stamp and queue, one
writer thread writes. Presence tokens matching the keys are recorded as joins and leaves
(``swarm play`` declares them again). ``recorder_plan`` is ``swarm up --record``'s process.
docs/recording.md.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mcap.writer import CompressionType, Writer

from swarm.wire import keys, recording

if TYPE_CHECKING:
    from swarm.app.scenario import ProcessPlan, Scenario

log = logging.getLogger(__name__)

CHUNK_BYTES = 256 * 1024  # uncompressed bytes in a chunk before it is written
CHUNK_SECONDS = 1.0  # and at most this long in memory: the most a crash can lose
MAX_QUEUED_BYTES = 256 * 1024 * 1024  # samples waiting for the writer; beyond: dropped
DEFAULT_KEYS = ("fleet/**",)


@dataclass(frozen=True)
class Sample:
    """One received sample (or presence event), as the writer gets it."""

    key: str
    payload: bytes
    log_ns: int
    publish_ns: int
    presence: bool = False
    zenoh_encoding: str = ""


class RecordingWriter:
    """An MCAP file being written: channels registered as keys appear, chunks closed by
    size and age (``tick``), each flushed and fsynced. ``close`` writes the summary."""

    def __init__(
        self,
        path: Path,
        *,
        chunk_bytes: int = CHUNK_BYTES,
        chunk_seconds: float = CHUNK_SECONDS,
        clock: Any = time.monotonic,
    ):
        if chunk_bytes <= 0 or not chunk_seconds > 0:
            raise ValueError(
                f"chunks need a positive size and age, got {chunk_bytes} B, {chunk_seconds} s"
            )
        self.path = path
        self.chunk_bytes, self.chunk_seconds, self._clock = chunk_bytes, chunk_seconds, clock
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(path, "wb")  # closed by close()
        # The mcap writer would end chunks by size only; we end them by size and by age,
        # with flush() and an fsync, so its own limit is set out of reach.
        self._mcap = Writer(self._file, chunk_size=2**62, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library="flowswarm")
        self._sync()  # the header on disk at once: a crash before the first chunk leaves MCAP
        self._channels: dict[tuple[str, bool], int] = {}
        self._schemas: dict[str, int] = {}
        self._pending = 0  # payload bytes in the open chunk
        self._opened: float | None = None  # when the open chunk got its first message
        self._last_log = 0
        self.counts: Counter[str] = Counter()  # messages per key
        self.bytes = 0
        self.chunks = 0
        self.closed = False

    def add(self, sample: Sample) -> None:
        channel = self._channel(sample)
        # Log times never go back (callbacks run on several threads): file order is then
        # log-time order, which is what players and viewers expect.
        log_ns = max(sample.log_ns, self._last_log)
        self._last_log = log_ns
        self._mcap.add_message(channel, log_ns, sample.payload, sample.publish_ns)
        self.counts[sample.key] += 1
        self.bytes += len(sample.payload)
        self._pending += len(sample.payload)
        if self._opened is None:
            self._opened = self._clock()
        if self._pending >= self.chunk_bytes:
            self.end_chunk()
        else:
            self.tick()

    def tick(self) -> None:
        """End the open chunk if it is CHUNK_SECONDS old (call it now and then)."""
        if self._opened is not None and self._clock() - self._opened >= self.chunk_seconds:
            self.end_chunk()

    def end_chunk(self) -> None:
        if self._opened is None:
            return
        self._mcap.flush()
        self._sync()
        self.chunks += 1
        self._pending, self._opened = 0, None

    def close(self) -> None:
        if self.closed:
            return
        self.end_chunk()
        self._mcap.finish()
        self._sync()
        self._file.close()
        self.closed = True

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def _channel(self, sample: Sample) -> int:
        handle = (sample.key, sample.presence)
        channel = self._channels.get(handle)
        if channel is None:
            info = recording.key_info(sample.key, presence=sample.presence)
            encoding, metadata = recording.mcap_channel(info, sample.zenoh_encoding)
            schema = self._schema(info)
            channel = self._mcap.register_channel(sample.key, encoding, schema, metadata)
            self._channels[handle] = channel
        return channel

    def _schema(self, info: recording.KeyInfo) -> int:
        name = info.schema_name
        if not name:
            return 0  # raw bytes: no schema
        if name not in self._schemas:
            data = recording.schema_data(info)
            self._schemas[name] = self._mcap.register_schema(name, recording.SCHEMA_ENCODING, data)
        return self._schemas[name]


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument(
        "keys",
        nargs="*",
        metavar="KEY",
        help="key expressions to record, presence tokens included (default: fleet/**)",
    )
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="the recording to write"
    )
    parser.add_argument(
        "--chunk-kib",
        type=int,
        default=CHUNK_BYTES // 1024,
        help="close a chunk at this many KiB",
    )
    parser.add_argument(
        "--chunk-seconds",
        type=float,
        default=CHUNK_SECONDS,
        help="... or this many seconds old: the most a crash loses",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        key_exprs = [str(zenoh.KeyExpr(k)) for k in args.keys or DEFAULT_KEYS]
        conf = zenoh_config(args)
        if args.out.suffix != ".mcap":
            raise ValueError(f"--out {args.out}: an MCAP file is named FILE.mcap")
        writer = RecordingWriter(
            args.out, chunk_bytes=args.chunk_kib * 1024, chunk_seconds=args.chunk_seconds
        )
    except (ValueError, ConfigError) as exc:
        log.error("%s", exc)
        return 2
    except zenoh.ZError as exc:
        log.error("not a key expression: %s (e.g. fleet/observer/*/observations)", exc)
        return 2
    except OSError as exc:
        log.error("cannot write %s: %s", args.out, exc)
        return 1
    try:
        return serve(writer, conf, key_exprs)
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    finally:
        writer.close()


def serve(
    writer: RecordingWriter,
    config: Any,
    key_exprs: Sequence[str],
    *,
    stop: threading.Event | None = None,
) -> int:
    """Record until SIGINT/SIGTERM (or ``stop``); closes ``writer``; returns 0."""
    import zenoh

    from swarm.wire.session import (
        StatusLogger,
        StopSignal,
        open_session,
        run_until_signal,
        undeclare,
    )

    inbox = _Inbox(MAX_QUEUED_BYTES)

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            return  # the fleet never deletes a key; nothing to replay
        stamp = _timestamp_ns(sample.timestamp, now)
        inbox.put(Sample(str(sample.key_expr), sample.payload.to_bytes(), now, stamp,
                         zenoh_encoding=str(sample.encoding)))  # fmt: skip

    chosen = [zenoh.KeyExpr(key) for key in key_exprs]

    def on_token(sample: zenoh.Sample) -> None:
        if not any(key.intersects(sample.key_expr) for key in chosen):
            return
        now = time.time_ns()
        alive = sample.kind == zenoh.SampleKind.PUT
        inbox.put(Sample(str(sample.key_expr), recording.presence_payload(alive), now, now, True))

    thread = threading.Thread(
        target=_write_loop, args=(writer, inbox), name="recorder writer", daemon=True
    )
    status = _Status(writer, inbox)
    with StopSignal(event=stop) as stopper, open_session(config) as session:
        thread.start()
        declared = []
        try:
            for key in key_exprs:
                declared.append(session.declare_subscriber(key, on_sample))
            # Tokens live under the presence prefix, the only place a secure router lets
            # anyone watch them: one liveliness subscriber there, filtered by the chosen keys.
            presence = zenoh.KeyExpr(keys.ALL_PRESENCE)
            if any(key.intersects(presence) for key in chosen):
                liveliness = session.liveliness()
                declared.append(
                    liveliness.declare_subscriber(keys.ALL_PRESENCE, on_token, history=True)
                )
            log.info("recorder ready: %s into %s", " ".join(key_exprs), writer.path)
            run_until_signal(StatusLogger(status, log), 5.0, stop=stopper)
        finally:
            undeclare(*declared)
            inbox.close()
            thread.join()
    writer.close()
    log.info("recorder stopped: %s", status.status_line())
    return 0


def _write_loop(writer: RecordingWriter, inbox: _Inbox) -> None:
    while True:
        try:
            sample = inbox.get(timeout=writer.chunk_seconds / 4)
        except queue.Empty:
            writer.tick()
            continue
        if sample is None:
            return
        try:
            writer.add(sample)
        except Exception:  # one bad write must not end the recording
            log.exception("cannot record a sample on %s", sample.key)


def _timestamp_ns(timestamp: Any, default: int) -> int:
    """A zenoh timestamp (the publisher's, or the first router's) in ns since the epoch."""
    if timestamp is None:
        return default
    when = timestamp.get_time()
    return round(when.timestamp() * 1e6) * 1000  # a datetime holds microseconds


class _Inbox:
    """Samples waiting for the writer, at most ``limit`` payload bytes: if the disk stalls,
    memory stays bounded and the samples beyond are dropped (and counted)."""

    def __init__(self, limit: int):
        self.limit, self.used, self.dropped = limit, 0, 0
        self._queue: queue.Queue[Sample | None] = queue.Queue()
        self._lock = threading.Lock()

    def put(self, sample: Sample) -> None:
        with self._lock:
            if self.used + len(sample.payload) > self.limit:
                self.dropped += 1
                return
            self.used += len(sample.payload)
        self._queue.put(sample)

    def get(self, timeout: float) -> Sample | None:
        """The next sample, None once closed; queue.Empty after ``timeout`` s."""
        sample = self._queue.get(timeout=timeout)
        if sample is not None:
            with self._lock:
                self.used -= len(sample.payload)
        return sample

    def close(self) -> None:
        self._queue.put(None)


class _Status:
    def __init__(self, writer: RecordingWriter, inbox: _Inbox):
        self.writer, self.inbox = writer, inbox

    def status_line(self) -> str:
        w, dropped = self.writer, self.inbox.dropped
        line = (
            f"{sum(w.counts.values())} messages on {len(w.counts)} keys, "
            f"{w.bytes / 1e6:.2f} MB, {w.chunks} chunks"
        )
        return line + (f", {dropped} dropped (writer behind)" if dropped else "")


def recorder_plan(scenario: Scenario, out: Path, python: str) -> ProcessPlan:
    """``swarm up --record``: a ``swarm record`` client of the scenario's router with the
    monitor's flags (in a secure scenario, its read-everything certificate)."""
    from swarm.app.scenario import ProcessPlan
    from swarm.app.scenario.plan import STAGE_SERVICES

    argv = (python, "-m", "swarm.cli", "record", "--out", str(out))
    argv += ("-e", scenario.router_endpoint, *scenario.zenoh_args)
    return ProcessPlan("recorder", "process", argv, STAGE_SERVICES, ready=r"recorder ready")
