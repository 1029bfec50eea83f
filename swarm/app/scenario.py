"""Scenario files: the swarm's process graph as data (``deploy/*.toml``).

A scenario says which processes run and with what settings; ``swarm up`` reads one and
derives every command line from it (the CLI contracts of ``swarm world``, ``observer``,
``glider``, ``fusion`` and ``router``). Nothing about the graph is written in Python:
adding an observer is adding an ``[[observer]]`` table. In the style of dora-rs
dataflow files.

Tables (every one optional except ``[scenario]``; unknown keys are errors, so a typo
cannot be silently ignored)::

    [scenario]                  name, router (the endpoint clients connect to),
                                duration, until, settle, ready_timeout, stop_grace,
                                zenoh_args, wait_for
    [router]                    id, listen, connect, args
    [world]                     id, flow, particles, layout, dt, rate, steps, seed,
                                model_seed (tank: a noisy model of the gyre)
    [estimator]                 n_sets, kernel, sigma, eps, scale_eps, centre,
                                n_features, period_x, window, seed, solver
    [fusion]                    id, min_observed
    [[observer]]                id, fov, fov_velocity, noise, miss, every, seed, flow
    [[glider]]                  id, start, noise, seed, flow
    [[process]]                 name, role, swarm | exec, args, zenoh, ready,
                                oneshot, env
    [security]                  certs, extra, hosts

The world runs if ``[world]`` is present, the fusion if ``[estimator]`` or ``[fusion]``
is; the router always. ``world.particles`` may be left out with ``layout = "paper"``.
Optional observer and glider settings that are left out are not passed, so the
process's own default applies; the estimator's settings are always passed (the
evaluation refits the same estimator and must know them). A moving field of view
(``fov_velocity``) bounces within the domain of the observer's ``flow`` (default: the
world's), passed as the observer's ``--flow``.
``period_x = "flow"`` takes the period of the world's flow (``BickleyJet().x_period``).

``wait_for = ["observer/o1", ...]`` lists processes started elsewhere (another host's
``swarm up``) whose presence tokens the launcher waits for before it starts the world.

``[[process]]`` entries are extra processes: ``swarm = "planner"`` runs a swarm
subcommand (with ``-e <router>`` and the zenoh_args appended unless ``zenoh = false``),
``exec = [...]`` any program. In ``args``/``exec`` the literal texts ``{router}`` and
``{python}`` become the router endpoint and this interpreter; nothing else is
substituted, so Python snippets keep their braces.

``[security]`` makes a secure deployment (deploy/secure.toml): every router endpoint
must then be ``tls/...``; ``certs`` names the certificate directory (relative to the
scenario file) that ``swarm certs DIR --scenario FILE`` fills (swarm/certs.py); every
client gets ``--tls-ca`` and its own ``--tls-cert/--tls-key`` (the identity of its
presence token, ``<role>/<id>``; a ``[[process]]``'s id is the value of ``--id`` in its
``args``, else its name; ``{certs}`` in an ``exec`` or ``args`` becomes the directory);
the router gets its certificate and the access control made from the scenario's
processes (``access.access_control``), so adding an observer grants it its keys. The
launcher's own client (the monitor) connects as ``monitor/launcher``, read-only: the
zenoh_args carry its flags, and each process's own follow them. ``extra`` lists the
identities of processes run by hand (``["planner/planner", "boat/1"]``, as wait_for's
are), ``hosts`` more names or addresses the router is reached at (for its certificate).

Validation errors are ScenarioError, whose message starts with the field:
``observer[2].fov: expected 4 numbers, got 3`` (arrays of tables count from 0).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from swarm.app import access
from swarm.app import certs as certs_mod
from swarm.wire import keys

FLOW_NAMES = ("double_gyre", "bickley_jet", "tank")
LAYOUTS = ("uniform", "grid", "paper")
KERNELS = ("gaussian", "polynomial")
SOLVERS = ("nystrom", "exact")
UNTIL = ("done", "duration")
MAX_PARTICLES = 200_000  # schemas.MAX_PARTICLES (one WorldTruth message), without msgpack

# The fields each table may hold; anything else is an error (a typo must not be ignored).
FIELDS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "scenario": (
            "name",
            "router",
            "duration",
            "until",
            "settle",
            "ready_timeout",
            "stop_grace",
            "zenoh_args",
            "wait_for",
        ),
        "router": ("id", "listen", "connect", "args"),
        "world": ("id", "flow", "particles", "layout", "dt", "rate", "steps", "seed", "model_seed"),
        "estimator": (
            "n_sets",
            "kernel",
            "sigma",
            "eps",
            "scale_eps",
            "centre",
            "n_features",
            "period_x",
            "window",
            "seed",
            "solver",
        ),
        "fusion": ("id", "min_observed"),
        "observer": ("id", "fov", "fov_velocity", "noise", "miss", "every", "seed", "flow"),
        "glider": ("id", "start", "noise", "seed", "flow"),
        "process": ("name", "role", "swarm", "exec", "args", "zenoh", "ready", "oneshot", "env"),
        "security": ("certs", "extra", "hosts"),
    }
)
TABLES = tuple(FIELDS)

# Start stages: the router first, then every process that listens, then the world (so
# that nobody misses its first steps).
STAGE_ROUTER, STAGE_SERVICES, STAGE_WORLD = 0, 1, 2

_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_TCP_LIKE = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9a-fA-F:.]+\]|[^:/\s\[\]]+):(\d+)$")


class ScenarioError(ValueError):
    """A scenario that does not fit; ``field`` says where ("observer[2].fov")."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


