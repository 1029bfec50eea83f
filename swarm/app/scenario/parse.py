"""Reading a scenario file: one parser per table, then the checks that span tables.

Every table is optional except ``[scenario]``, and unknown keys are errors. The names a
table may take come from the registries: flows (robots.flows), kernels and solvers
(estimator), the swarm commands and their roles (swarm.app.commands, swarm.wire.roles).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from estimator.kernels import KERNELS
from estimator.set_count import AUTO
from estimator.solvers import SOLVERS
from robots import flows
from robots.world import LAYOUTS
from swarm.app import certs
from swarm.app.scenario import plan as plan_mod
from swarm.app.scenario.model import (
    EstimatorSpec,
    FusionSpec,
    GliderSpec,
    ObserverSpec,
    ProcessSpec,
    ReplaySpec,
    RouterSpec,
    Scenario,
    SecuritySpec,
    WorldSpec,
)
from swarm.app.scenario.tables import ScenarioError, Table, endpoint, secure_endpoint
from swarm.wire import keys, roles, schemas

UNTIL = ("done", "duration")

# The fields each table may hold; anything else is an error (a typo must not be ignored).
FIELDS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "scenario": (
            "name", "router", "duration", "until", "settle", "ready_timeout", "stop_grace",
            "zenoh_args", "wait_for",
        ),
        "router": ("id", "listen", "connect", "args"),
        "world": ("id", "flow", "particles", "layout", "dt", "rate", "steps", "seed", "model_seed"),
        "estimator": (
            "n_sets", "max_sets", "kernel", "sigma", "eps", "scale_eps", "centre", "n_features",
            "period_x", "window", "seed", "solver",
        ),
        "fusion": ("id", "min_observed"),
        "observer": (
            "id", "fov", "fov_velocity", "noise", "miss", "every", "seed", "flow", "adaptive",
            "max_speed", "max_turn_rate", "endurance",
        ),
        "glider": ("id", "start", "noise", "seed", "flow"),
        "process": ("name", "role", "swarm", "exec", "args", "zenoh", "ready", "oneshot", "env"),
        "security": ("certs", "extra", "hosts"),
        "replay": ("data", "id", "speed", "fps", "dt", "noise", "miss", "seed", "wait_for"),
    }
)  # fmt: skip
TABLES = tuple(FIELDS)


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
    top = Table(data, "", TABLES)
    s = top.table("scenario", required=True)
    assert s is not None
    s.known(FIELDS["scenario"])
    router_endpoint = endpoint(s.name("router"), s.get("router", required=True))
    router = _router(top.table("router"), router_endpoint)
    world = _world(top.table("world"))
    replay = _replay(top.table("replay"), base)
    if world is not None and replay is not None:
        raise ScenarioError("replay", "a scenario has a [world] or a [replay], not both")
    estimator = _estimator(top.table("estimator"), world)
    fusion = _fusion(top.table("fusion"))
    _check_fusion(estimator, fusion)
    security = _security(top.table("security"), base)
    zenoh_args = s.strings("zenoh_args", default=())
    if security is not None:
        _check_secure(s, router)
        # The launcher's monitor is a client of the scenario's zenoh_args: it connects as
        # the read-only monitor identity; each process's own certificate comes after.
        zenoh_args = (*zenoh_args, *security.tls(certs.MONITOR).args())
    scenario = Scenario(
        name=s.string("name", required=True),
        router=router,
        duration=s.number("duration", positive=True, default=60.0),
        until=s.choice("until", UNTIL, default="done"),
        settle=s.number("settle", minimum=0.0, default=3.0),
        ready_timeout=s.number("ready_timeout", positive=True, default=30.0),
        stop_grace=s.number("stop_grace", positive=True, default=10.0),
        zenoh_args=zenoh_args,
        wait_for=_wait_for(s),
        world=world,
        replay=replay,
        estimator=estimator,
        fusion=fusion,
        observers=tuple(_observer(t, world) for t in top.tables("observer")),
        gliders=tuple(_glider(t, world) for t in top.tables("glider")),
        processes=tuple(_process(t) for t in top.tables("process")),
        security=security,
    )
    _check_unique(scenario)
    if security is not None:
        plan_mod.identities(scenario)  # every process has a valid, distinct identity
    return scenario


# --------------------------------------------------------------------------------------
# One parser per table.


def _router(r: Table | None, router_endpoint: str) -> RouterSpec:
    if r is None:
        return RouterSpec(endpoint=router_endpoint, listen=(router_endpoint,))
    r.known(FIELDS["router"])
    router = RouterSpec(
        endpoint=router_endpoint,
        id=r.ident("id", default="router"),
        listen=tuple(
            endpoint(f"{r.name('listen')}[{i}]", e)
            for i, e in enumerate(r.strings("listen", default=(router_endpoint,)))
        ),
        connect=tuple(
            endpoint(f"{r.name('connect')}[{i}]", e)
            for i, e in enumerate(r.strings("connect", default=()))
        ),
        args=r.strings("args", default=()),
    )
    if not router.listen:
        raise ScenarioError(r.name("listen"), "must list at least one endpoint")
    return router


def _world(w: Table | None) -> WorldSpec | None:
    if w is None:
        return None
    w.known(FIELDS["world"])
    layout = w.choice("layout", LAYOUTS, default="uniform")
    world = WorldSpec(
        id=w.ident("id", default="world"),
        flow=w.choice("flow", flows.FLOW_NAMES, required=True),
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
    if world.particles is not None and world.particles > schemas.MAX_PARTICLES:
        raise ScenarioError(
            w.name("particles"), f"at most {schemas.MAX_PARTICLES} (one WorldTruth message)"
        )
    paper = flows.FLOWS[world.flow].paper_particles
    if layout == "paper" and world.particles not in (None, paper):
        raise ScenarioError(
            w.name("particles"),
            f"the paper layout of {world.flow} has {paper} particles, got "
            f"{world.particles} (leave it out or give {paper})",
        )
    return world


def _replay(r: Table | None, base: str | Path | None) -> ReplaySpec | None:
    """A recording instead of a world; the file is read now, so a bad one is refused now."""
    from swarm.wire.tracks import load_tracks

    if r is None:
        return None
    r.known(FIELDS["replay"])
    data = Path(r.string("data", required=True))
    if not data.is_absolute():
        data = Path(base if base is not None else Path.cwd()) / data
    fps = r.number("fps", positive=True)
    dt = r.number("dt", positive=True)
    try:
        tracks = load_tracks(data, fps=fps, dt=dt)
    except (ValueError, OSError) as exc:  # TrackFormatError is a ValueError
        raise ScenarioError(r.name("data"), str(exc)) from None
    miss = r.number("miss", minimum=0.0)
    if miss is not None and miss >= 1.0:
        raise ScenarioError(r.name("miss"), f"must be in [0, 1), got {miss}")
    return ReplaySpec(
        data=data.resolve(),
        last_t=tracks.duration,
        dt=tracks.dt,
        id=r.ident("id", default="replay"),
        speed=r.number("speed", positive=True, default=1.0),
        fps=fps,
        given_dt=dt,
        noise=r.number("noise", minimum=0.0),
        miss=miss,
        seed=r.integer("seed", minimum=0),
        wait_for=_wait_for(r),
    )


def _estimator(e: Table | None, world: WorldSpec | None) -> EstimatorSpec | None:
    if e is None:
        return None
    e.known(FIELDS["estimator"])
    defaults = EstimatorSpec()
    n_sets = _n_sets(e, defaults)
    estimator = EstimatorSpec(
        n_sets=n_sets,
        max_sets=_max_sets(e, n_sets, defaults),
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
    count = estimator.largest_count
    count_key = e.name("max_sets" if estimator.n_sets == AUTO else "n_sets")
    if estimator.n_sets == AUTO and count >= estimator.n_features:
        raise ScenarioError(  # the gap after max_sets must be solved: one more eigenvalue
            count_key,
            f'n_sets = "auto" up to {count} sets needs more features than that '
            f"(n_features = {estimator.n_features})",
        )
    if count > estimator.n_features:
        raise ScenarioError(
            count_key,
            f"{count} sets need at least as many features (n_features = {estimator.n_features})",
        )
    if world is not None and count > world.n_particles:
        raise ScenarioError(
            count_key, f"{count} sets for {world.n_particles} particles (world.particles)"
        )
    return estimator


def _n_sets(e: Table, defaults: EstimatorSpec) -> int | str:
    """A positive integer, or "auto" (the count chosen from the spectrum)."""
    if e.get("n_sets") == AUTO:
        return AUTO
    if isinstance(e.get("n_sets"), str):
        raise ScenarioError(
            e.name("n_sets"), f'expected a positive integer or "auto", got {e.get("n_sets")!r}'
        )
    count: int = e.integer("n_sets", minimum=1, default=defaults.n_sets)
    return count


def _max_sets(e: Table, n_sets: int | str, defaults: EstimatorSpec) -> int:
    if n_sets != AUTO and e.get("max_sets") is not None:
        raise ScenarioError(
            e.name("max_sets"), 'applies to n_sets = "auto" only; remove it or set n_sets = "auto"'
        )
    count: int = e.integer("max_sets", minimum=2, default=defaults.max_sets)
    return count


def _period_x(e: Table, world: WorldSpec | None) -> float | None:
    value = e.get("period_x")
    if value is None:
        return None
    if value == "flow":
        if world is None:
            raise ScenarioError(e.name("period_x"), '"flow" needs a [world] table')
        period = flows.make_flow(world.flow).period[0]
        if period is None:
            raise ScenarioError(
                e.name("period_x"), f'"flow": the {world.flow} flow does not wrap in x'
            )
        return float(period)
    return e.number("period_x", positive=True)


def _fusion(f: Table | None) -> FusionSpec | None:
    if f is None:
        return None
    f.known(FIELDS["fusion"])
    return FusionSpec(
        id=f.ident("id", default="fusion"),
        min_observed=f.integer("min_observed", minimum=1, default=10),
    )


def _observer(t: Table, world: WorldSpec | None) -> ObserverSpec:
    t.known(FIELDS["observer"])
    fov = t.numbers("fov", 4, required=True)
    assert fov is not None
    if not (fov[0] < fov[1] and fov[2] < fov[3]):
        raise ScenarioError(t.name("fov"), f"needs xmin < xmax and ymin < ymax, got {list(fov)}")
    flow = t.choice("flow", flows.FLOW_NAMES, default=None if world is None else world.flow)
    if flow is not None:
        (xmin, xmax), (ymin, ymax) = flows.make_flow(flow).bounds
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
    adaptive = t.boolean("adaptive", False)
    if adaptive and flow is None:
        raise ScenarioError(
            t.name("adaptive"),
            "an adaptive observer needs a flow to fly in: give flow, or a [world]",
        )
    limits = {
        key: t.number(key, positive=True) for key in ("max_speed", "max_turn_rate", "endurance")
    }
    for key, value in limits.items():
        if value is not None and not adaptive:
            raise ScenarioError(t.name(key), "only an adaptive observer (adaptive = true) flies")
    return ObserverSpec(
        id=t.ident("id", required=True),
        fov=fov,  # type: ignore[arg-type]
        fov_velocity=velocity,  # type: ignore[arg-type]
        noise=t.number("noise", minimum=0.0),
        miss=miss,
        every=t.integer("every", minimum=1),
        seed=t.integer("seed", minimum=0),
        flow=flow if velocity is not None or adaptive else None,
        adaptive=adaptive,
        **limits,
    )


def _glider(t: Table, world: WorldSpec | None) -> GliderSpec:
    t.known(FIELDS["glider"])
    flow = t.choice("flow", flows.FLOW_NAMES, default=None if world is None else world.flow)
    if flow is None:
        raise ScenarioError(t.name("flow"), "missing (no [world] table to take it from)")
    start = t.numbers("start", 2, required=True)
    assert start is not None
    (xmin, xmax), (ymin, ymax) = flows.make_flow(flow).bounds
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


def _process(t: Table) -> ProcessSpec:
    """A ``[[process]]``. Its role defaults to the role whose command it runs (a new robot
    kind's ``swarm = "<command>"`` is that role's process), else "process"."""
    from swarm.app.commands import COMMANDS  # the table only; imports no command

    t.known(FIELDS["process"])
    name = t.ident("name", required=True)
    command = t.string("swarm")
    program = t.strings("exec")
    if (command is None) == (program is None):
        raise ScenarioError(t.name("swarm"), "give exactly one of 'swarm' or 'exec'")
    if command is not None and (command not in COMMANDS or command == "up"):
        known = ", ".join(c for c in COMMANDS if c != "up")
        raise ScenarioError(t.name("swarm"), f"unknown swarm command {command!r}; known: {known}")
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
    own = next((r.name for r in roles.command_roles() if r.command == command), "process")
    return ProcessSpec(
        name=name,
        role=t.ident("role", default=own),
        swarm=command,
        exec=program,
        args=t.strings("args", default=()),
        zenoh=t.boolean("zenoh", default=True),
        ready=ready,
        oneshot=t.boolean("oneshot", default=False),
        env=MappingProxyType(t.string_map("env")),
    )


def _security(t: Table | None, base: str | Path | None) -> SecuritySpec | None:
    if t is None:
        return None
    t.known(FIELDS["security"])
    directory = Path(t.string("certs", required=True))  # string() refuses ""
    if not directory.is_absolute():
        directory = Path(base if base is not None else Path.cwd()) / directory
    extra = []
    for i, text in enumerate(t.strings("extra", default=())):
        try:
            extra.append(certs.parse_identity(text))
        except keys.KeyExprError as exc:
            raise ScenarioError(f"{t.name('extra')}[{i}]", str(exc)) from None
    hosts = t.strings("hosts", default=())
    for i, host in enumerate(hosts):
        try:
            certs.check_host(host)
        except certs.CertError as exc:
            raise ScenarioError(f"{t.name('hosts')}[{i}]", str(exc)) from None
    return SecuritySpec(certs=directory, extra=tuple(extra), hosts=tuple(hosts))


def _wait_for(s: Table) -> tuple[tuple[str, str], ...]:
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


# --------------------------------------------------------------------------------------
# Checks that span tables.


def _check_fusion(estimator: EstimatorSpec | None, fusion: FusionSpec | None) -> None:
    if estimator is None and fusion is None:
        return
    spec = estimator or EstimatorSpec()
    n_sets, count_key = spec.largest_count, "max_sets" if spec.n_sets == AUTO else "n_sets"
    min_observed = (fusion or FusionSpec()).min_observed
    if min_observed < n_sets:
        where = "fusion.min_observed" if fusion is not None else f"estimator.{count_key}"
        raise ScenarioError(
            where,
            f"fusion.min_observed ({min_observed}) must be at least estimator.{count_key} "
            f"({n_sets}): the estimator needs as many particles as sets",
        )


def _check_secure(s: Table, router: RouterSpec) -> None:
    secure_endpoint(s.name("router"), router.endpoint)
    for i, listen in enumerate(router.listen):
        secure_endpoint(f"router.listen[{i}]", listen)
    for i, connect in enumerate(router.connect):
        secure_endpoint(f"router.connect[{i}]", connect)


def _check_unique(scenario: Scenario) -> None:
    for kind, items in (("observer", scenario.observers), ("glider", scenario.gliders)):
        seen: set[str] = set()
        for i, item in enumerate(items):
            if item.id in seen:
                raise ScenarioError(f"{kind}[{i}].id", f"{item.id!r} is used twice")
            seen.add(item.id)
    derived = plan_mod.plan(dataclasses.replace(scenario, processes=()), python="python")
    names = {p.name for p in derived}
    for i, p in enumerate(scenario.processes):
        if p.name in names:
            raise ScenarioError(f"process[{i}].name", f"{p.name!r} is already a process name")
        names.add(p.name)
