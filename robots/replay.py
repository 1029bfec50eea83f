"""`swarm replay`: an aerial observer that replays a recording over zenoh, in its own time.

Any recording swarm.wire.tracks reads (a pedestrian sequence, a user's drifters or
tracked particles in a ``t,id,x,y`` CSV): each distinct time goes out as an
ObservationBatch on ``fleet/observer/<id>/observations``, ``(t_i - t_start) / speed``
seconds after the first, with the recording's own ``t`` and ids, so ``swarm fusion`` and
``swarm crowd-live`` run on it unchanged. ``Replay`` is the zenoh-free part (what to send
and when); the field of view, misses and noise are an observer's (robots.observer).
Nothing is dropped: the publisher blocks rather than lose a batch (it falls behind the
clock instead); ``--wait-for ROLE/ID`` waits for consumers first. At the end it logs
"replay done", stays ``--linger`` s and exits 0. docs/crowd.md.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from robots.observer import FieldOfView, check_field_of_view, check_rates, observe
from robots.sensors import sensor_rng
from swarm.wire import keys, schemas
from swarm.wire.tracks import Tracks, add_timing_arguments

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

ROLE = "observer"


@dataclass(frozen=True)
class ReplaySettings:
    observer_id: str
    speed: float = 1.0
    start: float = 0.0
    end: float | None = None
    fov: FieldOfView | None = None  # None: the scene's bounding box
    noise: float = 0.0
    miss: float = 0.0

    def __post_init__(self) -> None:
        keys.validate_id(self.observer_id, "observer id")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"--speed must be a positive number, got {self.speed}")
        if not math.isfinite(self.start) or self.start < 0:
            raise ValueError(f"--start must be a non-negative number of seconds, got {self.start}")
        if self.end is not None and not (math.isfinite(self.end) and self.end > self.start):
            raise ValueError(f"--end must be after --start ({self.start}), got {self.end}")
        if self.fov is not None:
            object.__setattr__(self, "fov", check_field_of_view(self.fov, "--fov"))
        check_rates(self.noise, self.miss)


def scene_fov(sequence: Tracks) -> FieldOfView:
    """The bounding box of every position of the recording (edges included)."""
    (xmin, xmax), (ymin, ymax) = sequence.bounds()
    return (xmin, xmax, ymin, ymax)


class Replay:
    """The replay's logic, zenoh-free: the frames to publish and their batches."""

    def __init__(self, sequence: Tracks, settings: ReplaySettings, rng: np.random.Generator):
        self.sequence = sequence
        self.settings = settings
        self.rng = rng
        self.fov = settings.fov if settings.fov is not None else scene_fov(sequence)
        self.seq = 0
        frames = []
        for t, rows in sequence.instants():
            if t < settings.start - 1e-9:
                continue
            if settings.end is not None and t >= settings.end - 1e-9:
                break
            frames.append((t, rows))
        if not frames:
            raise ValueError(
                f"{sequence.name}: no annotated frame in [{settings.start:g} s, "
                f"{'end' if settings.end is None else f'{settings.end:g} s'})"
            )
        self.frames = frames

    @property
    def duration(self) -> float:
        """Sequence seconds from the first frame replayed to the last."""
        return self.frames[-1][0] - self.frames[0][0]

    def offsets(self) -> np.ndarray:
        """Wall-clock seconds after the first frame at which each frame is due."""
        t = np.array([f[0] for f in self.frames])
        return (t - t[0]) / self.settings.speed

    def batch(self, index: int, stamp: float | None = None) -> schemas.ObservationBatch:
        """Frame ``index`` as the observer sees it (draws its misses and noise)."""
        t, rows = self.frames[index]
        s = self.settings
        ids, positions = observe(
            self.sequence.positions[rows], self.sequence.ids[rows], self.fov, self.rng,
            s.noise, s.miss,
        )  # fmt: skip
        batch = schemas.ObservationBatch(
            observer=s.observer_id,
            seq=self.seq,
            t=t,
            stamp=time.time() if stamp is None else stamp,
            ids=ids,
            positions=positions,
            field_of_view=self.fov,
        )
        self.seq += 1
        return batch

    def batches(self) -> Iterator[schemas.ObservationBatch]:
        """Every batch in order (no clock): what a replay at infinite speed publishes."""
        for index in range(len(self.frames)):
            yield self.batch(index)


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument(
        "--data", type=Path, required=True, metavar="PATH", help="a recording: file or folder"
    )
    parser.add_argument("--id", required=True, help="observer id (one key chunk)")
    parser.add_argument(
        "--speed", type=float, default=1.0, help="times real time (default: 1, real time)"
    )
    parser.add_argument("--start", type=float, default=0.0, help="first second replayed")
    parser.add_argument("--end", type=float, help="replay up to this second (default: the end)")
    parser.add_argument(
        "--fov",
        type=float,
        nargs=4,
        metavar=("XMIN", "XMAX", "YMIN", "YMAX"),
        help="field of view in metres (default: the whole scene)",
    )
    parser.add_argument("--noise", type=float, default=0.0, metavar="SIGMA", help="m")
    parser.add_argument(
        "--miss", type=float, default=0.0, metavar="P", help="probability of missing a detection"
    )
    parser.add_argument("--seed", type=int, help="noise/miss seed (with the id)")
    add_timing_arguments(parser)
    parser.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="ROLE/ID",
        help="wait for this process's presence (and a subscriber) before the first frame",
    )
    parser.add_argument("--wait-timeout", type=float, default=30.0, help="seconds to wait for them")
    parser.add_argument(
        "--linger", type=float, default=0.0, help="seconds to stay after the last frame"
    )
    add_zenoh_arguments(parser)


