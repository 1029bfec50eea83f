"""`swarm world`: the simulated reality, published as WorldTruth on ``fleet/world/truth``.

The pure part is ``initial_state`` and ``advance`` (N particles of a flow model, one RK4
step per tick; no zenoh, deterministic for a seeded Generator); the process around it is
``serve``, ``rate`` ticks per second for steps 0..K. Only the simulated sensors and the
evaluation read the truth; the fusion never does (docs/sensors.md)."""

from __future__ import annotations

import argparse
import logging
import math
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from robots import flows
from swarm.wire import keys, schemas

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

ROLE = "world"

LAYOUTS = ("uniform", "grid", "paper")


# --------------------------------------------------------------------------------------
# The pure world.


@dataclass(frozen=True, eq=False)
class WorldState:
    """The world at one step: particle ``ids`` (n,) int64 and ``positions`` (n, 2).

    Both arrays are read-only; ``advance`` returns a new state.
    """

    step: int
    t: float
    ids: np.ndarray
    positions: np.ndarray

    def __post_init__(self) -> None:
        ids = np.array(self.ids, dtype=np.int64)
        positions = flows.as_points(self.positions, "positions").copy()
        if ids.shape != (positions.shape[0],):
            raise ValueError(
                f"ids must have shape ({positions.shape[0]},) to match the positions, "
                f"got {ids.shape}"
            )
        ids.flags.writeable = False
        positions.flags.writeable = False
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "positions", positions)

    @property
    def n(self) -> int:
        return int(self.ids.size)


def grid_shape(flow: flows.Flow, n: int) -> tuple[int, int]:
    """(nx, ny) of a grid of about ``n`` cells that are as square as the domain allows.

    nx = round(sqrt(n * width / height)), ny = round(n / nx), each at least 1; nx * ny
    is ``n`` exactly when the domain's aspect allows it (200 on the 2 x 1 double gyre:
    20 x 10), else close to it.
    """
    if n < 1:
        raise ValueError(f"a grid needs at least one particle, got {n}")
    (xmin, xmax), (ymin, ymax) = flow.bounds
    nx = max(1, round(math.sqrt(n * (xmax - xmin) / (ymax - ymin))))
    ny = max(1, round(n / nx))
    return nx, ny


def initial_state(
    flow: flows.Flow, n: int | None, layout: str, rng: np.random.Generator
) -> WorldState:
    """Step 0 (t = 0): particles 0..N-1 placed by ``layout``.

    ``uniform``: n positions drawn with ``rng``; ``grid``: cell centres of a
    ``grid_shape(flow, n)`` grid (about n particles, no randomness); ``paper``: the
    paper's layout of this flow, whose size is fixed (``n`` must be None or that size).
    """
    if layout == "uniform":
        if n is None:
            raise ValueError("the uniform layout needs a number of particles")
        positions = flows.uniform_particles(flow, n, rng)
    elif layout == "grid":
        if n is None:
            raise ValueError("the grid layout needs a number of particles")
        positions = flows.grid_particles(flow, *grid_shape(flow, n))
    elif layout == "paper":
        count = flows.paper_count(flow)
        if n is not None and n != count:
            raise ValueError(
                f"the paper layout of {type(flow).__name__} has {count} particles, "
                f"got --particles {n} (omit it or pass {count})"
            )
        positions = flows.paper_particles(flow, rng)
    else:
        raise ValueError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    if positions.shape[0] > schemas.MAX_PARTICLES:
        raise ValueError(
            f"{positions.shape[0]} particles do not fit in one WorldTruth "
            f"(at most {schemas.MAX_PARTICLES})"
        )
    return WorldState(0, 0.0, np.arange(positions.shape[0], dtype=np.int64), positions)


