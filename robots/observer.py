"""`swarm observer`: an aerial observer that sees the particles inside its field of view.

For every K-th world step it reports the truth's particles inside a rectangle, each
detected with probability 1 - P, at its position plus Gaussian noise, as an
ObservationBatch on ``fleet/observer/<id>/observations``. The field of view may move,
bouncing off the domain's edges, or with ``--adaptive`` be flown by a pilot
(robots.adaptive_observer, docs/coverage.md). ``Observer`` is the zenoh-free sensor;
``serve`` runs it with robots.sensors (docs/sensors.md: the queue of truths, the history)."""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike

from robots import adaptive_observer, flows
from robots.flows import FLOW_NAMES, make_flow
from robots.sensors import (
    add_history_arguments,
    history_from_args,
    sensor_rng,
    serve_sensor,
)
from swarm.wire import keys, schemas
from swarm.wire.history import History
from swarm.wire.mailbox import PayloadQueue
from swarm.wire.rejects import RejectCounter

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

ROLE = "observer"

FieldOfView = tuple[float, float, float, float]
"""(xmin, xmax, ymin, ymax), edges included."""


def check_field_of_view(fov: Sequence[float], name: str = "field of view") -> FieldOfView:
    """``fov`` as four finite floats with xmin <= xmax and ymin <= ymax, or ValueError."""
    values = tuple(float(v) for v in fov)
    if len(values) != 4 or not all(map(math.isfinite, values)):
        raise ValueError(f"{name} must be 4 finite numbers (xmin xmax ymin ymax), got {fov}")
    if values[0] > values[1] or values[2] > values[3]:
        raise ValueError(f"{name} needs xmin <= xmax and ymin <= ymax, got {values}")
    return values  # type: ignore[return-value]


def field_of_view_at(
    fov0: Sequence[float],
    velocity: Sequence[float],
    t: float,
    bounds: flows.Bounds | None,
) -> FieldOfView:
    """Where a field of view that was ``fov0`` at t = 0 is at time ``t``.

    It moves at ``velocity`` (vx, vy) and bounces off the edges of ``bounds`` along each
    axis independently (its corner follows a triangle wave), so it always stays inside
    the domain and keeps its size. Along an axis with zero velocity it stays where it
    is, inside the domain or not (``bounds`` may then be None). Along a moving axis it
    must start inside the domain; if it is as wide as the domain it cannot move and
    stays put.
    """
    fov0 = check_field_of_view(fov0, "fov0")
    vx, vy = (float(v) for v in velocity)
    t = float(t)
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(t)):
        raise ValueError(f"velocity and t must be finite, got {velocity}, {t}")
    out: list[float] = []
    for axis, v in enumerate((vx, vy)):
        low, high = fov0[2 * axis], fov0[2 * axis + 1]
        if v == 0.0:
            out += [low, high]
            continue
        if bounds is None:
            raise ValueError("a moving field of view needs the domain's bounds")
        lo, hi = (float(b) for b in bounds[axis])
        if low < lo or high > hi:
            raise ValueError(
                f"a moving field of view must start inside the domain: "
                f"[{low}, {high}] is not inside [{lo}, {hi}] along {'xy'[axis]}"
            )
        width = high - low
        room = (hi - lo) - width
        if room <= 0.0:
            out += [low, high]
            continue
        offset = math.fmod((low - lo) + v * t, 2.0 * room)
        if offset < 0.0:
            offset += 2.0 * room
        if offset > room:
            offset = 2.0 * room - offset
        corner = min(max(lo + offset, lo), hi - width)
        out += [corner, min(corner + width, hi)]
    return (out[0], out[1], out[2], out[3])


def in_field_of_view(positions: ArrayLike, fov: Sequence[float]) -> np.ndarray:
    """Boolean mask (n,) of the positions (n, 2) inside ``fov``, edges included."""
    xy = flows.as_points(positions, "positions")
    xmin, xmax, ymin, ymax = check_field_of_view(fov)
    return (xy[:, 0] >= xmin) & (xy[:, 0] <= xmax) & (xy[:, 1] >= ymin) & (xy[:, 1] <= ymax)


