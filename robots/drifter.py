"""`swarm drifter`: a surface drifter buoy carried by the flow, reporting GPS fixes.

The most common instrument of ocean flows: no motor, no flow sensor, a position by
satellite every few minutes that does not always get through. On the world's simulated
clock it drifts with the flow (robots.glider.Drift) and, every ``--every``-th truth,
publishes its position plus Gaussian noise as a GliderFix with no velocity (NaN) on
``fleet/drifter/<id>/fix``, unless the uplink drops that fix (``--dropout``). The fusion
fuses drifters as particles, as it does gliders. This kind was added as CONTRIBUTING.md
says: this module and one entry of swarm/wire/roles.py.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from robots import flows
from robots.flows import make_flow
from robots.glider import Drift, add_drift_arguments
from robots.sensors import add_history_arguments, history_from_args, sensor_rng, serve_sensor
from swarm.wire import keys, roles, schemas
from swarm.wire.history import History
from swarm.wire.mailbox import LatestPayload
from swarm.wire.rejects import RejectCounter

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

ROLE = "drifter"
NO_VELOCITY = (math.nan, math.nan)


class Drifter:
    """A drifter's logic, zenoh-free: ``step(t, world_step)`` is the fix to publish, or None
    (a stale truth, a step it does not report, a fix the uplink dropped).

    Every reported step draws the dropout first, then (if the fix gets through) two normals
    for the position noise, from ``rng``.
    """

    def __init__(
        self,
        drifter_id: str,
        flow: flows.Flow,
        start: Sequence[float],
        rng: np.random.Generator,
        *,
        noise: float = 0.0,
        every: int = 1,
        dropout: float = 0.0,
    ):
        self.drifter_id = keys.validate_id(drifter_id, "drifter id")
        if not (math.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise must be a non-negative number, got {noise}")
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every!r}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.drift = Drift(f"drifter {drifter_id}", flow, start)
        self.rng, self.noise, self.every, self.dropout = rng, noise, every, dropout
        self.seq = 0
        self.dropped = 0

    def step(
        self, t: float, world_step: int, stamp: float | None = None
    ) -> schemas.GliderFix | None:
        position = self.drift.to(t, world_step)
        if position is None or world_step % self.every:
            return None
        if self.rng.random() < self.dropout:
            self.dropped += 1
            return None
        seen = position + self.noise * self.rng.standard_normal(2)
        fix = schemas.GliderFix(
            glider=self.drifter_id,
            seq=self.seq,
            t=t,
            stamp=time.time() if stamp is None else stamp,
            position=(float(seen[0]), float(seen[1])),
            velocity=NO_VELOCITY,
        )
        self.seq += 1
        return fix


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    add_drift_arguments(parser, "drifter")
    parser.add_argument(
        "--every", type=int, default=1, metavar="K", help="report every K-th world step"
    )
    parser.add_argument(
        "--dropout", type=float, default=0.0, metavar="P", help="fixes the uplink drops"
    )
    add_history_arguments(parser, "fixes")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        drifter = Drifter(
            args.id,
            make_flow(args.flow),
            args.start,
            sensor_rng(args.id, args.seed),
            noise=args.noise,
            every=args.every,
            dropout=args.dropout,
        )
        history = history_from_args(args)
    except (ValueError, keys.KeyExprError) as exc:
        log.error("%s", exc)
        return 2
    if drifter.drift.outside_domain():
        log.warning("drifter %s starts outside the %s domain", args.id, args.flow)
    try:
        return serve(drifter, zenoh_config(args), history=history)
    except (ConfigError, SessionError) as exc:
        log.error("%s", exc)
        return 1


def serve(
    drifter: Drifter,
    config: zenoh.Config,
    *,
    stop: threading.Event | None = None,
    history: History | None = None,
) -> int:
    """Run ``drifter`` until SIGINT/SIGTERM (or ``stop``); returns 0."""
    source = roles.role(ROLE).source
    assert source is not None
    did = drifter.drifter_id
    rejections = RejectCounter(log, "rejected world truth")
    mailbox = LatestPayload()

    def sense(truth: schemas.WorldTruth) -> schemas.GliderFix | None:
        if drifter.drift.skip_reason(truth.t, truth.step) is not None:
            rejections.reject("stale", f"t {truth.t} after {drifter.drift.t}")
            return None
        return drifter.step(truth.t, truth.step)

    published = serve_sensor(
        config,
        stop,
        role=ROLE,
        sensor_id=did,
        key=source.channel.key(id=did),
        history_key=source.history.key(id=did),
        history=history,
        what="fixes",
        mailbox=mailbox,
        rejections=rejections,
        ready=lambda: log.info("drifter %s ready (start %s)", did, drifter.drift.start.tolist()),
        sense=sense,
    )
    log.info(
        "drifter %s stopped: %d fixes published, %d truths received (%d superseded), "
        "rejected %s; %d dropped by the uplink",
        did,
        published,
        mailbox.received,
        mailbox.superseded,
        rejections.counts,
        drifter.dropped,
    )
    return 0
