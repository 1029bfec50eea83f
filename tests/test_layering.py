"""The layers of the house, read from the code with ``ast``: no upward import, no cycle,
no I/O in the estimator's core. CONTRIBUTING.md draws them.

Every import counts, those inside functions too: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("swarm", "robots", "estimator", "planner")

BASE = "swarm.wire"
APP = "swarm.app"
ENTRY = ("swarm", "swarm.cli")
DOMAIN = ("robots", "estimator", "planner")
# Physics of the world, pure numpy: the planner and the estimator's evaluations model the
# world with them, so every domain package may import them.
MODELS = ("robots.flows", "robots.boat")
# The science core: numbers in, numbers out; it reads no file, opens no socket.
ESTIMATOR_CORE = (
    "estimator",
    "estimator.online",
    "estimator.solvers",
    "estimator.kernels",
    "estimator.clustering",
    "estimator.lloyd_passes",
    "estimator.kernel_passes",
    "estimator.compiled",
    "estimator.confidence",
    "estimator.set_count",
    "estimator.accumulator",
    "estimator.checks",
    "estimator.blas",
)
IO_MODULES = frozenset(
    {
        "zenoh", "socket", "socketserver", "ssl", "select", "selectors", "asyncio", "http",
        "urllib", "requests", "subprocess", "os", "io", "pathlib", "shutil", "tempfile",
        "pickle", "json", "msgpack", "sqlite3", "csv", "tomllib", "logging.handlers",
    }
)  # fmt: skip
# The logic beside each process, which its tests run without a network.
ZENOH_FREE = (
    *ESTIMATOR_CORE,
    *MODELS,
    "estimator.assembly",
    "estimator.fuser",
    "estimator.checkpoint",
    "estimator.crowd.binning",
    "estimator.crowd.fit",
    "estimator.crowd.regions",
    "estimator.crowd.monitor",
    "estimator.crowd.validation",
    "estimator.crowd.protocol",
    "estimator.crowd.report",
    "robots.coverage",
    "robots.mission_runner",
    "robots.mavlink_vehicle",
    "planner.strategy",
    "planner.baselines",
    "planner.supervisor",
    "planner.tracks",
    "planner.mission_files",
    "swarm.wire.keys",
    "swarm.wire.fields",
    "swarm.wire.schemas",
    "swarm.wire.mavlink",
    "swarm.wire.signing",
    "swarm.wire.admission",
    "swarm.wire.roles",
    "swarm.wire.recording",
    "swarm.wire.tracks.model",
    "swarm.wire.tracks.timing",
    "swarm.wire.tracks.formats",
    "swarm.wire.tracks.auxiliary",
    "swarm.wire.tracks.read",
    "swarm.wire.tracks.write",
    "swarm.wire.tracks.perturb",
)


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module (ours, resolved) or top-level name (third party)
    line: int


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def our_modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[module_name(path)] = path
    return out


def _resolve(name: str) -> str:
    """The longest prefix of ``name`` that is one of our modules (a name imported from a
    package may be a module or an attribute), else the top-level name."""
    modules = our_modules()
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return name if parts[0] in PACKAGES else parts[0]


def imports_of(module: str) -> Iterator[Import]:
    path = our_modules()[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(module, _resolve(alias.name), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:
                full = f"{base}.{alias.name}" if base else alias.name
                yield Import(module, _resolve(full), node.lineno)


def ours(target: str) -> bool:
    return target.split(".")[0] in PACKAGES


def within(module: str, *prefixes: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def layer(module: str) -> str:
    if within(module, BASE):
        return "base"
    if within(module, APP):
        return "app"
    if module in ENTRY:
        return "entry"
    return "domain"


def violation(imp: Import) -> str | None:
    """Why ``imp`` breaks the layering, or None."""
    source, target = imp.source, imp.target
    if not ours(target) or target == source:
        return None
    src, dst = layer(source), layer(target)
    if dst == "entry" and src != "entry":
        return "only the entry point imports the command table's entry"
    if src == "base" and dst != "base":
        return "the base layer imports nothing of ours above it"
    if src == "domain":
        if dst == "app":
            return "robots, estimator and planner never import the application layer"
        if dst == "domain":
            own = source.split(".")[0] == target.split(".")[0]
            if not own and target not in MODELS:
                return "a domain package imports another only for its models (flows, boat)"
    if within(source, *MODELS) and ours(target) and target not in MODELS:
        return "the models import nothing but each other"
    if source in ESTIMATOR_CORE and ours(target) and target not in ESTIMATOR_CORE:
        return "the estimator core imports nothing of ours outside it"
    return None


def all_imports() -> list[Import]:
    return [imp for module in our_modules() for imp in imports_of(module)]


def test_every_module_is_found():
    modules = our_modules()
    assert {"swarm.wire.schemas", "swarm.app.launcher", "estimator.online"} <= set(modules)


def test_no_upward_or_sideways_import():
    problems = [
        f"{imp.source}:{imp.line} imports {imp.target}: {why}"
        for imp in all_imports()
        if (why := violation(imp))
    ]
    assert not problems, "\n".join(problems)


def test_no_import_cycle():
    graph: dict[str, set[str]] = {m: set() for m in our_modules()}
    for imp in all_imports():
        if ours(imp.target) and imp.target != imp.source:
            graph[imp.source].add(imp.target)
    # A package's __init__ importing its own modules is no cycle of design.
    for module in graph:
        graph[module] = {t for t in graph[module] if not module.startswith(t + ".")}
    cycles = [scc for scc in strongly_connected(graph) if len(scc) > 1]
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(sorted(c)) for c in cycles)


def test_the_estimator_core_does_no_io():
    problems = []
    for module in ESTIMATOR_CORE:
        if module not in our_modules():
            continue
        for imp in imports_of(module):
            if imp.target in IO_MODULES or imp.target.split(".")[0] in IO_MODULES:
                problems.append(f"{module}:{imp.line} imports {imp.target}")
        tree = ast.parse(our_modules()[module].read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "open":
                problems.append(f"{module}:{node.lineno} calls open()")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("module", ZENOH_FREE)
def test_the_logic_beside_each_process_needs_no_zenoh(module):
    if module not in our_modules():
        pytest.fail(f"{module} is listed as zenoh-free but does not exist")
    seen, stack = set(), [module]
    while stack:
        current = stack.pop()
        for imp in imports_of(current):
            assert imp.target != "zenoh", f"{module} reaches zenoh through {current}:{imp.line}"
            if ours(imp.target) and imp.target not in seen:
                seen.add(imp.target)
                stack.append(imp.target)


def test_the_rules_catch_what_they_should():
    """The checks themselves: each rule refuses its example."""
    cases = {
        Import("swarm.wire.keys", "swarm.app.scenario", 1): "base layer",
        Import("robots.observer", "swarm.app.launcher", 1): "application layer",
        Import("planner.node", "robots.boat_node", 1): "models",
        Import("robots.flows", "robots.world", 1): "models import nothing",
        Import("estimator.online", "estimator.assembly", 1): "estimator core",
        Import("swarm.app.launcher", "swarm.cli", 1): "entry",
    }
    for imp, fragment in cases.items():
        why = violation(imp)
        assert why is not None and fragment in why, (imp, why)
    assert violation(Import("planner.strategy", "robots.boat", 1)) is None
    assert violation(Import("swarm.app.launcher", "estimator.assembly", 1)) is None
    assert strongly_connected({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [{"a", "b"}, {"c"}]


def strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's strongly connected components, iteratively (no recursion limit)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[set[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in graph:
                    continue
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                out.append(component)
    return out


if __name__ == "__main__":
    for imp in all_imports():
        if (why := violation(imp)) is not None:
            sys.stdout.write(f"{imp.source}:{imp.line} -> {imp.target}: {why}\n")
