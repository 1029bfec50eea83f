"""`swarm bench TARGET [options]`: benchmarks that write their measured figures as JSON.

Each target lives in its own module with the same interface as a `swarm` command,
``add_arguments(parser)`` and ``run(args) -> int``, and is imported only when it is run
(``swarm bench soak`` need not import the estimator). To add a target, add a line to
``TARGETS``. ``swarm bench TARGET --help`` lists a target's own options.
"""

from __future__ import annotations

import argparse
import importlib

# name -> (module, one-line help).
TARGETS: dict[str, tuple[str, str]] = {
    "estimator": (
        "estimator.benchmark",
        "Nystrom vs exact vs deeptime KernelCCA (time, memory, agreement); the paper's scale",
    ),
    "confidence": (
        "estimator.calibration",
        "membership confidence: disagreement with the truth per confidence decile",
    ),
    "swarm": (
        "swarm.app.bench_swarm",
        "the whole swarm as processes: latency, traffic, memory, backlog",
    ),
    "soak": (
        "swarm.app.soak",
        "full scale for minutes, random kills and restarts: survival, memory",
    ),
    "set-count": (
        "estimator.set_count_bench",
        'the set count n_sets="auto" chooses over time, per flow, beside the known count',
    ),
    "coverage": (
        "swarm.app.bench_coverage",
        "static vs adaptive observers, the same field-of-view area: ARI over time, unseen",
    ),
    "schemas": (
        "swarm.app.bench_schemas",
        "encode and decode time of every wire message, 20,000 particles and small",
    ),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "targets:\n" + "\n".join(
        f"  {name:<10} {help_}" for name, (_, help_) in TARGETS.items()
    )
    parser.add_argument("target", choices=list(TARGETS), metavar="TARGET")
    parser.add_argument(
        "options", nargs=argparse.REMAINDER, help="the target's options (swarm bench TARGET -h)"
    )


def target_parser(name: str):
    """The target's module and its own argument parser."""
    module_name, help_ = TARGETS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"swarm bench {name}", description=help_)
    module.add_arguments(parser)
    return module, parser


def run(args: argparse.Namespace) -> int:
    module, parser = target_parser(args.target)
    return int(module.run(parser.parse_args(args.options)) or 0)