# --------------------------------------------------------------------------------------
# The scenario, as frozen dataclasses.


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
        return _paper_count(self.flow) if self.particles is None else self.particles

    @property
    def last_t(self) -> float:
        return self.steps * self.dt


@dataclass(frozen=True)
class EstimatorSpec:
    """The fusion's estimator flags; defaults are those of the ``swarm fusion`` contract."""

    n_sets: int = 3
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
    flow: str | None = None  # the domain a moving field of view bounces in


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
    extra: tuple[certs_mod.Identity, ...] = ()  # processes run by hand
    hosts: tuple[str, ...] = ()  # more names of the router, for its certificate

    def tls(self, identity: certs_mod.Identity) -> certs_mod.TlsPaths:
        return certs_mod.paths(self.certs, identity)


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
    estimator: EstimatorSpec | None = None
    fusion: FusionSpec | None = None
    observers: tuple[ObserverSpec, ...] = ()
    gliders: tuple[GliderSpec, ...] = ()
    processes: tuple[ProcessSpec, ...] = ()
    security: SecuritySpec | None = None

    @property
    def router_endpoint(self) -> str:
        return self.router.endpoint

    def with_router(self, endpoint: str) -> Scenario:
        """The same scenario on another router endpoint (listened on and connected to)."""
        endpoint = _endpoint("--router", endpoint)
        if self.security is not None:
            _secure_endpoint("--router", endpoint)
        router = dataclasses.replace(self.router, endpoint=endpoint, listen=(endpoint,))
        return dataclasses.replace(self, router=router)

    def with_certs(self, directory: str | Path) -> Scenario:
        """The same secure scenario with its certificates in another directory."""
        if self.security is None:
            raise ScenarioError("--certs", "the scenario has no [security] table")
        security = dataclasses.replace(self.security, certs=Path(directory).resolve())
        monitor = security.tls(certs_mod.MONITOR).args()
        zenoh_args = (*_process_zenoh_args(self), *monitor)
        return dataclasses.replace(self, security=security, zenoh_args=zenoh_args)

    def last_observed_t(self) -> float | None:
        """World time of the last step any observer looks at (None without a world).

        Observers observe steps that are multiples of their ``every`` (default 1); with
        gliders only, every step counts.
        """
        if self.world is None:
            return None
        steps = self.world.steps
        if self.observers:
            last = max((steps // (o.every or 1)) * (o.every or 1) for o in self.observers)
        else:
            last = steps
        return last * self.world.dt


# --------------------------------------------------------------------------------------
# What to run: one ProcessPlan per process, derived from the scenario.


@dataclass(frozen=True)
class ProcessPlan:
    """One process to start: its argv, how to tell it is ready, when to start it."""

    name: str  # log prefix, summary entry
    role: str
    argv: tuple[str, ...]
    stage: int
    ready: str | None = None  # regex on an output line
    done: str | None = None  # regex meaning "finished its work" (the world)
    presence: tuple[str, str] | None = None  # (role, id) of its presence token
    oneshot: bool = False
    env: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))


def process_name(role: str, process_id: str) -> str:
    """``world`` for the world with id "world", ``observer/o1`` for observer o1."""
    return role if process_id == role else f"{role}/{process_id}"


