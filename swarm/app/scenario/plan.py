"""What to run: one ProcessPlan per process of a scenario, one builder per role.

Each builder turns one part of the scenario into the command line of the process that
runs it (the CLI contract of ``swarm router``, ``fusion``, ``observer``, ``glider``,
``world``, or a ``[[process]]`` entry's own); ``plan`` puts them in start order: the
router, then every process that listens, then the world, so nobody misses its first steps.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from estimator.set_count import AUTO
from swarm.app import access, certs
from swarm.app.scenario.model import (
    EstimatorSpec,
    FusionSpec,
    GliderSpec,
    ObserverSpec,
    ProcessSpec,
    ReplaySpec,
    RouterSpec,
    Scenario,
    WorldSpec,
)
from swarm.app.scenario.tables import TCP_LIKE, ScenarioError
from swarm.wire import keys

STAGE_ROUTER, STAGE_SERVICES, STAGE_WORLD = 0, 1, 2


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


@dataclass(frozen=True)
class _Context:
    """What every builder needs: how to run ``swarm``, and how a client connects."""

    scenario: Scenario
    python: str

    def swarm(self, *args: object) -> tuple[str, ...]:
        return (self.python, "-m", "swarm.cli", *map(_arg, args))

    def client(self, role: str, process_id: str) -> tuple[str, ...]:
        """``-e <router>``, the zenoh_args, then (secure) the process's own certificate."""
        s = self.scenario
        return ("-e", s.router.endpoint, *s.process_zenoh_args, *tls_args(s, role, process_id))

    def node(
        self,
        role: str,
        process_id: str,
        args: Sequence[object],
        ready: str,
        stage: int = STAGE_SERVICES,
        done: str | None = None,
    ) -> ProcessPlan:
        """A swarm process that is a client of the router, with its presence token; it is
        ready when a line of its output matches ``ready``."""
        return ProcessPlan(
            name=process_name(role, process_id),
            role=role,
            argv=(*self.swarm(*args), *self.client(role, process_id)),
            stage=stage,
            ready=ready,
            done=done,
            presence=(role, process_id),
        )


def plan(
    scenario: Scenario, *, python: str = sys.executable, stats_file: str | Path | None = None
) -> tuple[ProcessPlan, ...]:
    """Every process of ``scenario``, in start order (router, services, world).

    ``stats_file`` is given to the fusion as ``--stats``.
    """
    c = _Context(scenario, python)
    plans = [_router(c, scenario.router)]
    if scenario.runs_fusion:
        estimator = scenario.estimator or EstimatorSpec()
        plans.append(_fusion(c, estimator, scenario.fusion or FusionSpec(), stats_file))
    plans += [_observer(c, o) for o in scenario.observers]
    plans += [_glider(c, g) for g in scenario.gliders]
    plans += [_process(c, p) for p in scenario.processes]
    if scenario.world is not None:
        plans.append(_world(c, scenario.world))
    if scenario.replay is not None:
        plans.append(_replay(c, scenario.replay))
    return tuple(plans)


def _router(c: _Context, r: RouterSpec) -> ProcessPlan:
    s = c.scenario
    args: list[object] = ["router", "--id", r.id]
    for listen in r.listen or (r.endpoint,):
        args += ["-l", listen]
    for connect in r.connect:
        args += ["-e", connect]
    args += s.process_zenoh_args
    if s.security is not None:
        args += tls_args(s, "router", r.id)
        acl = access.access_control(identities(s))
        args += ["--cfg", "access_control:" + json.dumps(acl, separators=(",", ":"))]
    return ProcessPlan(
        name=process_name("router", r.id),
        role="router",
        argv=c.swarm(*args, *r.args),
        stage=STAGE_ROUTER,
        ready=rf"router {re.escape(r.id)} ready",
        presence=("router", r.id),
    )


def _fusion(
    c: _Context, e: EstimatorSpec, f: FusionSpec, stats_file: str | Path | None
) -> ProcessPlan:
    args: list[object] = ["fusion", "--id", f.id, "--n-sets", e.n_sets]
    args += ["--max-sets", e.max_sets] if e.n_sets == AUTO else []
    args += ["--kernel", e.kernel, "--sigma", e.sigma, "--eps", e.eps]
    args += [] if e.scale_eps else ["--no-scale-eps"]
    args += ["--centre"] if e.centre else []
    args += ["--solver", e.solver, "--n-features", e.n_features]
    args += _optional(("--period-x", e.period_x))
    args += ["--window", e.window, "--min-observed", f.min_observed]
    args += _optional(("--out", stats_file))
    args += ["--seed", e.seed]
    return c.node("fusion", f.id, args, r"fusion ready")


def _observer(c: _Context, o: ObserverSpec) -> ProcessPlan:
    args: list[object] = ["observer", "--id", o.id, "--fov", *o.fov]
    if o.fov_velocity is not None:
        # A moving field of view bounces within the domain of its flow (--flow).
        args += ["--fov-velocity", *o.fov_velocity]
    args += _optional(("--flow", o.flow))
    if o.adaptive:
        args += ["--adaptive"]
        args += _optional(("--max-speed", o.max_speed), ("--max-turn-rate", o.max_turn_rate))
        args += _optional(("--endurance", o.endurance))
    args += _optional(("--noise", o.noise), ("--miss", o.miss))
    args += _optional(("--every", o.every), ("--seed", o.seed))
    return c.node("observer", o.id, args, rf"observer {re.escape(o.id)} ready")