def _wait_targets(items: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for text in items:
        role, sep, process_id = text.partition("/")
        if not sep:
            raise ValueError(f"--wait-for expects ROLE/ID (e.g. crowd/hotel), got {text!r}")
        out.append((keys.validate_id(role, "role"), keys.validate_id(process_id, "id")))
    return out


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError
    from swarm.wire.tracks import load_tracks

    try:
        settings = ReplaySettings(
            observer_id=args.id,
            speed=args.speed,
            start=args.start,
            end=args.end,
            fov=None if args.fov is None else tuple(args.fov),
            noise=args.noise,
            miss=args.miss,
        )
        waits = _wait_targets(args.wait_for)
        if not (math.isfinite(args.wait_timeout) and args.wait_timeout > 0):
            raise ValueError(f"--wait-timeout must be positive, got {args.wait_timeout}")
        if not (math.isfinite(args.linger) and args.linger >= 0):
            raise ValueError(f"--linger must be >= 0, got {args.linger}")
        sequence = load_tracks(args.data, fps=args.fps, dt=args.dt)
        replay = Replay(sequence, settings, sensor_rng(settings.observer_id, args.seed))
        conf = zenoh_config(args)
    except (ValueError, OSError, ConfigError) as exc:  # KeyExprError is a ValueError
        log.error("%s", exc)
        return 2 if not isinstance(exc, OSError) else 1
    try:
        return serve(replay, conf, waits=waits, wait_timeout=args.wait_timeout, linger=args.linger)
    except SessionError as exc:
        log.error("%s", exc)
        return 1


def serve(
    replay: Replay,
    config: zenoh.Config,
    *,
    waits: Sequence[tuple[str, str]] = (),
    wait_timeout: float = 30.0,
    linger: float = 0.0,
    stop: threading.Event | None = None,
) -> int:
    """Publish the replay in frame time; 0 when done (or stopped by a signal), 1 when the
    processes waited for did not come."""
    import zenoh

    from swarm.wire.presence import declare_presence
    from swarm.wire.session import StopSignal, open_session

    oid = replay.settings.observer_id
    published = 0
    with StopSignal(event=stop) as stopper, open_session(config) as session:
        token = declare_presence(session, ROLE, oid)
        publisher = session.declare_publisher(
            keys.observations_key(oid),
            encoding=schemas.ENCODING,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        try:
            s = replay.settings
            log.info(
                "observer %s ready (replay of %s: %d frames, %.1f s of sequence at %gx)",
                oid, replay.sequence.name, len(replay.frames), replay.duration, s.speed,
            )  # fmt: skip
            if waits and not _wait_for(session, publisher, waits, wait_timeout, stopper):
                return 0 if stopper.is_set() else 1
            offsets = replay.offsets()
            started = time.monotonic()
            behind = 0.0
            for index in range(len(replay.frames)):
                delay = started + offsets[index] - time.monotonic()
                if delay > 0 and stopper.wait(delay):
                    break
                behind = max(behind, -delay)
                if stopper.is_set():
                    break
                publisher.put(replay.batch(index).to_bytes())
                published += 1
            else:
                log.info(
                    "replay done: %d batches in %.2f s (at most %.2f s behind the clock)",
                    published, time.monotonic() - started, behind,
                )  # fmt: skip
                if linger > 0:
                    stopper.wait(linger)
        finally:
            publisher.undeclare()
            token.undeclare()
    log.info("observer %s stopped: %d batches published", oid, published)
    return 0


def _wait_for(session, publisher, waits, timeout: float, stopper) -> bool:
    from swarm.wire.presence import PresenceWatcher, Process

    wanted = {Process(role, pid) for role, pid in waits}
    deadline = time.monotonic() + timeout
    with PresenceWatcher(session) as watcher:
        while not watcher.wait_until(lambda live: wanted <= live, 0.1):
            if stopper.is_set():
                return False
            if time.monotonic() > deadline:
                missing = sorted(str(p) for p in wanted - watcher.live)
                log.error("waited %g s for %s: not there", timeout, ", ".join(missing))
                return False
    matched = threading.Event()
    listener = publisher.declare_matching_listener(
        lambda status: matched.set() if status.matching else None
    )
    try:
        if publisher.matching_status.matching:
            matched.set()
        while not matched.wait(0.1):
            if stopper.is_set():
                return False
            if time.monotonic() > deadline:
                log.error("waited %g s for a subscriber to the observations: none", timeout)
                return False
    finally:
        listener.undeclare()
    log.info("%s present: starting", ", ".join(f"{r}/{p}" for r, p in waits))
    return True
