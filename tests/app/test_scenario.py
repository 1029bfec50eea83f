"""Scenario files: parsing, validation (every error names its field), derived commands.
Over 600 lines: one parametrised table of every refused field and its message; the
[replay] table has its own file (test_scenario_replay.py)."""

import argparse
import copy
import importlib
import math
import re
import sys
import tomllib
from pathlib import Path

import pytest

from robots.flows import BickleyJet
from swarm.app import scenario as sc
from swarm.app.commands import COMMANDS

REPO_ROOT = Path(__file__).resolve().parents[2]
DEPLOY = REPO_ROOT / "deploy"
DEPLOY_FILES = sorted(DEPLOY.glob("*.toml"))

BASE = {
    "scenario": {"name": "test", "router": "tcp/127.0.0.1:7999"},
    "world": {"flow": "double_gyre", "particles": 50, "dt": 0.1, "rate": 10.0, "steps": 5},
    "estimator": {"n_sets": 3},
    "observer": [
        {"id": "o1", "fov": [0.0, 1.0, 0.0, 1.0]},
        {"id": "o2", "fov": [1.0, 2.0, 0.0, 1.0], "every": 2},
    ],
    "glider": [{"id": "g1", "start": [0.5, 0.5]}],
}


def with_changes(*changes):
    """BASE with ``(path, value)`` changes (a path is a key or a tuple of keys and
    indices); a value of ``...`` deletes the key."""
    data = copy.deepcopy(BASE)
    for path, value in changes:
        *parents, last = (path,) if isinstance(path, str) else path
        target = data
        for part in parents:
            target = target[part]
        if value is ...:
            del target[last]
        else:
            target[last] = value
    return data


def test_base_scenario_is_valid_and_fills_defaults():
    s = sc.from_dict(BASE)
    assert s.name == "test"
    assert s.router == sc.RouterSpec("tcp/127.0.0.1:7999", listen=("tcp/127.0.0.1:7999",))
    assert (s.duration, s.until, s.settle, s.zenoh_args) == (60.0, "done", 3.0, ())
    assert s.world == sc.WorldSpec("double_gyre", 50, 0.1, 10.0, 5)
    assert s.estimator == sc.EstimatorSpec(n_sets=3)
    assert s.fusion is None
    assert [o.id for o in s.observers] == ["o1", "o2"]
    assert s.observers[0] == sc.ObserverSpec("o1", (0.0, 1.0, 0.0, 1.0))
    assert s.gliders == (sc.GliderSpec("g1", "double_gyre", (0.5, 0.5)),)
    # o1 looks at every step (5), o2 at even ones (4): the last observed is step 5.
    assert s.last_observed_t() == pytest.approx(0.5)


def test_scenarios_are_frozen():
    s = sc.from_dict(BASE)
    with pytest.raises(AttributeError):
        s.name = "other"  # type: ignore[misc]
    with pytest.raises(AttributeError):
        s.world.steps = 1  # type: ignore[union-attr, misc]