def advance(state: WorldState, flow: flows.Flow, dt: float) -> WorldState:
    """The next step: one RK4 step of every particle, wrapped, to t = (step + 1) * dt.

    The new time is computed from the step count, not accumulated, so that t = step * dt
    holds exactly at every step (the integration step is that t minus ``state.t``).
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    step = state.step + 1
    t = step * dt
    positions = flows.step(flow, state.positions, state.t, t - state.t)
    return WorldState(step, t, state.ids, positions)


def truth_message(state: WorldState) -> schemas.WorldTruth:
    """The WorldTruth of a state."""
    return schemas.WorldTruth(t=state.t, step=state.step, ids=state.ids, positions=state.positions)


# --------------------------------------------------------------------------------------
# The process.


@dataclass(frozen=True)
class WorldSettings:
    """What ``swarm world`` was asked to simulate."""

    world_id: str
    flow: str
    particles: int | None
    layout: str
    seed: int
    dt: float
    rate: float
    steps: int
    model_seed: int | None = None

    def __post_init__(self) -> None:
        keys.validate_id(self.world_id, "world id")
        if self.model_seed is not None and self.flow != "tank":
            raise ValueError(f"--model-seed is for the tank flow, not {self.flow}")
        if self.flow not in flows.FLOWS:
            raise ValueError(f"unknown flow {self.flow!r}; known: {', '.join(flows.FLOW_NAMES)}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"unknown layout {self.layout!r}; known: {', '.join(LAYOUTS)}")
        if self.particles is not None and self.particles < 1:
            raise ValueError(f"--particles must be positive, got {self.particles}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"--dt must be a positive number, got {self.dt}")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"--rate must be a positive number, got {self.rate}")
        if self.steps < 0:
            raise ValueError(f"--steps must be non-negative, got {self.steps}")


class World:
    """The world as a process steps it: each ``next_truth`` is one step, K + 1 in all.

    Zenoh-free. ``next_truth`` returns the current state's WorldTruth and advances the
    state; after step K has been returned, ``done`` is True and it returns None.
    """

    def __init__(self, settings: WorldSettings):
        self.settings = settings
        self.flow = flows.make_flow(settings.flow)
        if settings.model_seed is not None:
            # A noisy model of the tank, as the paper computes its sets from: the same draw
            # as `swarm navigate` makes from a Generator seeded so.
            self.flow = self.flow.perturbed(np.random.default_rng(settings.model_seed))
            log.info("simulating a noisy model of the tank: %s", self.flow)
        self.state = initial_state(
            self.flow, settings.particles, settings.layout, np.random.default_rng(settings.seed)
        )
        self.done = False

    def next_truth(self) -> schemas.WorldTruth | None:
        if self.done:
            return None
        truth = truth_message(self.state)
        if self.state.step >= self.settings.steps:
            self.done = True
        else:
            self.state = advance(self.state, self.flow, self.settings.dt)
        return truth


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("--id", default="world", help="presence id (default: world)")
    parser.add_argument("--flow", required=True, choices=flows.FLOW_NAMES, help="flow model")
    parser.add_argument(
        "--particles",
        type=int,
        metavar="N",
        help="number of particles (about N for the grid layout; the paper layout has its own)",
    )
    parser.add_argument(
        "--layout", choices=LAYOUTS, default="uniform", help="initial layout (default: uniform)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the layout (default: 0)")
    parser.add_argument("--dt", type=float, required=True, help="simulated time per step")
    parser.add_argument(
        "--rate", type=float, required=True, metavar="HZ", help="steps per wall-clock second"
    )
    parser.add_argument(
        "--steps", type=int, required=True, metavar="K", help="publish steps 0..K, then idle"
    )
    parser.add_argument(
        "--model-seed",
        type=int,
        metavar="SECONDS",
        help="tank only: simulate a noisy model of the gyre (robots.flows.SingleGyre.perturbed "
        "with a Generator seeded S) instead of the gyre itself",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config
    from swarm.wire.session import SessionError

    try:
        settings = WorldSettings(
            world_id=args.id,
            flow=args.flow,
            particles=args.particles,
            layout=args.layout,
            seed=args.seed,
            dt=args.dt,
            rate=args.rate,
            steps=args.steps,
            model_seed=args.model_seed,
        )
        world = World(settings)
    except (ValueError, keys.KeyExprError) as exc:
        log.error("%s", exc)
        return 2
    try:
        return serve(world, zenoh_config(args))
    except (ConfigError, SessionError) as exc:
        log.error("%s", exc)
        return 1


def serve(world: World, config: zenoh.Config, *, stop: threading.Event | None = None) -> int:
    """Run ``world`` until SIGINT/SIGTERM (or ``stop``); returns 0."""
    from swarm.wire.presence import declare_presence
    from swarm.wire.session import StopSignal, open_session, run_until_signal

    settings = world.settings
    published = 0
    with StopSignal(event=stop) as stopper, open_session(config) as session:
        token = declare_presence(session, ROLE, settings.world_id)
        publisher = session.declare_publisher(keys.WORLD_TRUTH_KEY, encoding=schemas.ENCODING)

        def tick() -> None:
            nonlocal published
            truth = world.next_truth()
            if truth is None:
                return
            publisher.put(truth.to_bytes())
            published += 1
            if world.done:
                log.info("world done: published steps 0..%d (t = %g)", truth.step, truth.t)

        log.info(
            "world ready: %s, %d particles (%s layout, seed %d), dt %g, %g Hz, steps 0..%d",
            settings.flow,
            world.state.n,
            settings.layout,
            settings.seed,
            settings.dt,
            settings.rate,
            settings.steps,
        )
        try:
            run_until_signal(tick, period=1.0 / settings.rate, stop=stopper)
        finally:
            publisher.undeclare()
            token.undeclare()
    log.info("world stopped (id %s): published %d truths", settings.world_id, published)
    return 0
