"""`swarm demo`: the main job of `make demo`.

Runs the tank scenario end to end (deploy/tank.toml: router, world, two aerial
observers, the fusion service, the planner and two boats, as separate processes over
zenoh): the coherent sets of the tank's gyre are computed live from observations, and a
flow-aware boat and a flow-unaware one are sent to the same goal. Prints the summary
(each boat's outcome, effort and time) and draws Fig. 9: both boats' tracks over the
fused coherent sets (and the fusion's sets beside the offline truth, ``*_sets.png``).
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
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    parser.add_argument(
        "--scenario", choices=sorted(SCENARIOS), default="tank", help="which scenario"
    )
    parser.add_argument("--router", metavar="ENDPOINT", help="another router endpoint")


def run(args: argparse.Namespace) -> int:
    from swarm.app import up

    args.out.mkdir(parents=True, exist_ok=True)
    up_args = argparse.Namespace(
        scenario=REPO_ROOT / SCENARIOS[args.scenario],
        duration=None,
        summary=args.out / f"demo_{args.scenario}_summary.json",
        figure=args.out / f"demo_{args.scenario}.png",
        router=args.router,
        dry_run=False,
    )
    return up.run(up_args)
