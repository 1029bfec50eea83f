"""What every simulated sensor process shares: the truth subscription, the serve loop,
the history flags, and a seeded random generator per sensor.

A sensor (observer, glider) reads the world's truth from a mailbox its subscriber fills
(swarm.wire.mailbox), senses, publishes, and keeps what it published in a bounded history
for a restarted fusion (swarm.wire.history). ``serve_sensor`` is that loop.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import zlib
from collections.abc import Callable

import numpy as np
import zenoh

from swarm.wire import keys, schemas
from swarm.wire.admission import StreamGuard
from swarm.wire.history import DEFAULT_BYTES, DEFAULT_ITEMS, History, HistoryServer
from swarm.wire.mailbox import LatestPayload, PayloadQueue
from swarm.wire.presence import declare_presence
from swarm.wire.rejects import RejectCounter
from swarm.wire.session import StopSignal, open_session

log = logging.getLogger(__name__)

TRUTH_POLL = 0.1
"""Longest wait of a sensor for a truth before it checks for a stop signal again (s)."""


def subscribe_truth(
    session: zenoh.Session, mailbox: LatestPayload | PayloadQueue
) -> zenoh.Subscriber:
    """Subscribe to the world's truth, putting every payload into ``mailbox``.

    The callback copies the bytes and returns: decoding and all other work is up to the
    thread that takes from the mailbox.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            mailbox.put(sample.payload.to_bytes())
        except Exception:  # never let a callback raise into zenoh
            log.exception("truth callback failed")

    return session.declare_subscriber(keys.WORLD_TRUTH_KEY, on_sample)


def sensor_rng(sensor_id: str, seed: int | None) -> np.random.Generator:
    """The Generator of a sensor: seeded by (crc32 of its id, ``seed`` or 0).

    Reproducible from the command line, and two sensors given the same seed (or none)
    still draw different numbers.
    """
    return np.random.default_rng([zlib.crc32(sensor_id.encode()), 0 if seed is None else seed])


def add_history_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--history N`` and ``--history-mb MB``: the bound of the sensor's history."""
    parser.add_argument(
        "--history",
        type=int,
        default=DEFAULT_ITEMS,
        metavar="N",
        help=f"keep the last N published {what} for a restarted fusion to catch up "
        f"(0: none; default: {DEFAULT_ITEMS})",
    )
    parser.add_argument(
        "--history-mb",
        type=float,
        default=DEFAULT_BYTES / 2**20,
        metavar="MB",
        help=f"and at most MB MiB of them (default: {DEFAULT_BYTES / 2**20:g})",
    )


def history_from_args(args: argparse.Namespace) -> History | None:
    """The History the flags ask for (None for --history 0); ValueError naming the flag."""
    if args.history < 0:
        raise ValueError(f"--history must be >= 0, got {args.history}")
    if not (math.isfinite(args.history_mb) and args.history_mb > 0):
        raise ValueError(f"--history-mb must be a positive number, got {args.history_mb}")
    if args.history == 0:
        return None
    return History(args.history, max(1, int(args.history_mb * 2**20)))


def truth_guard() -> StreamGuard[schemas.WorldTruth]:
    """The admission of the world's truths, by (step, t): a step is one unit before its
    pace is measured, a time is judged once it is (swarm.wire.admission)."""
    return StreamGuard((1.0, None))


def admit_truth(
    guard: StreamGuard[schemas.WorldTruth], truth: schemas.WorldTruth, rejections: RejectCounter
) -> list[schemas.WorldTruth]:
    """The truths to sense now, oldest first, after ``truth`` came: itself; none while it is
    held aside (a jump of step or time); or a held jump that it corroborated. A truth not
    ahead of the last one is handed on for the sensor to judge (stale; step 0 is a
    restarted world, which starts the guard afresh). Held truths that the world's next
    step refutes are refused ("time_jump")."""
    verdict = guard.offer((truth.step, truth.t), truth)
    if verdict.behind:
        if truth.step == 0:
            guard.reset()
            guard.offer((truth.step, truth.t), truth)
        return [truth]
    after = "-" if guard.last is None else int(guard.last[0])
    for held in verdict.refused:
        rejections.reject(
            "time_jump",
            f"step {held.step} t={held.t:g}: far ahead of step {after}, not corroborated",
        )
    return list(verdict.admitted)


def serve_sensor(
    config: zenoh.Config,
    stop: threading.Event | None,
    *,
    role: str,
    sensor_id: str,
    key: str,
    history_key: str,
    history: History | None,
    what: str,
    mailbox: LatestPayload | PayloadQueue,
    rejections: RejectCounter,
    ready: Callable[[], None],
    sense: Callable[[schemas.WorldTruth], schemas.ObservationBatch | schemas.GliderFix | None],
    attach: Callable[[zenoh.Session], Callable[[], None]] | None = None,
) -> int:
    """The process of a simulated sensor (observer, glider) until SIGINT/SIGTERM (or
    ``stop``): the number of messages it published.

    Declares its presence and publisher on ``key``, fills ``mailbox`` from the world's
    truth, and publishes ``sense(truth)`` of every truth taken from it (None: nothing to
    publish; ``sense`` counts its own rejections). Malformed truths are rejected
    ("malformed"), and so is every truth a full PayloadQueue dropped ("queue_full"); a
    jump of the world's step or time is held aside until corroborated (``admit_truth``).
    With ``history``, every message published is kept there and served on
    ``history_key``. ``ready`` logs that the sensor is up. ``attach(session)``, called once
    the session is open and before ``ready``, declares what else the sensor needs (an
    adaptive observer's subscriptions and claim publisher) and returns what undeclares it.
    """

    published = 0
    dropped = 0
    guard = truth_guard()
    with StopSignal(event=stop) as stopper, open_session(config) as session:
        token = declare_presence(session, role, sensor_id)
        publisher = session.declare_publisher(key, encoding=schemas.ENCODING)
        subscriber = subscribe_truth(session, mailbox)
        server = None
        if history is not None:
            server = HistoryServer(session, history_key, history, what)
        detach = attach(session) if attach is not None else None
        ready()
        try:
            while not stopper.is_set():
                payload = mailbox.take(TRUTH_POLL)
                while isinstance(mailbox, PayloadQueue) and dropped < mailbox.dropped:
                    dropped += 1
                    rejections.reject(
                        "queue_full", f"{mailbox.capacity} truths waiting: dropped the oldest"
                    )
                if payload is None:
                    continue
                try:
                    truth = schemas.WorldTruth.from_bytes(payload)
                except schemas.SchemaError as exc:
                    rejections.reject("malformed", exc)
                    continue
                for admitted in admit_truth(guard, truth, rejections):
                    message = sense(admitted)
                    if message is None:
                        continue
                    payload = message.to_bytes()
                    publisher.put(payload)
                    published += 1
                    if history is not None:
                        history.append(message.t, payload)
        finally:
            if detach is not None:
                detach()
            if server is not None:
                server.close()
            subscriber.undeclare()
            publisher.undeclare()
            token.undeclare()
    return published
