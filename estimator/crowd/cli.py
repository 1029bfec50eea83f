"""`swarm crowd`: coherent sets and regions of a recorded pedestrian sequence.

    swarm crowd --data ../shared/data/eth_biwi/hotel --out results/crowd_hotel.json \\
        --figure docs/crowd_hotel.png

Reads a sequence folder in the ETH/BIWI format (swarm.wire.pedestrians), runs the protocol of
estimator.crowd on its single window (by default the paper's 51 steps of 4.8 s from the
start), infers the regions (estimator.regions), scores the sets against the dataset's
``groups.txt``, and then (unless ``--no-online``) runs the online estimate with
forgetting over the whole sequence. Writes the JSON (below) and optionally a figure of
the scene from above: the window's trajectories coloured by set, the regions drawn and
labelled; beside it the online estimate over time.

JSON: ``pedestrians`` (tracked in the window), ``steps`` (bins of the window),
``snapshots`` (non-empty bins absorbed), ``sets`` (label, kind, members, polygon, and
the motion figures of the kind), ``groups_together`` and ``groups_together_chance``
(the mean over ``--chance-draws`` seeded draws of random sets of the same sizes),
``groups`` (the groups considered and skipped, the draws' spread, the exact expectation,
the p-value), ``eigenvalues``, ``window``, ``sequence``, ``online`` and ``settings``
(every parameter used).

Exit code 0 on success, 1 when the data cannot be read or the window tracks too few
pedestrians (the error names the file, line and column, or what was missing).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from estimator.crowd import (
    AGGREGATES,
    FILLS,
    CrowdEstimate,
    CrowdFit,
    CrowdSettings,
    GroupAgreement,
    fit_window,
    group_agreement,
    online_estimates,
    scene_hull,
    sequence_window,
)
from estimator.crowd.regions import KINDS, Region, distance_to_polygon, infer_regions
from estimator.solvers import SOLVERS

log = logging.getLogger(__name__)

KIND_COLOURS = {"entry": "tab:green", "exit": "tab:red", "waiting": "tab:blue", "other": "0.5"}
SET_COLOURS = ("tab:orange", "tab:purple", "tab:cyan", "tab:olive", "tab:pink", "tab:brown")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, metavar="DIR", help="sequence folder")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.json")
    parser.add_argument("--figure", type=Path, metavar="FILE.png")
    parser.add_argument("--fps", type=float, help="video frame rate (default: info.txt's, else 25)")
    add_protocol_arguments(parser, single_window=True)


def add_protocol_arguments(parser: argparse.ArgumentParser, *, single_window: bool) -> None:
    """The protocol's options (estimator.crowd.CrowdSettings), shared by ``swarm crowd``
    and the live service; ``single_window`` adds those of the recorded window (its
    length and start, the online pass, the chance baseline)."""
    d = CrowdSettings()
    p = parser.add_argument_group("protocol")
    if single_window:
        p.add_argument("--steps", type=int, default=d.steps, help=f"bins in the window ({d.steps})")
    p.add_argument(
        "--stride", type=int, default=d.stride, help=f"annotation steps per bin ({d.stride})"
    )
    if single_window:
        p.add_argument(
            "--start",
            type=int,
            default=d.start,
            help="first annotation step of the window, a multiple of --stride (0)",
        )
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
        f"missing (NaN) for the estimator ({d.fill})",
    )
    p.add_argument("--min-seen", type=int, default=d.min_seen, help="bins a pedestrian needs (1)")
    e = parser.add_argument_group("estimator")
    e.add_argument("--n-sets", type=int, default=d.n_sets, help=f"({d.n_sets})")
    e.add_argument(
        "--n-eigenvectors", type=int, default=d.n_eigenvectors, help=f"({d.n_eigenvectors})"
    )
    e.add_argument("--degree", type=int, default=d.degree, help="polynomial kernel degree (2)")
    e.add_argument("--coef0", type=float, default=d.coef0, help="polynomial kernel offset (1)")
    e.add_argument("--eps", type=float, default=d.eps, help=f"regulariser ({d.eps:g})")
    e.add_argument("--no-scale-eps", action="store_true", help="eps, not n * eps")
    e.add_argument("--centre-gram", action="store_true", help="centre the Gram matrices")
    e.add_argument(
        "--no-centre-coordinates", action="store_true", help="keep the data's own origin"
    )
    e.add_argument("--solver", choices=SOLVERS, default=d.solver, help=f"({d.solver})")
    e.add_argument(
        "--n-features", type=int, default=d.n_features, help=f"Nystrom landmarks ({d.n_features})"
    )
    e.add_argument("--seed", type=int, default=d.seed, help="estimator and chance seed (0)")
    o = parser.add_argument_group("online")
    o.add_argument("--window", type=int, default=d.window, help=f"bins kept ({d.window})")
    o.add_argument("--decay", type=float, default=d.decay, help="weight decay per bin (1)")
    if single_window:
        o.add_argument("--no-online", action="store_true", help="the single window only")
    k = parser.add_argument_group("regions")
    k.add_argument("--wait-speed", type=float, default=d.wait_speed, help="m/s (0.3)")
    k.add_argument("--edge", type=float, default=d.edge, help="metres from the boundary (1)")
    k.add_argument("--majority", type=float, default=d.majority, help="(0.5)")
    if single_window:
        parser.add_argument(
            "--chance-draws",
            type=int,
            default=d.chance_draws,
            help=f"random sets drawn for the chance baseline ({d.chance_draws})",
        )


def settings_from_args(args: argparse.Namespace) -> CrowdSettings:
    """The CrowdSettings of parsed protocol options (add_protocol_arguments); options of
    the single window that were not offered keep their defaults."""
    d = CrowdSettings()
    return CrowdSettings(
        steps=getattr(args, "steps", d.steps),
        stride=args.stride,
        start=getattr(args, "start", d.start),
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
        wait_speed=args.wait_speed,
        edge=args.edge,
        majority=args.majority,
        chance_draws=getattr(args, "chance_draws", d.chance_draws),
    )


# --------------------------------------------------------------------------------------
# The analysis, pure.


def analyse(sequence, settings: CrowdSettings, *, online: bool = True) -> dict[str, Any]:
    """Everything ``swarm crowd`` writes, as a JSON-ready dict (plus private keys holding
    the fit and the online estimates, for the figure: ``_fit``, ``_online``)."""
    window = sequence_window(sequence, settings)
    fit = fit_window(window, settings)
    if fit is None:
        raise ValueError(
            f"the window tracks {window.ids.size} pedestrians, fewer than the "
            f"{max(settings.n_sets, settings.n_eigenvectors)} sets/eigenvectors asked for"
        )
    scene = scene_hull(sequence.positions[sequence.times < window.end_t])
    regions = infer_regions(fit, scene, settings)
    rng = np.random.default_rng(settings.seed)
    groups = group_agreement(fit.ids, fit.labels, sequence.groups, rng, settings.chance_draws)
    out: dict[str, Any] = {
        "data": sequence.name,
        "pedestrians": fit.n_pedestrians,
        "steps": int(window.n_steps),
        "snapshots": fit.n_snapshots,
        "sets": [r.to_dict() for r in regions],
        "groups_together": groups.fraction,
        "groups_together_chance": groups.chance_mean,
        "groups": groups.to_dict(),
        "eigenvalues": [float(v) for v in fit.eigenvalues],
        "window": {
            "start_s": window.start_t,
            "end_s": window.end_t,
            "bin_seconds": window.bin_seconds,
            "pedestrians_seen": int(window.ids.size),
            "seen_in_two_or_more_bins": int((window.seen.sum(axis=0) >= 2).sum()),
            "centre": [float(c) for c in fit.centre],
        },
        "sequence": _sequence_dict(sequence, settings),
        "settings": {**settings.to_dict(), "kernel": "polynomial", "fps": sequence.fps},
        "_fit": fit,
        "_regions": regions,
        "_scene": scene,
    }
    if online:
        estimates = online_estimates(sequence, settings)
        out["online"] = _online_dict(estimates, sequence.groups, settings)
        out["_online"] = estimates
    return out


def _sequence_dict(sequence, settings: CrowdSettings) -> dict[str, Any]:
    speeds, firsts = [], []
    for pid in sequence.pedestrians.tolist():
        t, xy = sequence.trajectory(pid)
        firsts.append(xy[0])
        if t.size >= 2:
            speeds.append(
                float(np.median(np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)))
            )
    speeds = np.array(speeds)
    edge = distance_to_polygon(np.array(firsts), scene_hull(sequence.positions))
    quantiles = (10, 25, 50, 75, 90)
    return {
        "rows": sequence.n_rows,
        "pedestrians": int(sequence.pedestrians.size),
        "annotated_frames": int(sequence.annotated_steps.size),
        "frame_step": sequence.frame_step,
        "fps": sequence.fps,
        "dt": sequence.dt,
        "duration_s": float(sequence.times[-1]),
        "groups": len(sequence.groups),
        "homography": sequence.homography is not None,
        "pedestrian_speed_m_s": {
            "what": "each pedestrian's median speed between consecutive observations",
            "pedestrians": int(speeds.size),
            **{f"p{q}": float(np.percentile(speeds, q)) for q in quantiles},
            "at_most_wait_speed": int((speeds <= settings.wait_speed).sum()),
            "histogram_0.1_m_s": np.histogram(speeds, bins=np.arange(0.0, 2.6, 0.1))[0].tolist(),
        },
        "first_position_edge_m": {
            "what": "distance of each pedestrian's first position to the scene's hull",
            **{f"p{q}": float(np.percentile(edge, q)) for q in quantiles},
            "within_edge": int((edge <= settings.edge).sum()),
        },
    }


def _online_dict(estimates: list[CrowdEstimate], groups, settings: CrowdSettings) -> dict:
    rows = []
    present: Counter[str] = Counter()
    together, chance = [], []
    for est in estimates:
        agreement = group_agreement(
            est.fit.ids, est.fit.labels, groups, np.random.default_rng(settings.seed), 1
        )
        kinds = [r.kind for r in est.regions]
        present.update(set(kinds))
        if agreement.fraction is not None:
            together.append(agreement.fraction)
            chance.append(agreement.chance_exact)
        rows.append(
            {
                "bin": est.bin,
                "t": est.t,
                "pedestrians": est.fit.n_pedestrians,
                "labels": [r.label for r in est.regions],
                "kinds": kinds,
                "sizes": [len(r.members) for r in est.regions],
                "polygons": [[list(p) for p in r.polygon] for r in est.regions],
                "groups_considered": agreement.considered,
                "groups_together": agreement.fraction,
                "groups_together_chance": agreement.chance_exact,
            }
        )
    return {
        "estimates": len(estimates),
        "window_bins": settings.window,
        "decay": settings.decay,
        "estimates_with_kind": {k: present.get(k, 0) for k in KINDS},
        "mean_groups_together": float(np.mean(together)) if together else None,
        "mean_groups_together_chance": float(np.mean(chance)) if chance else None,
        "estimates_scored_on_groups": len(together),
        "series": rows,
    }


# --------------------------------------------------------------------------------------
# The figure.


def draw_figure(result: dict[str, Any], sequence, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fit: CrowdFit = result["_fit"]
    regions: list[Region] = result["_regions"]
    online = result.get("_online")
    fig = plt.figure(figsize=(11, 8.5), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.25))
    ax = fig.add_subplot(grid[:, 0])
    _draw_scene(ax, fit, regions, result["_scene"], sequence)
    if online:
        axes = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
        _draw_online(*axes, online, result["online"]["series"])
    else:
        fig.add_subplot(grid[:, 1]).axis("off")
    w = result["window"]
    fig.suptitle(
        f"{result['data']}: {result['pedestrians']} pedestrians over {result['steps']} steps "
        f"of {w['bin_seconds']:g} s (t = {w['start_s']:g}-{w['end_s']:g} s); groups together "
        f"{_pct(result['groups_together'])} (chance {_pct(result['groups_together_chance'])})",
        fontsize=10,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.0f}%"


def _draw_scene(ax, fit: CrowdFit, regions: list[Region], scene, sequence) -> None:
    from matplotlib.patches import Polygon

    window = fit.window
    lo, hi = window.start_t, window.end_t
    colour = {}
    for r in regions:
        colour[r.label] = SET_COLOURS[r.label % len(SET_COLOURS)]
    in_window = (sequence.times >= lo) & (sequence.times < hi)
    for pid, label in zip(fit.ids.tolist(), fit.labels.tolist(), strict=True):
        rows = np.flatnonzero(in_window & (sequence.ids == pid))
        xy = sequence.positions[rows]
        ax.plot(xy[:, 0], xy[:, 1], color=colour[label], lw=0.7, alpha=0.8)
    ax.scatter(
        fit.reference[:, 0],
        fit.reference[:, 1],
        c=[colour[label] for label in fit.labels.tolist()],
        s=12,
        edgecolors="k",
        linewidths=0.3,
        zorder=3,
        label="first position in the window",
    )
    if len(scene) >= 3:
        ax.add_patch(Polygon(scene, closed=True, fill=False, ls=":", ec="0.4", lw=0.8))
    for r in regions:
        poly = np.asarray(r.polygon)
        c = colour[r.label]
        if poly.shape[0] >= 3:
            ax.add_patch(Polygon(poly, closed=True, fc=c, ec="none", alpha=0.15))
            ax.add_patch(Polygon(poly, closed=True, fill=False, ec=c, lw=2.0))
        centre = poly.mean(axis=0)
        ax.annotate(
            f"set {r.label}: {r.kind.upper()}\n{len(r.members)} people",
            centre,
            ha="center",
            va="center",
            fontsize=8,
            weight="bold",
            color="k",
            bbox={"boxstyle": "round", "fc": "white", "ec": c, "lw": 1.5, "alpha": 0.9},
            zorder=5,
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        "trajectories in the window and regions (hull of the first positions), by set; "
        "dotted: the scene",
        fontsize=8,
    )
    ax.legend(loc="lower left", fontsize=7)
    ax.grid(alpha=0.3)


def _draw_online(ax_kinds, ax_groups, estimates: list[CrowdEstimate], series) -> None:
    t = np.array([e.t for e in estimates])
    for kind in KINDS:
        counts = [sum(len(r.members) for r in e.regions if r.kind == kind) for e in estimates]
        ax_kinds.plot(t, counts, color=KIND_COLOURS[kind], label=kind, lw=1.2)
    ax_kinds.set_ylabel("pedestrians in sets of each kind")
    ax_kinds.set_title("online estimate (sliding window), after every bin", fontsize=9)
    ax_kinds.legend(fontsize=7, ncol=4)
    ax_kinds.grid(alpha=0.3)
    ax_groups.set_xlabel("t (s), end of the window")
    ax_groups.set_ylabel("groups in one set")
    ax_groups.grid(alpha=0.3)
    ax_groups.set_ylim(-0.05, 1.05)
    scored = [row for row in series if row["groups_together"] is not None]
    t = [row["t"] for row in scored]
    ax_groups.plot(t, [r["groups_together"] for r in scored], "k", lw=1.2, label="coherent sets")
    ax_groups.plot(
        t,
        [r["groups_together_chance"] for r in scored],
        color="0.5",
        lw=1.0,
        ls="--",
        label="random sets of the same sizes (expectation)",
    )
    ax_groups.legend(fontsize=7)


# --------------------------------------------------------------------------------------
# The command.


def run(args: argparse.Namespace) -> int:
    from swarm.wire.pedestrians import load_sequence

    try:
        settings = settings_from_args(args)
        sequence = load_sequence(args.data, fps=args.fps)
        log.info(
            "%s: %d rows, %d pedestrians, %d annotated frames, dt %g s, %d groups",
            sequence.name,
            sequence.n_rows,
            sequence.pedestrians.size,
            sequence.annotated_steps.size,
            sequence.dt,
            len(sequence.groups),
        )
        result = analyse(sequence, settings, online=not args.no_online)
    except (ValueError, OSError) as exc:
        log.error("%s", exc)
        return 1
    public = {k: v for k, v in result.items() if not k.startswith("_")}
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(json.dumps(public, indent=1, default=_json_default) + "\n")
        os.replace(tmp, args.out)
        if args.figure is not None:
            draw_figure(result, sequence, args.figure)
    except OSError as exc:
        log.error("cannot write: %s", exc)
        return 1
    _log_summary(public)
    return 0


def _log_summary(result: dict[str, Any]) -> None:
    kinds = ", ".join(f"set {s['label']} {s['kind']} ({s['size']})" for s in result["sets"])
    log.info(
        "%d pedestrians over %d steps: %s; groups together %s of %d (chance %s)",
        result["pedestrians"],
        result["steps"],
        kinds,
        _fmt(result["groups_together"]),
        result["groups"]["considered"],
        _fmt(result["groups_together_chance"]),
    )
    online = result.get("online")
    if online:
        log.info(
            "online: %d estimates, kinds present in %s; mean groups together %s (chance %s)",
            online["estimates"],
            online["estimates_with_kind"],
            _fmt(online["mean_groups_together"]),
            _fmt(online["mean_groups_together_chance"]),
        )


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, GroupAgreement):
        return value.to_dict()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
