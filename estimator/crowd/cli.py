"""`swarm crowd`: coherent sets and regions of a recorded crowd.

    swarm crowd --data data/eth_biwi/hotel --out results/crowd_hotel.json \\
        --figure results/crowd_hotel.png

``--data`` is any recording swarm.wire.tracks reads (an ETH/BIWI folder, a ``frame id x
y`` file, a CSV with ``t,id,x,y``); ``--protocol auto`` (the default) fits the protocol to
the recording, ``paper`` is the paper's reading of hotel (estimator.crowd.protocol). The
JSON (estimator.crowd.report) and the figure (estimator.crowd.figure) are written; a short
summary is logged. Exit code 0 on success, 1 when the data cannot be read or the window
tracks too few pedestrians (the error names the file, line and column, or what was
missing), 2 for bad options.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from estimator.crowd import AGGREGATES, FILLS, CrowdSettings
from estimator.crowd.figure import draw_figure
from estimator.crowd.protocol import PROTOCOLS, choose
from estimator.crowd.report import analyse
from estimator.solvers import SOLVERS
from swarm.wire.jsonio import write_json
from swarm.wire.tracks import add_timing_arguments, load_tracks

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", type=Path, required=True, metavar="PATH", help="a recording: file or folder"
    )
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.json")
    parser.add_argument("--figure", type=Path, metavar="FILE.png")
    add_timing_arguments(parser)
    parser.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="auto",
        help="auto: bins, window, speeds and edge from the recording; paper: the paper's "
        "reading of hotel (51 steps of 12 annotation steps from the start). Options given "
        "explicitly win over either (default: auto)",
    )
    add_protocol_arguments(parser, single_window=True)


def add_protocol_arguments(parser: argparse.ArgumentParser, *, single_window: bool) -> None:
    """The protocol's options (estimator.crowd.CrowdSettings), shared by ``swarm crowd``
    and the live service; ``single_window`` adds those of the recorded window (its
    length and start, the online pass, the chance baseline)."""
    d = CrowdSettings()
    p = parser.add_argument_group("protocol")

    def chosen(default: object) -> object:
        """A recorded window's protocol chooses these (None: not given); live, the default."""
        return None if single_window else default

    if single_window:
        p.add_argument("--steps", type=int, help="bins in the window")
    p.add_argument(
        "--stride", type=int, default=chosen(d.stride),
        help=f"annotation steps per bin (paper: {d.stride})",
    )  # fmt: skip
    if single_window:
        p.add_argument(
            "--start", type=int,
            help="first annotation step of the window, a multiple of --stride (paper: 0)",
        )  # fmt: skip
    p.add_argument(
        "--aggregate",
        choices=AGGREGATES,
        default=d.aggregate,
        help="a bin's position: the mean of its observations, or its first instant only "
        f"({d.aggregate})",
    )
    p.add_argument(
        "--fill",
        choices=FILLS,
        default=d.fill,
        help="outside its track a pedestrian is held at its first/last position, or "
        "missing (NaN) for the estimator",
    )
    p.add_argument("--min-seen", type=int, default=d.min_seen, help="bins a pedestrian needs")
    e = parser.add_argument_group("estimator")
    e.add_argument("--n-sets", type=int, default=d.n_sets, help="n sets")
    e.add_argument("--n-eigenvectors", type=int, default=d.n_eigenvectors, help="n eigenvectors")
    e.add_argument("--degree", type=int, default=d.degree, help="polynomial kernel degree")
    e.add_argument("--coef0", type=float, default=d.coef0, help="polynomial kernel offset")
    e.add_argument("--eps", type=float, default=d.eps, help="regulariser")
    e.add_argument("--no-scale-eps", action="store_true", help="eps, not n * eps")
    e.add_argument("--centre-gram", action="store_true", help="centre the Gram matrices")
    e.add_argument(
        "--no-centre-coordinates", action="store_true", help="keep the data's own origin"
    )
    e.add_argument("--solver", choices=SOLVERS, default=d.solver, help="solver")
    e.add_argument("--n-features", type=int, default=d.n_features, help="Nystrom landmarks")
    e.add_argument("--seed", type=int, default=d.seed, help="estimator and chance seed")
    o = parser.add_argument_group("online")
    o.add_argument("--window", type=int, default=d.window, help="bins kept")
    o.add_argument("--decay", type=float, default=d.decay, help="weight decay per bin")
    if single_window:
        o.add_argument("--no-online", action="store_true", help="the single window only")
    k = parser.add_argument_group("regions")
    k.add_argument(
        "--wait-speed", type=float, default=chosen(d.wait_speed),
        help=f"m/s (paper: {d.wait_speed:g})",
    )  # fmt: skip
    k.add_argument(
        "--edge", type=float, default=chosen(d.edge),
        help=f"metres from the scene's boundary (paper: {d.edge:g})",
    )  # fmt: skip
    k.add_argument(
        "--majority",
        type=float,
        default=d.majority,
        help="fraction of a set's members waiting, entering or exiting that sets its kind",
    )
    if single_window:
        parser.add_argument(
            "--chance-draws",
            type=int,
            default=d.chance_draws,
            help="random sets drawn for the chance baseline",
        )