def plan(
    scenario: Scenario,
    *,
    python: str = sys.executable,
    stats_file: str | Path | None = None,
) -> tuple[ProcessPlan, ...]:
    """Every process of ``scenario``, in start order (router, services, world).

    ``stats_file`` is given to the fusion as ``--stats``.
    """
    endpoint = scenario.router.endpoint
    security = scenario.security
    zenoh_args = _process_zenoh_args(scenario)

    def client(role: str, process_id: str) -> tuple[str, ...]:
        """``-e <router>``, the zenoh_args, then (secure) the process's own certificate."""
        return ("-e", endpoint, *zenoh_args, *_tls_args(security, role, process_id))

    def swarm(*args: object) -> tuple[str, ...]:
        return (python, "-m", "swarm.cli", *map(_arg, args))

    def node(
        role: str,
        process_id: str,
        args: Sequence[object],
        ready: str,
        stage: int = STAGE_SERVICES,
        done: str | None = None,
    ) -> ProcessPlan:
        """A swarm process that is a client of the router, with its presence token."""
        return ProcessPlan(
            name=process_name(role, process_id),
            role=role,
            argv=swarm(*args, *client(role, process_id)),
            stage=stage,
            ready=ready,
            done=done,
            presence=(role, process_id),
        )

    r = scenario.router
    router_args: list[object] = ["router", "--id", r.id]
    for listen in r.listen or (endpoint,):
        router_args += ["-l", listen]
    for connect in r.connect:
        router_args += ["-e", connect]
    router_args += zenoh_args
    if security is not None:
        router_args += _tls_args(security, "router", r.id)
        acl = access.access_control(identities(scenario))
        router_args += ["--cfg", "access_control:" + json.dumps(acl, separators=(",", ":"))]
    plans = [
        ProcessPlan(
            name=process_name("router", r.id),
            role="router",
            argv=swarm(*router_args, *r.args),
            stage=STAGE_ROUTER,
            ready=rf"router {re.escape(r.id)} ready",
            presence=("router", r.id),
        )
    ]

    if scenario.estimator is not None or scenario.fusion is not None:
        e = scenario.estimator or EstimatorSpec()
        f = scenario.fusion or FusionSpec()
        args: list[object] = ["fusion", "--id", f.id, "--n-sets", e.n_sets]
        args += ["--kernel", e.kernel, "--sigma", e.sigma, "--eps", e.eps]
        args += [] if e.scale_eps else ["--no-scale-eps"]
        args += ["--centre"] if e.centre else []
        args += ["--solver", e.solver, "--n-features", e.n_features]
        args += [] if e.period_x is None else ["--period-x", e.period_x]
        args += ["--window", e.window, "--min-observed", f.min_observed]
        args += [] if stats_file is None else ["--stats", stats_file]
        args += ["--seed", e.seed]
        plans.append(node("fusion", f.id, args, r"fusion ready"))

    for o in scenario.observers:
        args = ["observer", "--id", o.id, "--fov", *o.fov]
        if o.fov_velocity is not None:
            args += ["--fov-velocity", *o.fov_velocity]
            # The domain a moving field of view bounces in (the observer's --flow).
            args += [] if o.flow is None else ["--flow", o.flow]
        args += _optional(("--noise", o.noise), ("--miss", o.miss))
        args += _optional(("--every", o.every), ("--seed", o.seed))
        plans.append(node("observer", o.id, args, rf"observer {re.escape(o.id)} ready"))

    for g in scenario.gliders:
        args = ["glider", "--id", g.id, "--flow", g.flow, "--start", *g.start]
        args += _optional(("--noise", g.noise), ("--seed", g.seed))
        plans.append(node("glider", g.id, args, rf"glider {re.escape(g.id)} ready"))

    for p in scenario.processes:
        substitute = {"{router}": endpoint, "{python}": python}
        if security is not None:
            substitute["{certs}"] = str(security.certs)
        args_ = tuple(_substitute(a, substitute) for a in p.args)
        if p.swarm is not None:
            argv = swarm(p.swarm, *args_, *(client(p.role, process_id(p)) if p.zenoh else ()))
        else:
            assert p.exec is not None
            argv = (*(_substitute(a, substitute) for a in p.exec), *args_)
        plans.append(
            ProcessPlan(
                name=p.name,
                role=p.role,
                argv=tuple(argv),
                stage=STAGE_SERVICES,
                ready=p.ready,
                oneshot=p.oneshot,
                env=p.env,
            )
        )

    if scenario.world is not None:
        w = scenario.world
        args = ["world", "--id", w.id, "--flow", w.flow]
        args += [] if w.particles is None else ["--particles", w.particles]
        args += ["--layout", w.layout, "--seed", w.seed, "--dt", w.dt, "--rate", w.rate]
        args += ["--steps", w.steps, *_optional(("--model-seed", w.model_seed))]
        plans.append(node("world", w.id, args, r"world ready", STAGE_WORLD, r"world done"))
    return tuple(plans)


def process_id(p: ProcessSpec) -> str:
    """The id of a ``[[process]]``'s presence: the value of ``--id`` in its args, else its name."""
    args = list(p.args)
    for i, arg in enumerate(args):
        if arg == "--id" and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith("--id="):
            return arg.partition("=")[2]
    return p.name


