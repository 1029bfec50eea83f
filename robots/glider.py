"""`swarm glider`: a drifter carried by the flow, reporting where it is and what it feels.

On the world's simulated clock it advances its own true position with the flow model and
publishes a GliderFix on ``fleet/glider/<id>/fix``: its position and the flow velocity
there, each with Gaussian noise. ``Glider`` is the zenoh-free sensor; ``serve`` runs it
with robots.sensors (docs/sensors.md: missed truths, restarts, the history)."""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from robots import flows
from robots.flows import FLOW_NAMES, make_flow
from robots.sensors import add_history_arguments, history_from_args, sensor_rng, serve_sensor
from swarm.wire import keys, schemas
from swarm.wire.history import History
from swarm.wire.mailbox import LatestPayload
from swarm.wire.rejects import RejectCounter

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

ROLE = "glider"


def _point(position: ArrayLike, name: str = "position") -> np.ndarray:
    return flows.as_points(np.reshape(np.asarray(position, dtype=np.float64), (1, 2)), name)


MAX_SUBSTEPS = 1000
"""Most RK4 steps one truth's gap is integrated in (a longer gap takes longer steps)."""


def advance_glider(
    position: ArrayLike,
    flow: flows.Flow,
    t: float,
    dt: float,
    max_step: float | None = None,
) -> np.ndarray:
    """The position (2,) a glider at ``position`` at time ``t`` reaches at ``t + dt``.

    One RK4 step of the flow (wrapped along periodic axes), or ceil(|dt| / max_step)
    equal ones when ``max_step`` is given and |dt| is longer, MAX_SUBSTEPS at most: one
    odd pair of truth times (1e-7 s apart, then a 10 s gap) must not cost 1e8 steps.
    """
    point = _point(position)
    t, dt = float(t), float(dt)
    if not (math.isfinite(t) and math.isfinite(dt)):
        raise ValueError(f"t and dt must be finite, got {t}, {dt}")
    steps = 1
    if max_step is not None:
        if not (math.isfinite(max_step) and max_step > 0):
            raise ValueError(f"max_step must be a positive number, got {max_step}")
        # A hair of slack: a gap of 2 dt measured as 2.0000000001 dt is two steps.
        steps = min(MAX_SUBSTEPS, max(1, math.ceil(abs(dt) / max_step - 1e-9)))
    h = dt / steps
    for i in range(steps):
        point = flows.step(flow, point, t + i * h, h)
    return point[0]