def test_plan_starts_router_then_services_then_world():
    plans = sc.plan(sc.from_dict(BASE), python="PY", stats_file="S.json")
    assert [p.name for p in plans] == [
        "router",
        "fusion",
        "observer/o1",
        "observer/o2",
        "glider/g1",
        "world",
    ]
    assert [p.stage for p in plans] == [0, 1, 1, 1, 1, 2]
    router, fusion, o1, o2, g1, world = plans
    assert router.argv == (
        "PY",
        "-m",
        "swarm.cli",
        "router",
        "--id",
        "router",
        "-l",
        "tcp/127.0.0.1:7999",
    )
    for p in plans[1:]:
        assert p.argv[:3] == ("PY", "-m", "swarm.cli")
        assert p.argv[-2:] == ("-e", "tcp/127.0.0.1:7999")
    assert fusion.argv[3:-2] == (
        "fusion",
        "--id",
        "fusion",
        "--n-sets",
        "3",
        "--kernel",
        "gaussian",
        "--sigma",
        "0.75",
        "--eps",
        "1e-05",
        "--solver",
        "nystrom",
        "--n-features",
        "100",
        "--window",
        "5",
        "--min-observed",
        "10",
        "--out",
        "S.json",
        "--seed",
        "0",
    )
    assert o1.argv[3:-2] == ("observer", "--id", "o1", "--fov", "0.0", "1.0", "0.0", "1.0")
    assert o2.argv[3:-2] == (
        "observer",
        "--id",
        "o2",
        "--fov",
        "1.0",
        "2.0",
        "0.0",
        "1.0",
        "--every",
        "2",
    )
    assert g1.argv[3:-2] == (
        "glider",
        "--id",
        "g1",
        "--flow",
        "double_gyre",
        "--start",
        "0.5",
        "0.5",
    )
    assert world.argv[3:-2] == (
        "world",
        "--id",
        "world",
        "--flow",
        "double_gyre",
        "--particles",
        "50",
        "--layout",
        "uniform",
        "--seed",
        "0",
        "--dt",
        "0.1",
        "--rate",
        "10.0",
        "--steps",
        "5",
    )
    assert [p.ready for p in plans] == [
        "router router ready",
        "fusion ready",
        "observer o1 ready",
        "observer o2 ready",
        "glider g1 ready",
        "world ready",
    ]
    assert world.done == "world done"
    assert [p.presence for p in plans] == [
        ("router", "router"),
        ("fusion", "fusion"),
        ("observer", "o1"),
        ("observer", "o2"),
        ("glider", "g1"),
        ("world", "world"),
    ]


def test_plan_passes_optional_settings_only_when_given():
    s = sc.from_dict(
        with_changes(
            (
                "observer",
                [
                    {
                        "id": "o",
                        "fov": [0, 1, 0, 1],
                        "fov_velocity": [0.1, 0],
                        "noise": 0.01,
                        "miss": 0.2,
                        "every": 3,
                        "seed": 7,
                    }
                ],
            ),
            ("glider", [{"id": "g", "start": [1, 0.5], "noise": 0.02, "seed": 4}]),
            ("estimator", {"scale_eps": False, "centre": True, "period_x": 2.5}),
            ("fusion", {"id": "f2", "min_observed": 20}),
            ("scenario", {**BASE["scenario"], "zenoh_args": ["--no-shm"]}),
            (
                "router",
                {"id": "r1", "listen": ["tcp/0.0.0.0:7999"], "connect": ["tcp/10.0.0.1:7447"]},
            ),
        )
    )
    by_name = {p.name: p for p in sc.plan(s, python="PY")}
    assert by_name["router/r1"].argv[3:] == (
        "router",
        "--id",
        "r1",
        "-l",
        "tcp/0.0.0.0:7999",
        "-e",
        "tcp/10.0.0.1:7447",
        "--no-shm",
    )
    assert by_name["observer/o"].argv[3:] == (
        "observer",
        "--id",
        "o",
        "--fov",
        "0.0",
        "1.0",
        "0.0",
        "1.0",
        "--fov-velocity",
        "0.1",
        "0.0",
        "--flow",
        "double_gyre",
        "--noise",
        "0.01",
        "--miss",
        "0.2",
        "--every",
        "3",
        "--seed",
        "7",
        "-e",
        "tcp/127.0.0.1:7999",
        "--no-shm",
    )
    assert by_name["glider/g"].argv[3:-3] == (
        "glider",
        "--id",
        "g",
        "--flow",
        "double_gyre",
        "--start",
        "1.0",
        "0.5",
        "--noise",
        "0.02",
        "--seed",
        "4",
    )
    fusion = by_name["fusion/f2"].argv
    assert "--no-scale-eps" in fusion and "--centre" in fusion
    assert fusion[fusion.index("--period-x") + 1] == "2.5"
    assert fusion[fusion.index("--min-observed") + 1] == "20"
    assert "--out" not in fusion