def identities(scenario: Scenario) -> tuple[certs_mod.Identity, ...]:
    """Every identity a secure scenario needs a certificate for, in start order.

    The router, the launcher's monitor, each process of the plan (a ``[[process]]`` as
    ``<role>/<id>``), the ``wait_for`` processes started elsewhere and ``[security]
    extra``; ScenarioError if an id is not a valid identity.
    """
    Identity = certs_mod.Identity
    found = [Identity("router", scenario.router.id), certs_mod.MONITOR]
    if scenario.estimator is not None or scenario.fusion is not None:
        found.append(Identity("fusion", (scenario.fusion or FusionSpec()).id))
    found += [Identity("observer", o.id) for o in scenario.observers]
    found += [Identity("glider", g.id) for g in scenario.gliders]
    for i, p in enumerate(scenario.processes):
        if p.swarm is None or p.zenoh:
            try:
                found.append(Identity(p.role, process_id(p)))
            except keys.KeyExprError as exc:
                raise ScenarioError(f"process[{i}]", f"no identity: {exc}") from None
    if scenario.world is not None:
        found.append(Identity("world", scenario.world.id))
    found += [Identity(role, pid) for role, pid in scenario.wait_for]
    if scenario.security is not None:
        found += scenario.security.extra
    try:
        return certs_mod.unique_identities(found)
    except certs_mod.CertError as exc:
        raise ScenarioError("security", str(exc)) from None


def router_hosts(scenario: Scenario) -> tuple[str, ...]:
    """Host names or addresses of the router's endpoints and ``[security] hosts``: what its
    certificate must name for a client to accept it."""
    hosts: list[str] = []
    for endpoint in (scenario.router.endpoint, *scenario.router.listen):
        m = _TCP_LIKE.match(endpoint)
        if m is not None:
            hosts.append(m.group(2).strip("[]"))
    if scenario.security is not None:
        hosts += scenario.security.hosts
    return tuple(dict.fromkeys(h for h in hosts if h not in ("0.0.0.0", "::")))


def _process_zenoh_args(scenario: Scenario) -> tuple[str, ...]:
    """The zenoh_args without the monitor's certificate flags (each process has its own)."""
    args = scenario.zenoh_args
    if scenario.security is not None:
        monitor = scenario.security.tls(certs_mod.MONITOR).args()
        if args[len(args) - len(monitor) :] == monitor:
            return args[: len(args) - len(monitor)]
    return args


def _tls_args(security: SecuritySpec | None, role: str, process_id: str) -> tuple[str, ...]:
    if security is None:
        return ()
    return security.tls(certs_mod.Identity(role, process_id)).args()


def _arg(value: object) -> str:
    if isinstance(value, float):
        return repr(value)  # round-trips exactly
    return str(value)


def _optional(*pairs: tuple[str, object]) -> list[object]:
    out: list[object] = []
    for flag, value in pairs:
        if value is not None:
            out += [flag, value]
    return out


def _substitute(text: str, table: Mapping[str, str]) -> str:
    for placeholder, value in table.items():
        text = text.replace(placeholder, value)
    return text


