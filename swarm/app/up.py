"""`swarm up SCENARIO.toml`: run a whole scenario as supervised OS processes.

The command line of swarm.app.launcher: it loads the scenario (``--router``, ``--certs``
move it), prints the command lines (``--dry-run``) or makes a secure scenario's missing
certificates, runs it, prints a short summary (swarm.app.summary_text) and writes the
full one as JSON (``--out``). Exit code 0 when every process ran until it was stopped and
then exited 0, 1 when any failed, 2 for an invalid scenario or arguments. docs/launcher.md
describes a run step by step.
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
from swarm.app.summary_text import summary_lines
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
        "--out",
        type=Path,
        metavar="FILE.json",
        help="write the run's full summary (JSON) here (default: not written; a short one "
        "is always printed)",
    )
    parser.add_argument(
        "--figure",
        type=Path,
        metavar="FILE.png",
        help="the run's figure: the fusion's final sets beside the offline truth; with "
        "boats, their tracks over the sets (and the sets beside the truth in FILE_sets.png)",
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
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="record every key of the run into this MCAP file (swarm record; swarm play)",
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
    recorder = None
    if getattr(args, "record", None) is not None:
        from swarm.app.record import recorder_plan

        if args.record.suffix != ".mcap":
            log.error("--record %s: an MCAP file is named FILE.mcap", args.record)
            return 2
        recorder = recorder_plan(scenario, args.record.resolve(), sys.executable)
    if args.dry_run:
        plans = scenario_mod.plan(scenario, stats_file="FUSION_STATS.json")
        for p in (*plans, *([recorder] if recorder else [])):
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
        scenario,
        duration=args.duration,
        scenario_file=str(args.scenario),
        figure=args.figure,
        recorder=recorder,
    )
    result = launcher.run(stop=stop)
    if args.out is not None:
        result.summary["written"] = {"summary (JSON)": str(args.out), **result.summary["written"]}
        try:
            jsonio.write_json(args.out, result.summary)
        except OSError as exc:
            log.error("cannot write the summary to %s: %s", args.out, exc)
            return 1
    # The person at the terminal gets a few lines; the full JSON goes only to the file.
    sys.stdout.write("\n".join(summary_lines(result.summary)) + "\n")
    sys.stdout.flush()
    return result.exit_code


def _shell_join(argv: Sequence[str]) -> str:
    return " ".join(shlex.quote(a) for a in argv)