def test_a_scenario_without_world_or_fusion_runs_only_its_processes():
    s = sc.from_dict(
        {
            "scenario": {"name": "bare", "router": "tcp/127.0.0.1:7000"},
            "process": [
                {"name": "sleeper", "exec": ["{python}", "-c", "print({'a': 1}) # {router}"]},
                {
                    "name": "ps",
                    "swarm": "ps",
                    "args": ["--role", "x"],
                    "oneshot": True,
                    "role": "tool",
                    "env": {"A": "b"},
                },
                {
                    "name": "r2",
                    "swarm": "router",
                    "args": ["-l", "tcp/127.0.0.1:7001"],
                    "zenoh": False,
                    "ready": "router .* ready",
                },
            ],
        }
    )
    assert s.world is None and s.estimator is None and s.last_observed_t() is None
    router, sleeper, ps, r2 = sc.plan(s, python="PY")
    assert router.role == "router"
    # Only {python} and {router} are replaced: the snippet's own braces stay.
    assert sleeper.argv == ("PY", "-c", "print({'a': 1}) # tcp/127.0.0.1:7000")
    assert (sleeper.role, sleeper.ready, sleeper.oneshot) == ("process", None, False)
    assert ps.argv == ("PY", "-m", "swarm.cli", "ps", "--role", "x", "-e", "tcp/127.0.0.1:7000")
    assert (ps.role, ps.oneshot, dict(ps.env)) == ("tool", True, {"A": "b"})
    assert r2.argv == ("PY", "-m", "swarm.cli", "router", "-l", "tcp/127.0.0.1:7001")
    assert r2.ready == "router .* ready"


def test_a_host_without_the_world_can_run_moving_observers_and_wait_for_others():
    s = sc.from_dict(
        {
            "scenario": {
                "name": "host-b",
                "router": "tcp/127.0.0.1:7447",
                "wait_for": ["world/world", "fusion/fusion"],
            },
            "router": {"listen": ["tcp/0.0.0.0:7447"], "connect": ["tcp/10.0.0.1:7447"]},
            "observer": [
                {"id": "o", "fov": [0, 1, 0, 1], "fov_velocity": [0.1, 0], "flow": "double_gyre"},
                {"id": "still", "fov": [0, 1, 0, 1]},
            ],
        }
    )
    assert s.wait_for == (("world", "world"), ("fusion", "fusion"))
    assert s.world is None and s.estimator is None
    router, moving, still = sc.plan(s, python="PY")
    assert router.argv[3:] == (
        "router",
        "--id",
        "router",
        "-l",
        "tcp/0.0.0.0:7447",
        "-e",
        "tcp/10.0.0.1:7447",
    )
    assert moving.argv[11:16] == ("--fov-velocity", "0.1", "0.0", "--flow", "double_gyre")
    assert "--flow" not in still.argv  # a still view needs no domain
    assert moving.argv[-2:] == ("-e", "tcp/127.0.0.1:7447")


def test_with_router_moves_every_process():
    s = sc.from_dict(BASE).with_router("tcp/127.0.0.1:8123")
    plans = sc.plan(s, python="PY")
    assert plans[0].argv[-2:] == ("-l", "tcp/127.0.0.1:8123")
    assert all(p.argv[-2:] == ("-e", "tcp/127.0.0.1:8123") for p in plans[1:])
    with pytest.raises(sc.ScenarioError, match=r"^--router: "):
        sc.from_dict(BASE).with_router("localhost")


def test_period_x_flow_takes_the_bickley_jet_period():
    s = sc.from_dict(
        with_changes(
            (
                "world",
                {"flow": "bickley_jet", "layout": "paper", "dt": 0.1, "rate": 10.0, "steps": 3},
            ),
            ("estimator", {"n_sets": 9, "period_x": "flow"}),
            ("observer", [{"id": "o", "fov": [0, 10, -3, 3]}]),
            ("glider", [{"id": "g", "start": [1.0, 0.0]}]),
        )
    )
    assert s.estimator.period_x == BickleyJet().x_period
    assert s.world.particles is None and s.world.n_particles == 9900
    params = s.estimator.estimator_params()
    assert params["period"] == (BickleyJet().x_period, None)
    world = sc.plan(s)[-1]
    assert "--particles" not in world.argv
    fusion = sc.plan(s)[1].argv
    assert float(fusion[fusion.index("--period-x") + 1]) == BickleyJet().x_period


