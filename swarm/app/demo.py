"""`swarm demo`: the main job of `make demo`.

Runs the tank scenario end to end (deploy/tank.toml: router, world, two aerial
observers, the fusion service, the planner and two boats, as separate processes over
zenoh): the coherent sets of the tank's gyre are computed live from observations, and a
flow-aware boat and a flow-unaware one are sent to the same goal. Prints a short summary
(each boat's outcome, time and energy; the fusion's ARI and latency; the files written)
and draws Fig. 9: both boats' tracks over the fused coherent sets (and the fusion's sets
beside the offline truth, ``*_sets.png``).
``--scenario double_gyre`` runs the double gyre at 20,000 particles instead.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.app import REPO_ROOT

SCENARIOS = {
    "tank": Path("deploy/tank.toml"),
    "double_gyre": Path("deploy/double_gyre.toml"),
    "small": Path("deploy/small.toml"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("results"),
        metavar="DIR",
        help="folder for the summary (JSON) and the figures (default: results)",
    )
    parser.add_argument(
        "--scenario",
        choices=sorted(SCENARIOS),
        default="tank",
        help="which scenario (default: tank)",
    )
    parser.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="run the router on this endpoint instead of the scenario's (e.g. a free port)",
    )


def run(args: argparse.Namespace) -> int:
    from swarm.app import up

    args.out.mkdir(parents=True, exist_ok=True)
    # Through up's own parser, so every option of `swarm up` has its usual default here.
    parser = argparse.ArgumentParser(prog="swarm up")
    up.add_arguments(parser)
    argv = [
        str(REPO_ROOT / SCENARIOS[args.scenario]),
        "--out",
        str(args.out / f"demo_{args.scenario}_summary.json"),
        "--figure",
        str(args.out / f"demo_{args.scenario}.png"),
    ]
    if args.router is not None:
        argv += ["--router", args.router]
    return up.run(parser.parse_args(argv))