def glider_fix(
    glider_id: str,
    seq: int,
    t: float,
    position: ArrayLike,
    flow: flows.Flow,
    rng: np.random.Generator,
    noise: float = 0.0,
    velocity_noise: float | None = None,
    stamp: float | None = None,
) -> schemas.GliderFix:
    """The fix of a glider truly at ``position`` at ``t``: position + N(0, noise^2) and
    flow velocity there + N(0, velocity_noise^2) per component (velocity_noise defaults
    to ``noise``). Draws two normals for the position, then two for the velocity.
    """
    point = _point(position)
    velocity_noise = noise if velocity_noise is None else velocity_noise
    for name, value in (("noise", noise), ("velocity_noise", velocity_noise)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative number, got {value}")
    seen = point[0] + noise * rng.standard_normal(2)
    velocity = flow.velocity(point, t)[0] + velocity_noise * rng.standard_normal(2)
    return schemas.GliderFix(
        glider=glider_id,
        seq=seq,
        t=t,
        stamp=time.time() if stamp is None else stamp,
        position=(float(seen[0]), float(seen[1])),
        velocity=(float(velocity[0]), float(velocity[1])),
    )


class Drift:
    """Being carried by the flow on the world's simulated clock, zenoh-free.

    ``to(t, world_step)`` moves the true position to the truth's time ``t`` and returns it
    (None for a stale truth): the first truth sets the clock at ``start``; a gap is
    integrated in sub-steps no longer than the shortest step seen, so a missed truth costs
    no accuracy; a truth of step 0 after later steps is a restarted world, back to the start.
    """

    def __init__(self, name: str, flow: flows.Flow, start: Sequence[float]):
        self.name = name
        self.flow = flow
        self.start = flow.wrap(_point(start, "start"))[0]
        self.position = self.start.copy()
        self.t: float | None = None
        self.last_step: int | None = None
        self.min_dt: float | None = None

    def outside_domain(self) -> bool:
        """True if the start lies outside the flow's bounds along a non-periodic axis."""
        for axis, period in enumerate(self.flow.period):
            lo, hi = self.flow.bounds[axis]
            if period is None and not lo <= self.start[axis] <= hi:
                return True
        return False

    def skip_reason(self, t: float, world_step: int) -> str | None:
        """Why a truth at (t, world_step) would move nothing ("stale"), or None."""
        if self.t is None or t > self.t:
            return None
        if world_step == 0 and self.last_step:  # the world restarted
            return None
        return "stale"

    def to(self, t: float, world_step: int) -> np.ndarray | None:
        if self.skip_reason(t, world_step) is not None:
            return None
        if self.t is None or t <= self.t:  # first truth, or a restarted world
            if self.t is not None:
                log.info("%s: the world restarted, back to the start", self.name)
            self.position = self.start.copy()
        else:
            dt = t - self.t
            self.min_dt = dt if self.min_dt is None else min(self.min_dt, dt)
            self.position = advance_glider(self.position, self.flow, self.t, dt, self.min_dt)
        self.t, self.last_step = t, world_step
        return self.position


def add_drift_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--id``, ``--flow``, ``--start``, ``--noise`` and ``--seed``: what every sensor that
    drifts with the flow takes (a glider, a drifter buoy)."""
    parser.add_argument("--id", required=True, help=f"{what} id (one key chunk)")
    parser.add_argument("--flow", required=True, choices=FLOW_NAMES, help="flow model")
    parser.add_argument(
        "--start", type=float, nargs=2, required=True, metavar=("X", "Y"), help="start position"
    )
    parser.add_argument(
        "--noise", type=float, default=0.0, metavar="SIGMA", help="position noise std (default: 0)"
    )
    parser.add_argument(
        "--seed", type=int, help="seed (with the id; default: derived from the id alone)"
    )


class Glider:
    """A glider's logic, zenoh-free: ``step(t, world_step)`` is the fix to publish, or None.

    ``position`` is the true (noise-free) position at time ``t`` (None before the first
    truth). ``seq`` numbers fixes from 0 and never goes back.
    """

    def __init__(
        self,
        glider_id: str,
        flow: flows.Flow,
        start: Sequence[float],
        rng: np.random.Generator,
        noise: float = 0.0,
        velocity_noise: float | None = None,
    ):
        self.glider_id = keys.validate_id(glider_id, "glider id")
        self.drift = Drift(f"glider {glider_id}", flow, start)
        self.flow = flow
        self.start = self.drift.start
        self.rng = rng
        self.noise = noise
        self.velocity_noise = noise if velocity_noise is None else velocity_noise
        for name, value in (("noise", self.noise), ("velocity noise", self.velocity_noise)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        self.seq = 0

    @property
    def position(self) -> np.ndarray:
        return self.drift.position

    @property
    def t(self) -> float | None:
        return self.drift.t

    @property
    def last_step(self) -> int | None:
        return self.drift.last_step

    @property
    def min_dt(self) -> float | None:
        return self.drift.min_dt

    def outside_domain(self) -> bool:
        return self.drift.outside_domain()

    def skip_reason(self, t: float, world_step: int) -> str | None:
        return self.drift.skip_reason(t, world_step)

    def step(
        self, t: float, world_step: int, stamp: float | None = None
    ) -> schemas.GliderFix | None:
        """Advance to the truth's time ``t`` and return the fix there (None if stale)."""
        position = self.drift.to(t, world_step)
        if position is None:
            return None
        fix = glider_fix(
            self.glider_id,
            self.seq,
            t,
            position,
            self.flow,
            self.rng,
            self.noise,
            self.velocity_noise,
            stamp,
        )
        self.seq += 1
        return fix


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    add_drift_arguments(parser, "glider")
    parser.add_argument(
        "--velocity-noise",
        type=float,
        metavar="SIGMA",
        help="velocity noise std (default: --noise)",
    )
    add_history_arguments(parser, "fixes")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        glider = Glider(
            args.id,
            make_flow(args.flow),
            args.start,
            sensor_rng(args.id, args.seed),
            args.noise,
            args.velocity_noise,
        )
        history = history_from_args(args)
    except (ValueError, keys.KeyExprError) as exc:
        log.error("%s", exc)
        return 2
    if glider.outside_domain():
        log.warning("glider %s starts outside the %s domain", glider.glider_id, args.flow)
    try:
        return serve(glider, zenoh_config(args), history=history)
    except (ConfigError, SessionError) as exc:
        log.error("%s", exc)
        return 1


def serve(
    glider: Glider,
    config: zenoh.Config,
    *,
    stop: threading.Event | None = None,
    history: History | None = None,
) -> int:
    """Run ``glider`` until SIGINT/SIGTERM (or ``stop``); returns 0.

    With ``history``, every published fix is kept there and served on the glider's history
    queryable.
    """
    gid = glider.glider_id
    rejections = RejectCounter(log, "rejected world truth")
    mailbox = LatestPayload()

    def sense(truth: schemas.WorldTruth) -> schemas.GliderFix | None:
        fix = glider.step(truth.t, truth.step)
        if fix is None:
            rejections.reject("stale", f"t {truth.t} after {glider.t}")
        return fix

    published = serve_sensor(
        config,
        stop,
        role=ROLE,
        sensor_id=gid,
        key=keys.glider_fix_key(gid),
        history_key=keys.glider_history_key(gid),
        history=history,
        what="fixes",
        mailbox=mailbox,
        rejections=rejections,
        ready=lambda: log.info("glider %s ready (start %s)", gid, glider.start.tolist()),
        sense=sense,
    )
    log.info(
        "glider %s stopped: %d fixes published, %d truths received (%d superseded), rejected %s",
        gid,
        published,
        mailbox.received,
        mailbox.superseded,
        rejections.counts,
    )
    return 0
