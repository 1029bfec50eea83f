"""What a scenario file says, as frozen dataclasses: the router, the world, the estimator
and fusion, observers, gliders, extra processes and security (swarm.app.scenario.parse
reads them from TOML; swarm.app.scenario.plan derives the command lines)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from estimator.set_count import AUTO
from robots import flows
from swarm.app import certs
from swarm.app.scenario import tables
from swarm.app.scenario.tables import ScenarioError


@dataclass(frozen=True)
class RouterSpec:
    endpoint: str  # what every client connects to
    id: str = "router"
    listen: tuple[str, ...] = ()  # default: (endpoint,)
    connect: tuple[str, ...] = ()  # other routers (multi-host)
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class WorldSpec:
    flow: str
    particles: int | None  # None: the paper layout's own count
    dt: float
    rate: float
    steps: int
    layout: str = "uniform"
    seed: int = 0
    id: str = "world"
    model_seed: int | None = None  # tank only: a noisy model of the gyre (swarm world)

    @property
    def n_particles(self) -> int:
        """How many particles the world has (about ``particles`` for the grid layout)."""
        return flows.FLOWS[self.flow].paper_particles if self.particles is None else self.particles

    @property
    def last_t(self) -> float:
        return self.steps * self.dt


@dataclass(frozen=True)
class ReplaySpec:
    """A recording replayed in its own time instead of a simulated world (``[replay]``):
    an aerial observer ``id`` publishing every distinct time of ``data`` (swarm replay).
    ``last_t`` (the recording's last time, s) and ``dt`` (its annotation step) are read
    from the file when the scenario is, so a bad file is refused then."""

    data: Path
    last_t: float
    dt: float
    id: str = "replay"
    speed: float = 1.0
    fps: float | None = None
    given_dt: float | None = None
    noise: float | None = None
    miss: float | None = None
    seed: int | None = None
    wait_for: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class EstimatorSpec:
    """The fusion's estimator flags; defaults are those of the ``swarm fusion`` contract."""

    n_sets: int | str = 3  # or "auto": the count chosen from the spectrum, up to max_sets
    max_sets: int = 10
    kernel: str = "gaussian"
    sigma: float = 0.75
    eps: float = 1e-5
    scale_eps: bool = True
    centre: bool = False
    n_features: int = 100
    period_x: float | None = None  # resolved: "flow" has become a number
    window: int = 5
    seed: int = 0
    solver: str = "nystrom"

    def estimator_params(self) -> dict[str, Any]:
        """Keyword arguments of estimator.OnlineCoherentSets for these flags."""
        return dict(
            n_sets=self.n_sets,
            max_sets=self.max_sets,
            kernel=self.kernel,
            sigma=self.sigma,
            eps=self.eps,
            scale_eps=self.scale_eps,
            centre=self.centre,
            n_features=self.n_features,
            period=None if self.period_x is None else (self.period_x, None),
            solver=self.solver,
            random_state=self.seed,
        )

    @property
    def largest_count(self) -> int:
        """The most sets the estimator can give: n_sets, or max_sets with "auto"."""
        return self.max_sets if self.n_sets == AUTO else int(self.n_sets)


@dataclass(frozen=True)
class FusionSpec:
    id: str = "fusion"
    min_observed: int = 10


@dataclass(frozen=True)
class ObserverSpec:
    id: str
    fov: tuple[float, float, float, float]
    fov_velocity: tuple[float, float] | None = None
    noise: float | None = None
    miss: float | None = None
    every: int | None = None
    seed: int | None = None
    flow: str | None = None  # the domain a moving (or adaptive) field of view stays in
    adaptive: bool = False  # flies by the coverage policy (docs/coverage.md)
    max_speed: float | None = None  # adaptive only: domain units per world time unit
    max_turn_rate: float | None = None  # adaptive only: rad per world time unit
    endurance: float | None = None  # adaptive only: world time aloft


@dataclass(frozen=True)
class GliderSpec:
    id: str
    flow: str
    start: tuple[float, float]
    noise: float | None = None
    seed: int | None = None


@dataclass(frozen=True)
class ProcessSpec:
    """An extra process: a swarm subcommand (``swarm``) or any program (``exec``)."""

    name: str
    role: str = "process"
    swarm: str | None = None
    exec: tuple[str, ...] | None = None
    args: tuple[str, ...] = ()
    zenoh: bool = True
    ready: str | None = None
    oneshot: bool = False
    env: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class SecuritySpec:
    """TLS with mutual authentication and access control (``[security]``)."""

    certs: Path  # the certificate directory (resolved against the scenario file's)
    extra: tuple[certs.Identity, ...] = ()  # processes run by hand
    hosts: tuple[str, ...] = ()  # more names of the router, for its certificate

    def tls(self, identity: certs.Identity) -> certs.TlsPaths:
        return certs.paths(self.certs, identity)


@dataclass(frozen=True)
class Scenario:
    name: str
    router: RouterSpec
    duration: float = 60.0
    until: str = "done"
    settle: float = 3.0
    ready_timeout: float = 30.0
    stop_grace: float = 10.0
    zenoh_args: tuple[str, ...] = ()
    wait_for: tuple[tuple[str, str], ...] = ()  # (role, id) of processes started elsewhere
    world: WorldSpec | None = None
    replay: ReplaySpec | None = None
    estimator: EstimatorSpec | None = None
    fusion: FusionSpec | None = None
    observers: tuple[ObserverSpec, ...] = ()
    gliders: tuple[GliderSpec, ...] = ()
    processes: tuple[ProcessSpec, ...] = ()
    security: SecuritySpec | None = None

    @property
    def router_endpoint(self) -> str:
        return self.router.endpoint

    @property
    def runs_fusion(self) -> bool:
        return self.estimator is not None or self.fusion is not None

    @property
    def process_zenoh_args(self) -> tuple[str, ...]:
        """The zenoh_args without the monitor's certificate flags (a secure scenario's
        zenoh_args end with them: the launcher's monitor connects with them; every
        process has its own)."""
        args = self.zenoh_args
        if self.security is not None:
            monitor = self.security.tls(certs.MONITOR).args()
            if args[len(args) - len(monitor) :] == monitor:
                return args[: len(args) - len(monitor)]
        return args

    def with_router(self, endpoint: str) -> Scenario:
        """The same scenario on another router endpoint (listened on and connected to)."""
        endpoint = tables.endpoint("--router", endpoint)
        if self.security is not None:
            tables.secure_endpoint("--router", endpoint)
        router = dataclasses.replace(self.router, endpoint=endpoint, listen=(endpoint,))
        return dataclasses.replace(self, router=router)

    def with_certs(self, directory: str | Path) -> Scenario:
        """The same secure scenario with its certificates in another directory."""
        if self.security is None:
            raise ScenarioError("--certs", "the scenario has no [security] table")
        security = dataclasses.replace(self.security, certs=Path(directory).resolve())
        monitor = security.tls(certs.MONITOR).args()
        zenoh_args = (*self.process_zenoh_args, *monitor)
        return dataclasses.replace(self, security=security, zenoh_args=zenoh_args)

    @property
    def time_step(self) -> float | None:
        """Seconds between the steps of the scenario's clock (the world's or the replay's)."""
        if self.world is not None:
            return self.world.dt
        return None if self.replay is None else self.replay.dt

    def last_observed_t(self) -> float | None:
        """World time of the last step any observer looks at (None without a clock).

        Observers observe steps that are multiples of their ``every`` (default: 1); with
        gliders only, every step counts; a replay ends at its recording's last time.
        """
        if self.replay is not None:
            return self.replay.last_t
        if self.world is None:
            return None
        steps = self.world.steps
        if self.observers:
            last = max((steps // (o.every or 1)) * (o.every or 1) for o in self.observers)
        else:
            last = steps
        return last * self.world.dt