# --------------------------------------------------------------------------------------
# Loading and validation.


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError (or OSError).

    Relative paths in it (``[security] certs``) are relative to the file's directory.
    """
    text = Path(path).read_text(encoding="utf-8")
    return parse(text, base=Path(path).resolve().parent)


def parse(text: str, *, base: str | Path | None = None) -> Scenario:
    """Parse and validate scenario TOML text; relative paths are taken from ``base``
    (default: the current directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("toml", f"not valid TOML ({exc})") from None
    return from_dict(data, base=base)


def from_dict(data: Mapping[str, Any], *, base: str | Path | None = None) -> Scenario:
    """Validate an already parsed scenario (the dict tomllib gives)."""
    top = _Table(data, "", TABLES)
    s = top.table("scenario", required=True)
    assert s is not None
    s.known(FIELDS["scenario"])
    name = s.string("name", required=True)
    endpoint = _endpoint(s.name("router"), s.get("router", required=True))

    r = top.table("router")
    if r is not None:
        r.known(FIELDS["router"])
        router = RouterSpec(
            endpoint=endpoint,
            id=r.ident("id", default="router"),
            listen=tuple(
                _endpoint(f"{r.name('listen')}[{i}]", e)
                for i, e in enumerate(r.strings("listen", default=(endpoint,)))
            ),
            connect=tuple(
                _endpoint(f"{r.name('connect')}[{i}]", e)
                for i, e in enumerate(r.strings("connect", default=()))
            ),
            args=r.strings("args", default=()),
        )
        if not router.listen:
            raise ScenarioError(r.name("listen"), "must list at least one endpoint")
    else:
        router = RouterSpec(endpoint=endpoint, listen=(endpoint,))

    world = None
    w = top.table("world")
    if w is not None:
        w.known(FIELDS["world"])
        layout = w.choice("layout", LAYOUTS, default="uniform")
        world = WorldSpec(
            id=w.ident("id", default="world"),
            flow=w.choice("flow", FLOW_NAMES, required=True),
            particles=w.integer("particles", minimum=1, required=layout != "paper"),
            layout=layout,
            dt=w.number("dt", positive=True, required=True),
            rate=w.number("rate", positive=True, required=True),
            steps=w.integer("steps", minimum=1, required=True),
            seed=w.integer("seed", minimum=0, default=0),
            model_seed=w.integer("model_seed", minimum=0, default=None),
        )
        if world.model_seed is not None and world.flow != "tank":
            raise ScenarioError(w.name("model_seed"), f"is for the tank flow, not {world.flow}")
        if world.particles is not None and world.particles > MAX_PARTICLES:
            raise ScenarioError(
                w.name("particles"), f"at most {MAX_PARTICLES} (one WorldTruth message)"
            )
        paper = _paper_count(world.flow)
        if layout == "paper" and world.particles not in (None, paper):
            raise ScenarioError(
                w.name("particles"),
                f"the paper layout of {world.flow} has {paper} particles, got "
                f"{world.particles} (leave it out or give {paper})",
            )

    estimator = None
    e = top.table("estimator")
    if e is not None:
        e.known(FIELDS["estimator"])
        defaults = EstimatorSpec()
        estimator = EstimatorSpec(
            n_sets=e.integer("n_sets", minimum=1, default=defaults.n_sets),
            kernel=e.choice("kernel", KERNELS, default=defaults.kernel),
            sigma=e.number("sigma", positive=True, default=defaults.sigma),
            eps=e.number("eps", positive=True, default=defaults.eps),
            scale_eps=e.boolean("scale_eps", default=defaults.scale_eps),
            centre=e.boolean("centre", default=defaults.centre),
            n_features=e.integer("n_features", minimum=1, default=defaults.n_features),
            period_x=_period_x(e, world),
            window=e.integer("window", minimum=0, default=defaults.window),
            seed=e.integer("seed", minimum=0, default=defaults.seed),
            solver=e.choice("solver", SOLVERS, default=defaults.solver),
        )
        if estimator.n_sets > estimator.n_features:
            raise ScenarioError(
                e.name("n_sets"),
                f"{estimator.n_sets} sets need at least as many features "
                f"(n_features = {estimator.n_features})",
            )
        if world is not None and estimator.n_sets > world.n_particles:
            raise ScenarioError(
                e.name("n_sets"),
                f"{estimator.n_sets} sets for {world.n_particles} particles (world.particles)",
            )

    fusion = None
    f = top.table("fusion")
    if f is not None:
        f.known(FIELDS["fusion"])
        fusion = FusionSpec(
            id=f.ident("id", default="fusion"),
            min_observed=f.integer("min_observed", minimum=1, default=10),
        )
    if estimator is not None or fusion is not None:
        n_sets = (estimator or EstimatorSpec()).n_sets
        min_observed = (fusion or FusionSpec()).min_observed
        if min_observed < n_sets:
            where = "fusion.min_observed" if fusion is not None else "estimator.n_sets"
            raise ScenarioError(
                where,
                f"fusion.min_observed ({min_observed}) must be at least estimator.n_sets "
                f"({n_sets}): the estimator needs as many particles as sets",
            )

    observers = tuple(_observer(t, world) for t in top.tables("observer"))
    gliders = tuple(_glider(t, world) for t in top.tables("glider"))
    processes = tuple(_process(t) for t in top.tables("process"))
    security = _security(top.table("security"), base)
    zenoh_args = s.strings("zenoh_args", default=())
    if security is not None:
        _secure_endpoint(s.name("router"), endpoint)
        for i, listen in enumerate(router.listen):
            _secure_endpoint(f"router.listen[{i}]", listen)
        for i, connect in enumerate(router.connect):
            _secure_endpoint(f"router.connect[{i}]", connect)
        # The launcher's monitor is a client of the scenario's zenoh_args: it connects as
        # the read-only monitor identity; each process's own certificate comes after.
        zenoh_args = (*zenoh_args, *security.tls(certs_mod.MONITOR).args())

    scenario = Scenario(
        name=name,
        router=router,
        duration=s.number("duration", positive=True, default=60.0),
        until=s.choice("until", UNTIL, default="done"),
        settle=s.number("settle", minimum=0.0, default=3.0),
        ready_timeout=s.number("ready_timeout", positive=True, default=30.0),
        stop_grace=s.number("stop_grace", positive=True, default=10.0),
        zenoh_args=zenoh_args,
        wait_for=_wait_for(s),
        world=world,
        estimator=estimator,
        fusion=fusion,
        observers=observers,
        gliders=gliders,
        processes=processes,
        security=security,
    )
    _check_unique(scenario)
    if security is not None:
        identities(scenario)  # every process has a valid, distinct identity
    return scenario


def _security(t: _Table | None, base: str | Path | None) -> SecuritySpec | None:
    if t is None:
        return None
    t.known(FIELDS["security"])
    directory = Path(t.string("certs", required=True))  # string() refuses ""
    if not directory.is_absolute():
        directory = Path(base if base is not None else Path.cwd()) / directory
    extra = []
    for i, text in enumerate(t.strings("extra", default=())):
        try:
            extra.append(certs_mod.parse_identity(text))
        except keys.KeyExprError as exc:
            raise ScenarioError(f"{t.name('extra')}[{i}]", str(exc)) from None
    hosts = t.strings("hosts", default=())
    for i, host in enumerate(hosts):
        try:
            certs_mod.check_host(host)
        except certs_mod.CertError as exc:
            raise ScenarioError(f"{t.name('hosts')}[{i}]", str(exc)) from None
    return SecuritySpec(certs=directory, extra=tuple(extra), hosts=tuple(hosts))


def _secure_endpoint(name: str, endpoint: str) -> None:
    if not endpoint.startswith("tls/"):
        raise ScenarioError(
            name, f"a [security] scenario uses TLS endpoints only (tls/HOST:PORT), got {endpoint!r}"
        )


def _wait_for(s: _Table) -> tuple[tuple[str, str], ...]:
    out = []
    for i, text in enumerate(s.strings("wait_for", default=())):
        name = f"{s.name('wait_for')}[{i}]"
        role, sep, process_id = text.partition("/")
        if not sep:
            raise ScenarioError(name, f"expected ROLE/ID (e.g. 'observer/o1'), got {text!r}")
        try:
            keys.validate_id(role, "role")
            keys.validate_id(process_id, "id")
        except keys.KeyExprError as exc:
            raise ScenarioError(name, str(exc)) from None
        out.append((role, process_id))
    return tuple(out)


def _period_x(e: _Table, world: WorldSpec | None) -> float | None:
    value = e.get("period_x")
    if value is None:
        return None
    if value == "flow":
        if world is None:
            raise ScenarioError(e.name("period_x"), '"flow" needs a [world] table')
        period = _flow(world.flow).period[0]
        if period is None:
            raise ScenarioError(
                e.name("period_x"), f'"flow": the {world.flow} flow does not wrap in x'
            )
        return float(period)
    return e.number("period_x", positive=True)


def _observer(t: _Table, world: WorldSpec | None) -> ObserverSpec:
    t.known(FIELDS["observer"])
    fov = t.numbers("fov", 4, required=True)
    assert fov is not None
    if not (fov[0] < fov[1] and fov[2] < fov[3]):
        raise ScenarioError(t.name("fov"), f"needs xmin < xmax and ymin < ymax, got {list(fov)}")
    flow = t.choice("flow", FLOW_NAMES, default=None if world is None else world.flow)
    if flow is not None:
        (xmin, xmax), (ymin, ymax) = _flow(flow).bounds
        if fov[1] <= xmin or fov[0] >= xmax or fov[3] <= ymin or fov[2] >= ymax:
            raise ScenarioError(
                t.name("fov"),
                f"{list(fov)} does not overlap the {flow} domain "
                f"[{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}]",
            )
    velocity = t.numbers("fov_velocity", 2)
    if velocity is not None and flow is None:
        raise ScenarioError(
            t.name("fov_velocity"),
            "a moving field of view needs a flow to bounce in: give flow, or a [world]",
        )
    miss = t.number("miss", minimum=0.0)
    if miss is not None and miss >= 1.0:
        raise ScenarioError(t.name("miss"), f"must be in [0, 1), got {miss}")
    return ObserverSpec(
        id=t.ident("id", required=True),
        fov=fov,  # type: ignore[arg-type]
        fov_velocity=velocity,  # type: ignore[arg-type]
        noise=t.number("noise", minimum=0.0),
        miss=miss,
        every=t.integer("every", minimum=1),
        seed=t.integer("seed", minimum=0),
        flow=flow if velocity is not None else None,
    )


def _glider(t: _Table, world: WorldSpec | None) -> GliderSpec:
    t.known(FIELDS["glider"])
    default_flow = None if world is None else world.flow
    flow = t.choice("flow", FLOW_NAMES, default=default_flow)
    if flow is None:
        raise ScenarioError(t.name("flow"), "missing (no [world] table to take it from)")
    start = t.numbers("start", 2, required=True)
    assert start is not None
    (xmin, xmax), (ymin, ymax) = _flow(flow).bounds
    if not (xmin <= start[0] <= xmax and ymin <= start[1] <= ymax):
        raise ScenarioError(
            t.name("start"),
            f"{list(start)} is outside the {flow} domain "
            f"[{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}]",
        )
    return GliderSpec(
        id=t.ident("id", required=True),
        flow=flow,
        start=start,  # type: ignore[arg-type]
        noise=t.number("noise", minimum=0.0),
        seed=t.integer("seed", minimum=0),
    )


def _process(t: _Table) -> ProcessSpec:
    t.known(FIELDS["process"])
    name = t.ident("name", required=True)
    command = t.string("swarm")
    program = t.strings("exec")
    if (command is None) == (program is None):
        raise ScenarioError(t.name("swarm"), "give exactly one of 'swarm' or 'exec'")
    if command is not None:
        from swarm.app.commands import COMMANDS  # the table only; imports no command

        if command not in COMMANDS or command == "up":
            known = ", ".join(c for c in COMMANDS if c != "up")
            raise ScenarioError(
                t.name("swarm"), f"unknown swarm command {command!r}; known: {known}"
            )
    if program is not None and not program:
        raise ScenarioError(t.name("exec"), "must name a program")
    if program is not None and "zenoh" in t.data:
        raise ScenarioError(t.name("zenoh"), "only for 'swarm' processes")
    ready = t.string("ready")
    if ready is not None:
        try:
            re.compile(ready)
        except re.error as exc:
            raise ScenarioError(t.name("ready"), f"not a regular expression ({exc})") from None
    return ProcessSpec(
        name=name,
        role=t.ident("role", default="process"),
        swarm=command,
        exec=program,
        args=t.strings("args", default=()),
        zenoh=t.boolean("zenoh", default=True),
        ready=ready,
        oneshot=t.boolean("oneshot", default=False),
        env=MappingProxyType(t.string_map("env")),
    )


def _check_unique(scenario: Scenario) -> None:
    for kind, items in (("observer", scenario.observers), ("glider", scenario.gliders)):
        seen: set[str] = set()
        for i, item in enumerate(items):
            if item.id in seen:
                raise ScenarioError(f"{kind}[{i}].id", f"{item.id!r} is used twice")
            seen.add(item.id)
    derived = plan(dataclasses.replace(scenario, processes=()), python="python")
    names = {p.name for p in derived}
    for i, p in enumerate(scenario.processes):
        if p.name in names:
            raise ScenarioError(f"process[{i}].name", f"{p.name!r} is already a process name")
        names.add(p.name)


def _paper_count(flow: str) -> int:
    from robots import flows

    nx, ny = flows.BICKLEY_GRID_SHAPE
    return {
        "double_gyre": flows.DOUBLE_GYRE_PARTICLES,
        "bickley_jet": nx * ny,
        "tank": flows.TANK_PARTICLES,
    }[flow]


def _flow(name: str):
    from robots import flows

    return {
        "double_gyre": flows.DoubleGyre,
        "bickley_jet": flows.BickleyJet,
        "tank": flows.SingleGyre,
    }[name]()


def _endpoint(name: str, value: object) -> str:
    if not isinstance(value, str):
        raise ScenarioError(name, f"expected an endpoint string, got {_type(value)}")
    if not _ENDPOINT.match(value):
        raise ScenarioError(name, f"expected an endpoint like 'tcp/127.0.0.1:7447', got {value!r}")
    m = _TCP_LIKE.match(value)
    if value.split("/", 1)[0] in ("tcp", "udp", "tls", "quic", "ws"):
        if m is None or not 0 < int(m.group(3)) < 65536:
            raise ScenarioError(name, f"expected PROTOCOL/HOST:PORT (port 1-65535), got {value!r}")
    return value


def _type(value: object) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "an array",
        dict: "a table",
    }.get(type(value), type(value).__name__)