CHOSEN = ("steps", "stride", "start", "wait_speed", "edge")
"""The options a protocol chooses in a recorded window (estimator.crowd.protocol)."""


def fixed_fields(args: argparse.Namespace) -> frozenset[str]:
    """The chosen options that were given explicitly (kept whatever the protocol)."""
    return frozenset(name for name in CHOSEN if getattr(args, name, None) is not None)


def settings_from_args(args: argparse.Namespace) -> CrowdSettings:
    """The CrowdSettings of parsed protocol options (add_protocol_arguments); options not
    given or not offered keep CrowdSettings' defaults (the paper's)."""
    d = CrowdSettings()

    def value(name: str) -> Any:
        given = getattr(args, name, None)
        return getattr(d, name) if given is None else given

    return CrowdSettings(
        steps=value("steps"),
        stride=value("stride"),
        start=value("start"),
        aggregate=args.aggregate,
        fill=args.fill,
        min_seen=args.min_seen,
        n_sets=args.n_sets,
        n_eigenvectors=args.n_eigenvectors,
        degree=args.degree,
        coef0=args.coef0,
        eps=args.eps,
        scale_eps=not args.no_scale_eps,
        centre_gram=args.centre_gram,
        centre_coordinates=not args.no_centre_coordinates,
        solver=args.solver,
        n_features=args.n_features,
        seed=args.seed,
        window=args.window,
        decay=args.decay,
        wait_speed=value("wait_speed"),
        edge=value("edge"),
        majority=args.majority,
        chance_draws=getattr(args, "chance_draws", d.chance_draws),
    )


# --------------------------------------------------------------------------------------
# The command.


def run(args: argparse.Namespace) -> int:
    try:
        base = settings_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    try:
        tracks = load_tracks(args.data, fps=args.fps, dt=args.dt)
        choice = choose(tracks, base, args.protocol, fixed_fields(args))
        for name, why in choice.derived.items():
            log.info("protocol %s: %s = %s (%s)", choice.name, name, why["value"], why["why"])
        result = analyse(tracks, choice, online=not args.no_online)
    except (ValueError, OSError) as exc:  # TrackFormatError is a ValueError
        log.error("%s", exc)
        return 1
    public = {k: v for k, v in result.items() if not k.startswith("_")}
    try:
        write_json(args.out, public, indent=1)
        if args.figure is not None:
            draw_figure(result, tracks, args.figure)
    except OSError as exc:
        log.error("cannot write: %s", exc)
        return 1
    sys.stdout.write("\n".join(summary_lines(public, args)) + "\n")
    return 0


def summary_lines(result: dict[str, Any], args: argparse.Namespace) -> list[str]:
    """A few lines for people (stdout); everything else is in the JSON."""
    timing = result["timing"]
    lines = [f"{result['data']}: {timing['how']}; {len(result['warnings'])} warnings"]
    kinds = ", ".join(f"set {s['label']} {s['kind']} ({s['size']})" for s in result["sets"])
    w = result["window"]
    lines.append(
        f"{result['pedestrians']} pedestrians over {result['steps']} steps of "
        f"{w['bin_seconds']:g} s (t = {w['start_s']:g}-{w['end_s']:g} s): {kinds}"
    )
    lines.append(
        f"groups together {_fmt(result['groups_together'])} of "
        f"{result['groups']['considered']} (chance {_fmt(result['groups_together_chance'])})"
    )
    near = result.get("kinds_vs_destinations")
    if near is not None:
        lines.append(
            f"ending near a destination (within {near['near_m']:.2g} m): exit members "
            f"{_fmt(near['exit']['fraction'])} (chance {_fmt(near['exit']['chance'])}), "
            f"waiting members away {_fmt(near['waiting']['fraction'])} "
            f"(chance {_fmt(near['waiting']['chance'])})"
        )
    online = result.get("online")
    if online:
        present = ", ".join(f"{kind} {n}" for kind, n in online["estimates_with_kind"].items())
        lines.append(
            f"online: {online['estimates']} estimates, with each kind: {present}; mean groups "
            f"together {_fmt(online['mean_groups_together'])} "
            f"(chance {_fmt(online['mean_groups_together_chance'])})"
        )
    lines.append(f"wrote {args.out}")
    if args.figure is not None:
        lines.append(f"wrote {args.figure}")
    return lines


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"
