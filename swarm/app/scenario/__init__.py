"""Scenario files: the swarm's process graph as data (``deploy/*.toml``).

A scenario says which processes run and with what settings; ``swarm up`` reads one and
derives every command line from it. Nothing about the graph is written in Python: adding
an observer is adding an ``[[observer]]`` table, and a new robot kind runs as a
``[[process]]`` naming its command. docs/scenarios.md lists every table and field.

``load``/``parse``/``from_dict`` read and validate one (ScenarioError names the field:
``observer[2].fov: expected 4 numbers, got 3``); ``plan`` gives its ProcessPlans in start
order; ``identities`` and ``router_hosts`` what a secure one needs certificates for.
"""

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
from swarm.app.scenario.parse import FIELDS, TABLES, from_dict, load, parse
from swarm.app.scenario.plan import (
    STAGE_ROUTER,
    STAGE_SERVICES,
    STAGE_WORLD,
    ProcessPlan,
    identities,
    plan,
    process_id,
    process_name,
    router_hosts,
)
from swarm.app.scenario.tables import ScenarioError

__all__ = [
    "FIELDS",
    "STAGE_ROUTER",
    "STAGE_SERVICES",
    "STAGE_WORLD",
    "TABLES",
    "EstimatorSpec",
    "FusionSpec",
    "GliderSpec",
    "ObserverSpec",
    "ProcessPlan",
    "ProcessSpec",
    "ReplaySpec",
    "RouterSpec",
    "Scenario",
    "ScenarioError",
    "SecuritySpec",
    "WorldSpec",
    "from_dict",
    "identities",
    "load",
    "parse",
    "plan",
    "process_id",
    "process_name",
    "router_hosts",
]