def test_estimator_params_are_those_of_the_fusion_flags():
    fusion = _subcommand_module("fusion")
    s = sc.from_dict(
        with_changes(
            (
                "estimator",
                {
                    "n_sets": 4,
                    "sigma": 0.5,
                    "eps": 1e-4,
                    "centre": True,
                    "scale_eps": False,
                    "n_features": 50,
                    "period_x": 2.0,
                    "seed": 3,
                    "solver": "exact",
                },
            )
        )
    )
    plan = next(p for p in sc.plan(s) if p.role == "fusion")
    args = _parse(fusion, plan.argv[4:])
    made = fusion.make_estimator(args).get_params()
    wanted = s.estimator.estimator_params()
    assert {k: made[k] for k in wanted} == wanted


def test_an_automatic_count_reaches_the_fusion_with_its_largest_count():
    """n_sets = "auto" launches the fusion with --n-sets auto --max-sets K, and the
    fusion's estimator is the one the scenario describes."""
    fusion = _subcommand_module("fusion")
    s = sc.from_dict(
        with_changes(
            ("estimator", {"n_sets": "auto", "max_sets": 6}), ("fusion", {"min_observed": 6})
        )
    )
    assert (s.estimator.n_sets, s.estimator.max_sets, s.estimator.largest_count) == ("auto", 6, 6)
    plan = next(p for p in sc.plan(s) if p.role == "fusion")
    argv = [str(a) for a in plan.argv]
    assert argv[argv.index("--n-sets") + 1] == "auto" and argv[argv.index("--max-sets") + 1] == "6"
    made = fusion.make_estimator(_parse(fusion, plan.argv[4:])).get_params()
    wanted = s.estimator.estimator_params()
    assert {k: made[k] for k in wanted} == wanted
    fixed = next(p for p in sc.plan(sc.from_dict(with_changes())) if p.role == "fusion")
    assert "--max-sets" not in fixed.argv  # a fixed count: the fusion's own default is moot


@pytest.mark.parametrize("path", DEPLOY_FILES, ids=lambda p: p.name)
def test_deploy_files_are_valid(path):
    s = sc.load(path)
    assert s.name == path.stem
    # A simulated world and the fusion, or a recorded sequence replayed (deploy/hotel.toml).
    assert (s.world is not None and s.estimator is not None) or s.replay is not None
    # A secure scenario's router is on TLS only, under the name its certificate holds.
    local = r"tls/localhost:\d+" if s.security is not None else r"tcp/127\.0\.0\.1:\d+"
    assert re.fullmatch(local, s.router_endpoint)
    assert all(p.argv[3] in COMMANDS for p in sc.plan(s))


def test_deploy_files_use_distinct_ports():
    endpoints = [sc.load(p).router_endpoint for p in DEPLOY_FILES]
    assert len(DEPLOY_FILES) >= 3
    assert len(set(endpoints)) == len(endpoints)


def test_deploy_small_is_small_and_the_paper_scale_ones_are_not():
    small = sc.load(DEPLOY / "small.toml")
    assert small.world.n_particles <= 500 and 2 <= len(small.observers) <= 3
    assert len(small.gliders) == 1 and small.world.steps / small.world.rate <= 3.0
    gyre = sc.load(DEPLOY / "double_gyre.toml")
    assert gyre.world.n_particles == 20_000 and len(gyre.observers) == 4
    assert (gyre.world.rate, gyre.world.steps) == (10.0, 200)
    assert (gyre.estimator.sigma, gyre.estimator.n_sets) == (0.75, 3)
    jet = sc.load(DEPLOY / "bickley_jet.toml")
    assert jet.world.n_particles == 9_900 and jet.world.steps == 400
    assert (jet.estimator.n_sets, jet.estimator.sigma) == (9, 1.0)
    assert jet.estimator.period_x == BickleyJet().x_period


@pytest.mark.parametrize("path", DEPLOY_FILES, ids=lambda p: p.name)
def test_derived_command_lines_fit_the_subcommands(path):
    """Each derived argv parses with the real subcommand's parser (the CLI contract)."""
    for plan in sc.plan(sc.load(path), stats_file="/tmp/stats.json"):
        command = plan.argv[3]
        module = _subcommand_module(command)
        _parse(module, plan.argv[4:])


