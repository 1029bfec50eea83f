"""The `swarm` command: one entry point, one module per subcommand (swarm.app.commands)."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from swarm.app.commands import COMMANDS


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Robot teams in flows: online coherent sets over Eclipse Zenoh.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n"
        + "\n".join(f"  {name:<11} {help_}" for name, (_, help_) in COMMANDS.items()),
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
