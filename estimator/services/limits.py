"""The fusion's limits against a hostile world: per-sender budgets on what it takes in
(swarm.wire.budgets), their defaults and their flags.

Defaults are far above what a real sensor sends (an observer: one batch per world step,
20 Hz at most, 0.5 MB at 20,000 particles) and far below a flood (a client on loopback
puts 100-270k small messages a second): one sender over its budget loses its excess, the
others nothing. docs/fusion.md explains.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence, Set

from swarm.wire.budgets import Budget, SourceBudgets
from swarm.wire.schemas import MAX_QUERY_POINTS

MESSAGES_PER_S = 200.0
"""Messages a second from one sender's key (bursts of BURST_S worth)."""
BYTES_PER_S = 32 * 1024**2
"""Bytes a second from one sender's key."""
QUERY_POINTS_PER_S = 25_000.0
"""Points to label a second, over all queriers (a query does not say who sent it). Labelling
costs 2-7 us a point here (100 landmarks), so this is 5-20% of a core; the burst admits one
query of the schema's largest size (MAX_QUERY_POINTS) every few seconds."""
QUERIES_PER_S = 200.0
"""Queries a second, over all queriers."""
BURST_S = 2.0
MAX_SOURCES = 1024
"""Sender keys given a budget of their own; later ones share one."""


MAX_LIVE_SOURCES = 1024
"""Sensors' presence tokens followed; later ones are ignored (counted)."""
MAX_UNHEARD = 64
"""Live sensors that never sent anything still waited for before the reference."""


def waited_for(live: Sequence[str], reported: Set[str], tracking: bool) -> frozenset[str]:
    """The live sources (in the order they joined) the assembler waits for: those that
    have sent data, and, before the reference (``tracking`` False), the first MAX_UNHEARD
    silent ones too (a sensor that missed the first world time must not be left out of
    the reference).

    A token costs nothing to declare: waiting for every silent one would hold each world
    time back until the window releases it (1,000 fake tokens: p95 latency 34 -> 624 ms).
    """
    heard = frozenset(s for s in live if s in reported)
    if tracking:
        return heard
    return heard | frozenset([s for s in live if s not in reported][:MAX_UNHEARD])


def message_budgets(messages: float = MESSAGES_PER_S, nbytes: float = BYTES_PER_S) -> SourceBudgets:
    """The budgets of the sensors' samples, by key: messages and bytes."""
    return SourceBudgets(
        Budget.per_second(messages, BURST_S),
        Budget.per_second(nbytes, BURST_S),
        what="bytes",
        max_sources=MAX_SOURCES,
    )


def query_budgets(
    queries: float = QUERIES_PER_S, points: float = QUERY_POINTS_PER_S
) -> SourceBudgets:
    """The budgets of the queries: queries and points to label."""
    return SourceBudgets(
        Budget.per_second(queries, BURST_S),
        Budget(points, max(points * BURST_S, MAX_QUERY_POINTS)),
        what="points",
        max_sources=MAX_SOURCES,
    )


def add_limit_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("limits (per sender, against floods)")
    group.add_argument(
        "--max-messages", type=float, default=MESSAGES_PER_S, metavar="N",
        help=f"messages a second from one sensor key (default {MESSAGES_PER_S:g})",
    )  # fmt: skip
    group.add_argument(
        "--max-bytes", type=float, default=BYTES_PER_S, metavar="N",
        help=f"bytes a second from one sensor key (default {BYTES_PER_S:g})",
    )  # fmt: skip
    group.add_argument(
        "--max-query-points", type=float, default=QUERY_POINTS_PER_S, metavar="N",
        help=f"query points labelled a second (default {QUERY_POINTS_PER_S:g})",
    )  # fmt: skip


def limits_from_args(args: argparse.Namespace) -> tuple[SourceBudgets, SourceBudgets]:
    """(message budgets, query budgets) from the flags; ValueError naming a bad one."""
    for flag in ("max_messages", "max_bytes", "max_query_points"):
        value = getattr(args, flag)
        if not value > 0:
            raise ValueError(f"--{flag.replace('_', '-')} must be positive, got {value}")
    return (
        message_budgets(args.max_messages, args.max_bytes),
        query_budgets(points=args.max_query_points),
    )


QUERY_NICE = 10
"""How much lower the query worker's priority is: labelling many points must not take the
CPU from the estimator (measured: a 100k-point query, 0.6-2 s here, raised the p95)."""
QUERY_POINT_BYTES = 16
"""Bytes of one query point on the wire (two float64): a query's size bounds its points."""
QUERIERS = "queries"
"""The one budget key of queries: a zenoh query does not say who sent it."""
