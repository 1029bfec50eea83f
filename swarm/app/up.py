"""`swarm up SCENARIO.toml`: run a whole scenario as supervised OS processes.

The command line of swarm.app.launcher: it loads the scenario (``--router``, ``--certs``
move it), prints the command lines (``--dry-run``) or makes a secure scenario's missing
certificates, runs it, logs the summary and writes it (``--summary``). Exit code 0 when
every process ran until it was stopped and then exited 0, 1 when any failed, 2 for an
invalid scenario or arguments. docs/launcher.md describes a run step by step.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from swarm.app import scenario as scenario_mod
from swarm.app.launcher import Launcher
from swarm.app.scenario import Scenario, ScenarioError
from swarm.wire import jsonio

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", type=Path, metavar="SCENARIO.toml", help="scenario file")
    parser.add_argument(
        "--duration",
        type=_positive_float,
        metavar="SECONDS",
        help="run at most this long once every process is ready (default: the scenario's)",
    )
    parser.add_argument(
        "--summary", type=Path, metavar="FILE.json", help="write the run's summary here"
    )
    parser.add_argument(
        "--figure",
        type=Path,
        metavar="FILE.png",
        help="draw the fusion's final sets beside the offline truth",
    )
    parser.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="run the router on this endpoint instead of the scenario's (e.g. a free port)",
    )
    parser.add_argument(
        "--certs",
        type=Path,
        metavar="DIR",
        help="a secure scenario's certificates are in DIR (made by swarm certs DIR --scenario "
        "FILE) instead of the directory its [security] table names",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="print each process's command line and exit"
    )
    parser.add_argument(
        "--view",
        nargs="?",
        const="",
        metavar="'VIEW OPTIONS'",
        help="also run the live view (swarm view, docs/view.md) and keep the scenario running "
        "until Ctrl-C or the duration; swarm view's options go quoted as one, e.g. "
        "--view='--bind 0.0.0.0 --web-port 9090'",
    )


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def load_scenario(path: Path, router: str | None = None) -> Scenario:
    """Load a scenario file, optionally moved to another router endpoint."""
    scenario = scenario_mod.load(path)
    return scenario if router is None else scenario.with_router(router)


def run(args: argparse.Namespace, *, stop: threading.Event | None = None) -> int:
    try:
        scenario = load_scenario(args.scenario, args.router)
        if getattr(args, "certs", None) is not None:
            scenario = scenario.with_certs(args.certs)
        if getattr(args, "view", None) is not None:
            from swarm.app.view import scenario_with_view

            scenario = scenario_with_view(scenario, args.view)
    except ScenarioError as exc:
        log.error("%s: %s", args.scenario, exc)
        return 2
    except OSError as exc:
        log.error("cannot read scenario %s: %s", args.scenario, exc)
        return 2
    if args.dry_run:
        for p in scenario_mod.plan(scenario, stats_file="FUSION_STATS.json"):
            sys.stdout.write(f"{p.name}: {_shell_join(p.argv)}\n")
        sys.stdout.flush()
        return 0
    if scenario.security is not None:
        # A secure scenario's certificates: the CA and any missing one are made here
        # (existing valid ones are kept), so `swarm up deploy/secure.toml` just works.
        from swarm.app import certs, certs_cli

        try:
            report = certs_cli.ensure_for_scenario(scenario)
        except (certs.CertError, OSError) as exc:
            log.error("%s: certificates: %s", args.scenario, exc)
            return 2
        if report.created:
            log.info("made %d certificate(s) in %s", len(report.created), report.directory)
    launcher = Launcher(
        scenario, duration=args.duration, scenario_file=str(args.scenario), figure=args.figure
    )
    result = launcher.run(stop=stop)
    log.info("summary:\n%s", jsonio.dumps(result.summary))
    if args.summary is not None:
        try:
            jsonio.write_json(args.summary, result.summary)
        except OSError as exc:
            log.error("cannot write the summary to %s: %s", args.summary, exc)
            return 1
    failed = [o.plan.name for o in result.outcomes if o.failure]
    if result.exit_code:
        log.error("scenario %s failed (%s)", scenario.name, ", ".join(failed) or "startup")
    else:
        log.info("scenario %s: every process exited cleanly", scenario.name)
    return result.exit_code


def _shell_join(argv: Sequence[str]) -> str:
    return " ".join(shlex.quote(a) for a in argv)
