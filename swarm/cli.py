"""The `swarm` command: one entry point, one module per subcommand.

Each subcommand lives in its own module that defines ``add_arguments(parser)`` and
``run(args) -> int``. The module is imported only when its subcommand is used, so
``swarm ps`` does not pay for importing the estimator and ``swarm table1`` does not
import zenoh.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# name -> (module, one-line help). Order is the order of `swarm --help`.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("swarm.app.demo", "run the main demo end to end and write its figure"),
    "table1": ("estimator.table1", "reproduce Table I of the paper (double gyre, Bickley jet)"),
    "bench": ("swarm.app.bench", "benchmarks (estimator, ...): measured figures as JSON"),
    "router": ("swarm.app.router", "run the zenoh router the swarm's processes connect to"),
    "certs": ("swarm.app.certs", "TLS certificates and access rules of a secure deployment"),
    "ps": ("swarm.app.ps", "list the live processes of the swarm (presence tokens)"),
    "up": ("swarm.app.launcher", "run a scenario (deploy/*.toml): start, supervise and stop it"),
    "fusion": ("estimator.fusion", "fuse observations and glider fixes into coherent sets"),
    "world": ("robots.world", "simulated reality: advance particles, publish the truth"),
    "observer": ("robots.observer", "aerial observer: particles in a field of view"),
    "glider": ("robots.glider", "drifter carried by the flow: position and velocity fixes"),
    "boat": ("robots.boat_node", "surface vehicle in the flow with a MAVLink 2 autopilot"),
    "mission": ("planner.mission_cli", "upload/download/clear a vehicle's MAVLink mission"),
    "signing": ("swarm.wire.signing", "MAVLink 2 signing key files: make one, check one"),
    "navigate": ("swarm.app.navigate", "benchmark flow-aware missions against baselines (JSON)"),
    "crowd": ("estimator.crowd_cli", "coherent sets and regions of a pedestrian sequence (JSON)"),
    "replay": ("robots.replay", "aerial observer replaying a recorded pedestrian sequence"),
    "crowd-live": ("estimator.services.crowd_live", "live crowd regions from observations, with forgetting"),
    "planner": ("planner.node", "plan, upload and follow boat missions from the coherent sets"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Robot teams in flows: online coherent sets over Eclipse Zenoh.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n"
        + "\n".join(f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()),
    )
    parser.add_argument("command", choices=list(COMMANDS), metavar="COMMAND")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    # The top parser sees only the options before the command and the command itself.
    split = next((i for i, a in enumerate(argv) if not a.startswith("-")), len(argv))
    top_args = top.parse_args(argv[: split + 1])
    module_name, help_ = COMMANDS[top_args.command]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"swarm {top_args.command}", description=help_)
    module.add_arguments(parser)
    args = parser.parse_args(argv[split + 1 :])
    logging.basicConfig(
        level=logging.DEBUG if top_args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