class _Table:
    """One TOML table being read; every error names ``<where>.<key>``."""

    def __init__(self, data: object, where: str, allowed: Sequence[str] | None = None):
        if not isinstance(data, Mapping):
            raise ScenarioError(where or "scenario file", f"expected a table, got {_type(data)}")
        self.data, self.where = data, where
        if allowed is not None:
            self.known(allowed)

    def name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def known(self, allowed: Sequence[str]) -> None:
        for key in self.data:
            if key not in allowed:
                raise ScenarioError(
                    self.name(key), f"unknown field; expected one of: {', '.join(allowed)}"
                )

    def get(self, key: str, required: bool = False) -> Any:
        if key not in self.data:
            if required:
                raise ScenarioError(self.name(key), "missing")
            return None
        return self.data[key]

    def table(self, key: str, required: bool = False) -> _Table | None:
        value = self.get(key, required)
        if value is None:
            return None
        if isinstance(value, list):
            raise ScenarioError(self.name(key), f"expected one [{key}] table, got an array")
        return _Table(value, self.name(key))

    def tables(self, key: str) -> list[_Table]:
        value = self.get(key)
        if value is None:
            return []
        if not isinstance(value, list):
            raise ScenarioError(self.name(key), f"expected [[{key}]] tables, got {_type(value)}")
        return [_Table(item, f"{self.name(key)}[{i}]") for i, item in enumerate(value)]

    def string(self, key: str, default: str | None = None, required: bool = False) -> Any:
        value = self.get(key, required)
        if value is None:
            return default
        if not isinstance(value, str):
            raise ScenarioError(self.name(key), f"expected a string, got {_type(value)}")
        if not value:
            raise ScenarioError(self.name(key), "must not be empty")
        return value

    def ident(self, key: str, default: str | None = None, required: bool = False) -> Any:
        value = self.string(key, default, required)
        if value is not None:
            try:
                keys.validate_id(value, "id")
            except keys.KeyExprError as exc:
                raise ScenarioError(self.name(key), str(exc)) from None
        return value

    def choice(
        self, key: str, choices: Sequence[str], default: str | None = None, required: bool = False
    ) -> Any:
        value = self.string(key, default, required)
        if value is not None and value not in choices:
            raise ScenarioError(
                self.name(key), f"expected one of {', '.join(choices)}, got {value!r}"
            )
        return value

    def boolean(self, key: str, default: bool) -> bool:
        value = self.get(key)
        if value is None:
            return default
        if not isinstance(value, bool):
            raise ScenarioError(self.name(key), f"expected true or false, got {_type(value)}")
        return value

    def integer(
        self,
        key: str,
        minimum: int | None = None,
        default: int | None = None,
        required: bool = False,
    ) -> Any:
        value = self.get(key, required)
        if value is None:
            return default
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(self.name(key), f"expected an integer, got {_type(value)}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.name(key), f"must be at least {minimum}, got {value}")
        return value

    def number(
        self,
        key: str,
        *,
        positive: bool = False,
        minimum: float | None = None,
        default: float | None = None,
        required: bool = False,
    ) -> Any:
        value = self.get(key, required)
        if value is None:
            return default
        return _number(self.name(key), value, positive=positive, minimum=minimum)

    def numbers(self, key: str, size: int, required: bool = False) -> tuple[float, ...] | None:
        value = self.get(key, required)
        if value is None:
            return None
        if not isinstance(value, list):
            raise ScenarioError(self.name(key), f"expected {size} numbers, got {_type(value)}")
        if len(value) != size:
            raise ScenarioError(self.name(key), f"expected {size} numbers, got {len(value)}")
        return tuple(_number(f"{self.name(key)}[{i}]", x) for i, x in enumerate(value))

    def strings(self, key: str, default: Sequence[str] | None = None) -> Any:
        value = self.get(key)
        if value is None:
            return None if default is None else tuple(default)
        if not isinstance(value, list):
            raise ScenarioError(self.name(key), f"expected an array of strings, got {_type(value)}")
        for i, item in enumerate(value):
            if not isinstance(item, str):
                raise ScenarioError(
                    f"{self.name(key)}[{i}]", f"expected a string, got {_type(item)}"
                )
        return tuple(value)

    def string_map(self, key: str) -> dict[str, str]:
        value = self.get(key)
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise ScenarioError(self.name(key), f"expected a table of strings, got {_type(value)}")
        for k, v in value.items():
            if not isinstance(v, str):
                raise ScenarioError(f"{self.name(key)}.{k}", f"expected a string, got {_type(v)}")
        return dict(value)


def _number(name: str, value: object, *, positive: bool = False, minimum: float | None = None):
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(name, f"expected a number, got {_type(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(name, f"must be finite, got {value}")
    if positive and value <= 0:
        raise ScenarioError(name, f"must be positive, got {value:g}")
    if minimum is not None and value < minimum:
        raise ScenarioError(name, f"must be at least {minimum:g}, got {value:g}")
    return value