def _subcommand_module(command):
    # A command missing from COMMANDS, or one that does not import, is a failure.
    return importlib.import_module(COMMANDS[command][0])


class _Refuse(argparse.ArgumentParser):
    def error(self, message):
        raise AssertionError(f"{self.prog}: {message}")


def _parse(module, argv):
    parser = _Refuse(prog=module.__name__)
    module.add_arguments(parser)
    return parser.parse_args(list(argv))


# --------------------------------------------------------------------------------------
# Every error names its field.

PROCESS = {"name": "p", "exec": ["true"]}

# fmt: off
ERRORS = [
    # (id, changes, field, message fragment)
    ("no scenario table", [(("scenario",), ...)], "scenario", "missing"),
    ("scenario not a table", [(("scenario",), 3)], "scenario", "expected a table"),
    ("no name", [(("scenario", "name"), ...)], "scenario.name", "missing"),
    ("empty name", [(("scenario", "name"), "")], "scenario.name", "must not be empty"),
    ("no router", [(("scenario", "router"), ...)], "scenario.router", "missing"),
    ("router number", [(("scenario", "router"), 7447)], "scenario.router", "endpoint string"),
    ("router no protocol", [(("scenario", "router"), "127.0.0.1:7447")],
     "scenario.router", "like 'tcp/127.0.0.1:7447'"),
    ("router bad port", [(("scenario", "router"), "tcp/127.0.0.1:99999")],
     "scenario.router", "port 1-65535"),
    ("router no port", [(("scenario", "router"), "tcp/127.0.0.1")],
     "scenario.router", "PROTOCOL/HOST:PORT"),
    ("duration zero", [(("scenario", "duration"), 0)], "scenario.duration", "must be positive"),
    ("duration text", [(("scenario", "duration"), "1m")],
     "scenario.duration", "expected a number, got a string"),
    ("duration inf", [(("scenario", "duration"), math.inf)], "scenario.duration", "must be finite"),
    ("until", [(("scenario", "until"), "forever")], "scenario.until", "expected one of done"),
    ("settle negative", [(("scenario", "settle"), -1)], "scenario.settle", "at least 0"),
    ("grace", [(("scenario", "stop_grace"), 0)], "scenario.stop_grace", "must be positive"),
    ("zenoh_args string", [(("scenario", "zenoh_args"), "--no-shm")],
     "scenario.zenoh_args", "expected an array of strings"),
    ("zenoh_args item", [(("scenario", "zenoh_args"), ["-e", 1])],
     "scenario.zenoh_args[1]", "expected a string, got an integer"),
    ("scenario typo", [(("scenario", "durations"), 3)], "scenario.durations", "unknown field"),
    ("table typo", [(("worlds",), {})], "worlds", "unknown field"),
    ("router id", [(("router",), {"id": "a b"})], "router.id", "forbidden"),
    ("router listen empty", [(("router",), {"listen": []})], "router.listen", "at least one"),
    ("router connect", [(("router",), {"connect": ["nowhere"]})],
     "router.connect[0]", "endpoint like"),
    ("router args", [(("router",), {"args": "-v"})], "router.args", "array of strings"),
    ("world array", [(("world",), [BASE["world"]])], "world", "expected one [world] table"),
    ("world typo", [(("world", "partcles"), 3)], "world.partcles", "unknown field"),
    ("no flow", [(("world", "flow"), ...)], "world.flow", "missing"),
    ("flow", [(("world", "flow"), "ocean")],
     "world.flow", "expected one of double_gyre, bickley_jet, tank, got 'ocean'"),
    ("no particles", [(("world", "particles"), ...)], "world.particles", "missing"),
    ("particles zero", [(("world", "particles"), 0)], "world.particles", "at least 1"),
    ("particles float", [(("world", "particles"), 300.0)],
     "world.particles", "expected an integer, got a number"),
    ("particles bool", [(("world", "particles"), True)],
     "world.particles", "expected an integer, got a boolean"),
    ("particles too many", [(("world", "particles"), 300000)], "world.particles", "at most 200000"),
    ("paper count", [(("world", "layout"), "paper")],
     "world.particles", "the paper layout of double_gyre has 20000 particles"),
    ("layout", [(("world", "layout"), "spiral")], "world.layout", "expected one of"),
    ("dt", [(("world", "dt"), -0.1)], "world.dt", "must be positive"),
    ("rate text", [(("world", "rate"), "fast")], "world.rate", "expected a number"),
    ("no steps", [(("world", "steps"), ...)], "world.steps", "missing"),
    ("seed negative", [(("world", "seed"), -1)], "world.seed", "at least 0"),
    ("world id", [(("world", "id"), "w/1")], "world.id", "forbidden"),
    ("n_sets", [(("estimator", "n_sets"), 0)], "estimator.n_sets", "at least 1"),
    ("n_sets > features", [(("estimator", "n_features"), 2)], "estimator.n_sets", "n_features = 2"),
    ("n_sets > particles", [(("estimator", "n_sets"), 60), (("estimator", "n_features"), 100)],
     "estimator.n_sets", "60 sets for 50 particles"),
    ("n_sets word", [(("estimator", "n_sets"), "three")],
     "estimator.n_sets", 'expected a positive integer or "auto"'),
    ("max_sets without auto", [(("estimator", "max_sets"), 5)],
     "estimator.max_sets", 'applies to n_sets = "auto" only'),
    ("max_sets 1", [(("estimator", "n_sets"), "auto"), (("estimator", "max_sets"), 1)],
     "estimator.max_sets", "at least 2"),
    ("max_sets = features",
     [(("estimator", "n_sets"), "auto"), (("estimator", "max_sets"), 8),
      (("estimator", "n_features"), 8), (("fusion",), {"min_observed": 10})],
     "estimator.max_sets", "needs more features than that (n_features = 8)"),
    ("max_sets > particles",
     [(("estimator", "n_sets"), "auto"), (("estimator", "max_sets"), 60),
      (("fusion",), {"min_observed": 60})],
     "estimator.max_sets", "60 sets for 50 particles"),
    ("min_observed below max_sets",
     [(("estimator", "n_sets"), "auto"), (("estimator", "max_sets"), 12)],
     "estimator.max_sets", "fusion.min_observed (10) must be at least estimator.max_sets (12)"),
    ("kernel", [(("estimator", "kernel"), "laplace")], "estimator.kernel", "expected one of"),
    ("solver", [(("estimator", "solver"), "magic")], "estimator.solver", "nystrom, exact"),
    ("scale_eps", [(("estimator", "scale_eps"), "yes")],
     "estimator.scale_eps", "expected true or false, got a string"),
    ("sigma", [(("estimator", "sigma"), 0)], "estimator.sigma", "must be positive"),
    ("window", [(("estimator", "window"), -1)], "estimator.window", "at least 0"),
    ("period_x flow", [(("estimator", "period_x"), "flow")],
     "estimator.period_x", "does not wrap in x"),
    ("period_x flow no world",
     [(("world",), ...), (("glider",), ...), (("estimator", "period_x"), "flow")],
     "estimator.period_x", "needs a [world]"),
    ("period_x negative", [(("estimator", "period_x"), -2)],
     "estimator.period_x", "must be positive"),
    ("period_x text", [(("estimator", "period_x"), "auto")],
     "estimator.period_x", "expected a number, got a string"),
    ("estimator typo", [(("estimator", "n_set"), 3)], "estimator.n_set", "unknown field"),
    ("fusion id", [(("fusion",), {"id": "@f"})], "fusion.id", "must not start with '@'"),
    ("min_observed", [(("fusion",), {"min_observed": 2})],
     "fusion.min_observed", "at least estimator.n_sets (3)"),
    ("min_observed default", [(("estimator", "n_sets"), 12)],
     "estimator.n_sets", "fusion.min_observed (10) must be at least estimator.n_sets (12)"),
    ("observer table", [(("observer",), {"id": "o"})],
     "observer", "expected [[observer]] tables, got a table"),
    ("observer item", [(("observer",), [1])], "observer[0]", "expected a table, got an integer"),
    ("observer id missing", [(("observer", 1, "id"), ...)], "observer[1].id", "missing"),
    ("observer id duplicate", [(("observer", 1, "id"), "o1")],
     "observer[1].id", "'o1' is used twice"),
    ("fov missing", [(("observer", 0, "fov"), ...)], "observer[0].fov", "missing"),
    ("fov size", [(("observer", 1, "fov"), [0, 1, 0])],
     "observer[1].fov", "expected 4 numbers, got 3"),
    ("fov not array", [(("observer", 0, "fov"), "all")],
     "observer[0].fov", "expected 4 numbers, got a string"),
    ("fov item", [(("observer", 0, "fov"), [0, "1", 0, 1])],
     "observer[0].fov[1]", "expected a number"),
    ("fov order", [(("observer", 0, "fov"), [1, 0, 0, 1])], "observer[0].fov", "xmin < xmax"),
    ("fov outside", [(("observer", 0, "fov"), [3, 4, 0, 1])],
     "observer[0].fov", "does not overlap the double_gyre domain [0, 2] x [0, 1]"),
    ("fov_velocity size", [(("observer", 0, "fov_velocity"), [1])],
     "observer[0].fov_velocity", "expected 2 numbers, got 1"),
    ("fov_velocity no world",
     [(("world",), ...), (("glider",), ...), (("estimator",), ...),
      (("observer", 0, "fov_velocity"), [1, 0])],
     "observer[0].fov_velocity", "needs a flow to bounce in"),
    ("observer flow", [(("observer", 0, "flow"), "lake")], "observer[0].flow", "expected one of"),
    ("observer flow fov",
     [(("observer", 0, "flow"), "tank"), (("observer", 0, "fov"), [5, 6, 0, 1])],
     "observer[0].fov", "does not overlap the tank domain"),
    ("wait_for string", [(("scenario", "wait_for"), "observer/o1")],
     "scenario.wait_for", "array of strings"),
    ("wait_for no slash", [(("scenario", "wait_for"), ["o1"])],
     "scenario.wait_for[0]", "expected ROLE/ID"),
    ("wait_for bad id", [(("scenario", "wait_for"), ["observer/a b"])],
     "scenario.wait_for[0]", "forbidden"),
    ("noise", [(("observer", 0, "noise"), -0.1)], "observer[0].noise", "at least 0"),
    ("miss", [(("observer", 0, "miss"), 1.0)], "observer[0].miss", "must be in [0, 1)"),
    ("every", [(("observer", 0, "every"), 0)], "observer[0].every", "at least 1"),
    ("observer typo", [(("observer", 0, "fov_speed"), [0, 0])],
     "observer[0].fov_speed", "unknown field"),
    ("start missing", [(("glider", 0, "start"), ...)], "glider[0].start", "missing"),
    ("start size", [(("glider", 0, "start"), [0.5, 0.5, 0])],
     "glider[0].start", "expected 2 numbers, got 3"),
    ("start outside", [(("glider", 0, "start"), [2.5, 0.5])],
     "glider[0].start", "outside the double_gyre domain"),
    ("glider flow", [(("glider", 0, "flow"), "river")], "glider[0].flow", "expected one of"),
    ("glider no flow", [(("world",), ...)], "glider[0].flow", "no [world] table"),
    ("glider duplicate",
     [(("glider",), [{"id": "g", "start": [1, 0.5]}, {"id": "g", "start": [1, 0.5]}])],
     "glider[1].id", "used twice"),
    ("process no name", [(("process",), [{"exec": ["true"]}])], "process[0].name", "missing"),
    ("process both", [(("process",), [{**PROCESS, "swarm": "ps"}])],
     "process[0].swarm", "exactly one of 'swarm' or 'exec'"),
    ("process neither", [(("process",), [{"name": "p"}])], "process[0].swarm", "exactly one"),
    ("process unknown command", [(("process",), [{"name": "p", "swarm": "fly"}])],
     "process[0].swarm", "unknown swarm command 'fly'"),
    ("process up", [(("process",), [{"name": "p", "swarm": "up"}])],
     "process[0].swarm", "unknown swarm command 'up'"),
    ("process exec empty", [(("process",), [{"name": "p", "exec": []}])],
     "process[0].exec", "must name a program"),
    ("process exec item", [(("process",), [{"name": "p", "exec": ["a", 2]}])],
     "process[0].exec[1]", "expected a string"),
    ("process zenoh with exec", [(("process",), [{**PROCESS, "zenoh": False}])],
     "process[0].zenoh", "only for 'swarm'"),
    ("process ready", [(("process",), [{**PROCESS, "ready": "("}])],
     "process[0].ready", "not a regular expression"),
    ("process oneshot", [(("process",), [{**PROCESS, "oneshot": 1}])],
     "process[0].oneshot", "expected true or false"),
    ("process env", [(("process",), [{**PROCESS, "env": {"A": 1}}])],
     "process[0].env.A", "expected a string"),
    ("process env table", [(("process",), [{**PROCESS, "env": ["A"]}])],
     "process[0].env", "expected a table"),
    ("process role", [(("process",), [{**PROCESS, "role": ""}])],
     "process[0].role", "must not be empty"),
    ("process name taken", [(("process",), [{**PROCESS, "name": "fusion"}])],
     "process[0].name", "'fusion' is already a process name"),
    ("process name twice", [(("process",), [PROCESS, PROCESS])],
     "process[1].name", "'p' is already a process name"),
    ("process typo", [(("process",), [{**PROCESS, "argv": []}])],
     "process[0].argv", "unknown field"),
]
# fmt: on