def _glider(c: _Context, g: GliderSpec) -> ProcessPlan:
    args: list[object] = ["glider", "--id", g.id, "--flow", g.flow, "--start", *g.start]
    args += _optional(("--noise", g.noise), ("--seed", g.seed))
    return c.node("glider", g.id, args, rf"glider {re.escape(g.id)} ready")


def _world(c: _Context, w: WorldSpec) -> ProcessPlan:
    args: list[object] = ["world", "--id", w.id, "--flow", w.flow]
    args += _optional(("--particles", w.particles))
    args += ["--layout", w.layout, "--seed", w.seed, "--dt", w.dt, "--rate", w.rate]
    args += ["--steps", w.steps, *_optional(("--model-seed", w.model_seed))]
    return c.node("world", w.id, args, r"world ready", STAGE_WORLD, done=r"world done")


def _replay(c: _Context, r: ReplaySpec) -> ProcessPlan:
    """The replay starts last, as the world would, once the fusion (and ``wait_for``) hear
    it; it finishes when the recording does."""
    s = c.scenario
    args: list[object] = ["replay", "--data", r.data, "--id", r.id, "--speed", r.speed]
    args += _optional(("--fps", r.fps), ("--dt", r.given_dt), ("--noise", r.noise))
    args += _optional(("--miss", r.miss), ("--seed", r.seed))
    waits = list(r.wait_for)
    if s.runs_fusion:
        waits.insert(0, ("fusion", (s.fusion or FusionSpec()).id))
    for role, pid in waits:
        args += ["--wait-for", f"{role}/{pid}"]
    plan = c.node("observer", r.id, args, rf"observer {re.escape(r.id)} ready", STAGE_WORLD,
                  done=r"replay done")  # fmt: skip
    return dataclasses.replace(plan, oneshot=True)


def _process(c: _Context, p: ProcessSpec) -> ProcessPlan:
    """A ``[[process]]``: a swarm command (a client of the router unless ``zenoh = false``)
    or any program; ``{router}``, ``{python}`` and (secure) ``{certs}`` are substituted."""
    s = c.scenario
    substitute = {"{router}": s.router.endpoint, "{python}": c.python}
    if s.security is not None:
        substitute["{certs}"] = str(s.security.certs)
    args = tuple(_substitute(a, substitute) for a in p.args)
    if p.swarm is not None:
        argv = c.swarm(p.swarm, *args, *(c.client(p.role, process_id(p)) if p.zenoh else ()))
    else:
        assert p.exec is not None
        argv = (*(_substitute(a, substitute) for a in p.exec), *args)
    return ProcessPlan(
        name=p.name,
        role=p.role,
        argv=tuple(argv),
        stage=STAGE_SERVICES,
        ready=p.ready,
        oneshot=p.oneshot,
        env=p.env,
    )


# --------------------------------------------------------------------------------------
# Identities and certificates of a secure scenario.


def process_id(p: ProcessSpec) -> str:
    """The id of a ``[[process]]``'s presence: the value of ``--id`` in its args, else its name."""
    args = list(p.args)
    for i, arg in enumerate(args):
        if arg == "--id" and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith("--id="):
            return arg.partition("=")[2]
    return p.name


def identities(scenario: Scenario) -> tuple[certs.Identity, ...]:
    """Every identity a secure scenario needs a certificate for, in start order.

    The router, the launcher's monitor, each process of the plan (a ``[[process]]`` as
    ``<role>/<id>``), the ``wait_for`` processes started elsewhere and ``[security]
    extra``; ScenarioError if an id is not a valid identity.
    """
    Identity = certs.Identity
    found = [Identity("router", scenario.router.id), certs.MONITOR]
    if scenario.runs_fusion:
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
    if scenario.replay is not None:
        found.append(Identity("observer", scenario.replay.id))
    found += [Identity(role, pid) for role, pid in scenario.wait_for]
    if scenario.security is not None:
        found += scenario.security.extra
    try:
        return certs.unique_identities(found)
    except certs.CertError as exc:
        raise ScenarioError("security", str(exc)) from None


def router_hosts(scenario: Scenario) -> tuple[str, ...]:
    """Host names or addresses of the router's endpoints and ``[security] hosts``: what its
    certificate must name for a client to accept it."""
    hosts: list[str] = []
    for endpoint in (scenario.router.endpoint, *scenario.router.listen):
        m = TCP_LIKE.match(endpoint)
        if m is not None:
            hosts.append(m.group(2).strip("[]"))
    if scenario.security is not None:
        hosts += scenario.security.hosts
    return tuple(dict.fromkeys(h for h in hosts if h not in ("0.0.0.0", "::")))


def tls_args(scenario: Scenario, role: str, process_id: str) -> tuple[str, ...]:
    """A process's own certificate flags in a secure scenario (none otherwise)."""
    if scenario.security is None:
        return ()
    return scenario.security.tls(certs.Identity(role, process_id)).args()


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
