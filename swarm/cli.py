"""The `swarm` command: one entry point, one module per subcommand (swarm.app.commands).

What every command shares happens here, once: ``--version``, ``-v/--verbose`` before or
after the subcommand, shell completion (argcomplete), the zenoh flags checked before the
command runs (a bad ``--cfg`` or ``-c`` file is a usage error), log lines without zenoh's
Rust source paths, and the exit codes: 0 done, 1 a run-time failure, 2 a usage error. An
error with a known fix (swarm.wire.errors.ActionableError) that a command does not catch
becomes one line on stderr, and so does any other (exit 1; ``-v`` shows its traceback).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from importlib import metadata

from swarm.app.commands import COMMANDS
from swarm.wire import errors

USAGE_ERROR = 2


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every ``--help`` writes defaults one way, ``(default: X)``: added here to any option
    with a default whose help does not already state it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_ = action.help or ""
        default = action.default
        if (
            "default" in help_
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or default == []
            or not action.option_strings
        ):
            return action.help
        return f"{help_} (default: {default})".lstrip()


def version() -> str:
    try:
        return metadata.version("flowswarm")
    except metadata.PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def _top_parser(with_command: bool = True) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Robot teams in flows: online coherent sets over Eclipse Zenoh.",
        formatter_class=HelpFormatter,
        epilog="commands:\n"
        + "\n".join(f"  {name:<11} {help_}" for name, (_, help_) in COMMANDS.items())
        + "\n\n`swarm COMMAND --help` for a command's options. Exit codes: 0 done, 1 a "
        "run-time failure, 2 a usage error.",
    )
    if with_command:
        parser.add_argument("command", choices=list(COMMANDS), metavar="COMMAND")
    _add_verbose(parser)
    parser.add_argument("--version", action="version", version=f"flowswarm {version()}")
    return parser


def _add_verbose(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def _command_parser(name: str) -> tuple[argparse.ArgumentParser, object]:
    module_name, help_ = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(
        prog=f"swarm {name}", description=help_, formatter_class=HelpFormatter
    )
    module.add_arguments(parser)  # type: ignore[attr-defined]
    for sub in subparsers(parser):  # argparse does not pass the formatter down
        sub.formatter_class = HelpFormatter
    try:
        _add_verbose(parser)  # also accepted after the subcommand
    except argparse.ArgumentError:  # the command has a -v of its own
        pass
    return parser, module


def subparsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """Every parser below ``parser`` (``swarm mission upload``, ``swarm bench swarm``, ...)."""
    out: list[argparse.ArgumentParser] = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out += [sub, *subparsers(sub)]
    return out


def _complete() -> None:
    """Shell completion (``eval "$(register-python-argcomplete swarm)"``): only when the
    shell asks, every command's parser is built, so normal runs import one module only."""
    if "_ARGCOMPLETE" not in os.environ:
        return
    import argcomplete

    full = _top_parser(with_command=False)
    sub = full.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        parser, _ = _command_parser(name)
        sub.add_parser(name, help=help_, parents=[parser], add_help=False)
    argcomplete.autocomplete(full)


class _NoRustPaths(logging.Filter):
    """zenoh's messages carry Rust source locations: of no use to the person reading."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        cleaned = errors.without_rust_locations(message)
        if cleaned != message:
            record.msg, record.args = cleaned, None
        return True


def _check_zenoh_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """A command with zenoh flags: its configuration is built once here, so a bad one is
    a usage error (exit 2) before anything starts, whatever the command does with it."""
    if not hasattr(args, "zenoh_default_mode"):
        return
    from swarm.wire.config import ConfigError, zenoh_config

    try:
        zenoh_config(args)
    except ConfigError as exc:
        parser.error(str(exc))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _complete()
    top = _top_parser()
    # The top parser sees only the options before the command and the command itself.
    split = next((i for i, a in enumerate(argv) if not a.startswith("-")), len(argv))
    top_args = top.parse_args(argv[: split + 1])
    parser, module = _command_parser(top_args.command)
    args = parser.parse_args(argv[split + 1 :])
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_NoRustPaths())
    verbose = top_args.verbose or getattr(args, "verbose", False)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        handlers=[handler],
    )
    _check_zenoh_flags(parser, args)
    try:
        return int(module.run(args) or 0)  # type: ignore[attr-defined]
    except errors.ActionableError as exc:
        sys.stderr.write(f"swarm {top_args.command}: {exc}\n")
        return exc.exit_code
    except Exception as exc:  # a bug or an unforeseen failure: one line, the trace with -v
        if verbose:
            raise
        reason = errors.strip_rust(str(exc)) or "(no message)"
        sys.stderr.write(
            f"swarm {top_args.command}: failed: {type(exc).__name__}: {reason} "
            "(-v shows the traceback)\n"
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