@pytest.mark.parametrize(
    ("changes", "field", "fragment"),
    [pytest.param(c, f, m, id=i) for i, c, f, m in ERRORS],
)
def test_every_error_names_its_field(changes, field, fragment):
    with pytest.raises(sc.ScenarioError) as caught:
        sc.from_dict(with_changes(*changes))
    assert caught.value.field == field
    assert str(caught.value).startswith(f"{field}: ")
    assert fragment in caught.value.problem


def test_the_example_message_of_the_issue():
    data = with_changes(("observer", [*BASE["observer"], {"id": "o3", "fov": [0, 1, 0]}]))
    with pytest.raises(sc.ScenarioError, match=r"^observer\[2\]\.fov: expected 4 numbers, got 3$"):
        sc.from_dict(data)


def test_toml_syntax_errors_name_the_file_level():
    with pytest.raises(sc.ScenarioError, match=r"^toml: not valid TOML \(.*line 2"):
        sc.parse('[scenario]\nname = "x\n')


def test_parse_reads_toml_text(tmp_path):
    text = """
[scenario]
name = "t"
router = "tcp/127.0.0.1:7000"

[[process]]
name = "p"
exec = ["{python}", "-c", "pass"]
oneshot = true
"""
    path = tmp_path / "t.toml"
    path.write_text(text)
    assert sc.load(path) == sc.parse(text) == sc.from_dict(tomllib.loads(text))
    (_router, p) = sc.plan(sc.load(path))
    assert p.argv == (sys.executable, "-c", "pass") and p.oneshot


@pytest.mark.parametrize(
    ("path", "registry"),
    [
        (("world", "flow"), "flows"),
        (("estimator", "kernel"), "kernels"),
        (("estimator", "solver"), "solvers"),
    ],
)
def test_the_names_a_table_takes_are_the_registries(path, registry):
    """No copied list: a name the registry does not know is refused with the registry's."""
    from estimator.kernels import KERNELS
    from estimator.solvers import SOLVERS
    from robots.flows import FLOW_NAMES

    known = {"flows": FLOW_NAMES, "kernels": KERNELS, "solvers": SOLVERS}[registry]
    with pytest.raises(sc.ScenarioError) as caught:
        sc.from_dict(with_changes((path, "nonesuch")))
    assert caught.value.problem == f"expected one of {', '.join(known)}, got 'nonesuch'"


def test_the_particle_cap_is_the_schemas_one():
    from swarm.wire import schemas

    data = with_changes((("world", "particles"), schemas.MAX_PARTICLES + 1))
    with pytest.raises(sc.ScenarioError, match=f"at most {schemas.MAX_PARTICLES} "):
        sc.from_dict(data)