def check_rates(noise: float, miss: float) -> tuple[float, float]:
    noise, miss = float(noise), float(miss)
    if not (math.isfinite(noise) and noise >= 0.0):
        raise ValueError(f"noise must be a non-negative number, got {noise}")
    if not 0.0 <= miss <= 1.0:
        raise ValueError(f"miss must be a probability in [0, 1], got {miss}")
    return noise, miss


def observe(
    truth_positions: ArrayLike,
    ids: ArrayLike,
    fov: Sequence[float],
    rng: np.random.Generator,
    noise: float = 0.0,
    miss: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(ids, positions) of the particles seen: inside ``fov``, each detected with
    probability 1 - ``miss``, at its position plus N(0, ``noise``^2) per coordinate.

    Draws, in order, one uniform per particle inside the field of view (detection) and
    two normals per detected particle (noise), so a seeded ``rng`` gives the same
    observation every time. Ids keep the truth's order.
    """
    xy = flows.as_points(truth_positions, "truth_positions")
    ids = np.asarray(ids)
    if ids.shape != (xy.shape[0],):
        raise ValueError(f"ids must have shape ({xy.shape[0]},), got {ids.shape}")
    noise, miss = check_rates(noise, miss)
    inside = np.flatnonzero(in_field_of_view(xy, fov))
    detected = inside[rng.random(inside.size) >= miss]
    seen = xy[detected] + noise * rng.standard_normal((detected.size, 2))
    return ids[detected].astype(np.int64), seen


@dataclass(frozen=True)
class ObserverSettings:
    observer_id: str
    fov: FieldOfView
    fov_velocity: tuple[float, float] = (0.0, 0.0)
    bounds: flows.Bounds | None = None
    noise: float = 0.0
    miss: float = 0.0
    every: int = 1

    def __post_init__(self) -> None:
        keys.validate_id(self.observer_id, "observer id")
        object.__setattr__(self, "fov", check_field_of_view(self.fov, "--fov"))
        check_rates(self.noise, self.miss)
        if self.every < 1:
            raise ValueError(f"--every must be at least 1, got {self.every}")
        field_of_view_at(self.fov, self.fov_velocity, 0.0, self.bounds)  # checks the motion


class Pilot(Protocol):
    """What moves a field of view beyond its fixed velocity (robots.adaptive_observer):
    ``fly(t, fov)`` is where to look at world time ``t`` given the observer's own ``fov``
    there, ``saw(batch)`` what was seen, ``aloft`` False once its battery is spent (it
    then sees nothing), ``restart()`` a world that started again."""

    @property
    def aloft(self) -> bool: ...

    def fly(self, t: float, fov: FieldOfView) -> FieldOfView: ...

    def saw(self, batch: schemas.ObservationBatch) -> None: ...

    def restart(self) -> None: ...


class Observer:
    """An observer's logic, zenoh-free: ``step(truth)`` is the batch to publish, or None.

    A truth is skipped (``skip_reason``) when its step is not a multiple of ``every``
    ("not_every") or is not newer than the last one observed ("stale": a duplicate or a
    late truth). A truth of step 0 after later steps means the world was restarted: it
    is observed and starts the count again. ``seq`` numbers batches from 0 and never
    goes back. With a ``pilot``, the pilot says where the field of view is.
    """

    def __init__(
        self, settings: ObserverSettings, rng: np.random.Generator, pilot: Pilot | None = None
    ):
        self.settings = settings
        self.rng = rng
        self.pilot = pilot
        self.seq = 0
        self.last_step: int | None = None

    def field_of_view(self, t: float) -> FieldOfView:
        s = self.settings
        return field_of_view_at(s.fov, s.fov_velocity, t, s.bounds)

    def skip_reason(self, truth: schemas.WorldTruth) -> str | None:
        """Why ``truth`` would not be observed, or None if it would be."""
        last = self.last_step
        if last is not None and truth.step <= last and not (truth.step == 0 and last > 0):
            return "stale"
        if truth.step % self.settings.every:
            return "not_every"
        return None

    def step(
        self, truth: schemas.WorldTruth, stamp: float | None = None
    ) -> schemas.ObservationBatch | None:
        """The batch seen in ``truth`` (stamped ``stamp``, default now), or None if skipped."""
        if self.skip_reason(truth) is not None:
            return None
        s = self.settings
        pilot = self.pilot
        if truth.step == 0 and self.last_step:
            log.info("observer %s: the world restarted (step 0 again)", s.observer_id)
            if pilot is not None:
                pilot.restart()
        self.last_step = truth.step
        fov = self.field_of_view(truth.t)
        if pilot is not None:
            fov = pilot.fly(truth.t, fov)
        if pilot is None or pilot.aloft:
            ids, positions = observe(truth.positions, truth.ids, fov, self.rng, s.noise, s.miss)
        else:  # landed
            ids, positions = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        batch = schemas.ObservationBatch(
            observer=s.observer_id,
            seq=self.seq,
            t=truth.t,
            stamp=time.time() if stamp is None else stamp,
            ids=ids,
            positions=positions,
            field_of_view=fov,
        )
        self.seq += 1
        if pilot is not None:
            pilot.saw(batch)
        return batch


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("--id", required=True, help="observer id (one key chunk)")
    parser.add_argument(
        "--fov",
        type=float,
        nargs=4,
        required=True,
        metavar=("XMIN", "XMAX", "YMIN", "YMAX"),
        help="field of view at t = 0 (edges included)",
    )
    parser.add_argument(
        "--fov-velocity",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("VX", "VY"),
        help="velocity of the field of view in simulated time; it bounces off the "
        "domain's edges (needs --flow or --domain; default: still)",
    )
    domain = parser.add_mutually_exclusive_group()
    domain.add_argument(
        "--flow", choices=FLOW_NAMES, help="take the domain a moving field of view stays in"
    )
    domain.add_argument(
        "--domain",
        type=float,
        nargs=4,
        metavar=("XMIN", "XMAX", "YMIN", "YMAX"),
        help="the domain a moving field of view stays in",
    )
    parser.add_argument(
        "--noise", type=float, default=0.0, metavar="SIGMA", help="position noise std (default: 0)"
    )
    parser.add_argument(
        "--miss", type=float, default=0.0, metavar="P", help="miss probability (default: 0)"
    )
    parser.add_argument(
        "--every", type=int, default=1, metavar="K", help="observe every K-th world step"
    )
    parser.add_argument(
        "--seed", type=int, help="seed (with the id; default: derived from the id alone)"
    )
    add_history_arguments(parser, "batches")
    adaptive_observer.add_arguments(parser)
    add_zenoh_arguments(parser)


def settings_from_args(args: argparse.Namespace) -> ObserverSettings:
    bounds: flows.Bounds | None = None
    if args.flow is not None:
        bounds = make_flow(args.flow).bounds
    elif args.domain is not None:
        xmin, xmax, ymin, ymax = check_field_of_view(args.domain, "--domain")
        bounds = ((xmin, xmax), (ymin, ymax))
    return ObserverSettings(
        observer_id=args.id,
        fov=tuple(args.fov),
        fov_velocity=tuple(args.fov_velocity),
        bounds=bounds,
        noise=args.noise,
        miss=args.miss,
        every=args.every,
    )


def adaptive_from_args(
    args: argparse.Namespace, settings: ObserverSettings
) -> tuple[adaptive_observer.AdaptivePilot, adaptive_observer.AdaptiveLink]:
    """The pilot and its zenoh link that --adaptive asks for; ValueError naming the flag."""
    if settings.bounds is None:
        raise ValueError("--adaptive needs the domain: give --flow or --domain")
    xmin, xmax, ymin, ymax = settings.fov
    (dx0, dx1), (dy0, dy1) = settings.bounds
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(f"--adaptive needs a --fov of some area, got {list(settings.fov)}")
    if xmax - xmin > dx1 - dx0 or ymax - ymin > dy1 - dy0:
        raise ValueError(f"--adaptive: --fov {list(settings.fov)} is larger than the domain")
    pilot = adaptive_observer.AdaptivePilot(
        settings.observer_id,
        (xmax - xmin, ymax - ymin),
        settings.bounds,
        # A periodic x is flown as a wall: a field of view across the seam would be two
        # rectangles, which an ObservationBatch cannot say (as a bouncing one).
        adaptive_observer.settings_from_args(args, period_x=None),
    )
    return pilot, adaptive_observer.AdaptiveLink(pilot)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        settings = settings_from_args(args)
    except (ValueError, keys.KeyExprError) as exc:
        log.error("%s", exc)
        return 2
    try:
        history = history_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    pilot = link = None
    stray = adaptive_observer.stray_flags(args) if not args.adaptive else []
    if stray:
        log.error("%s: only with --adaptive (without it, nothing flies)", ", ".join(stray))
        return 2
    if args.adaptive:
        try:
            pilot, link = adaptive_from_args(args, settings)
        except ValueError as exc:
            log.error("%s", exc)
            return 2
    observer = Observer(settings, sensor_rng(settings.observer_id, args.seed), pilot)
    try:
        return serve(observer, zenoh_config(args), history=history, extras=link)
    except (ConfigError, SessionError) as exc:
        log.error("%s", exc)
        return 1


TRUTH_QUEUE = 4
"""Truths waiting to be observed at most (see the module docstring); 4 truths of 20,000
particles hold about 2 MB."""


class SenseExtras(Protocol):
    """What an observer does on its session beside sensing (robots.adaptive_observer's
    link): declare more (``attach``, returning what undeclares it), take in what came
    before each truth is sensed (``before``), publish more after a batch (``after``)."""

    def attach(self, session: zenoh.Session) -> Callable[[], None]: ...

    def before(self) -> None: ...

    def after(self, batch: schemas.ObservationBatch) -> None: ...


def serve(
    observer: Observer,
    config: zenoh.Config,
    *,
    stop: threading.Event | None = None,
    history: History | None = None,
    extras: SenseExtras | None = None,
) -> int:
    """Run ``observer`` until SIGINT/SIGTERM (or ``stop``); returns 0.

    With ``history``, every published batch is kept there and served on the observer's
    history queryable. ``extras`` runs on the same session and thread as the sensing.
    """
    oid = observer.settings.observer_id
    rejections = RejectCounter(log, "rejected world truth")
    mailbox = PayloadQueue(TRUTH_QUEUE)

    def sense(truth: schemas.WorldTruth) -> schemas.ObservationBatch | None:
        reason = observer.skip_reason(truth)
        if reason == "stale":
            rejections.reject(reason, f"step {truth.step} after {observer.last_step}")
        if reason is not None:
            return None
        if extras is not None:
            extras.before()
        batch = observer.step(truth)
        if extras is not None and batch is not None:
            extras.after(batch)
        return batch

    published = serve_sensor(
        config,
        stop,
        role=ROLE,
        sensor_id=oid,
        key=keys.observations_key(oid),
        history_key=keys.observer_history_key(oid),
        history=history,
        what="batches",
        mailbox=mailbox,
        rejections=rejections,
        ready=lambda: log.info(
            "observer %s ready (field of view %s)", oid, list(observer.settings.fov)
        ),
        sense=sense,
        attach=None if extras is None else extras.attach,
    )
    log.info(
        "observer %s stopped: %d batches published, %d truths received, rejected %s",
        oid,
        published,
        mailbox.received,
        rejections.counts,
    )
    return 0
