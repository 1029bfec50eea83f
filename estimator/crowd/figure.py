"""The figure of ``swarm crowd``: the scene from above with the window's trajectories and
regions by set, and the online estimate over time beside it."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from estimator.crowd import CrowdEstimate, CrowdFit
from estimator.crowd.regions import KINDS, Region
from swarm.wire.colours import set_colour

# Kinds are not sets: drawn in black and greys with their own line styles, so the set
# palette (swarm.wire.colours, the same in every figure) means sets alone.
KIND_STYLES = {
    "entry": ("black", "-"),
    "exit": ("black", "--"),
    "waiting": ("0.45", "-"),
    "other": ("0.65", ":"),
}


def draw_figure(result: dict[str, Any], sequence, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fit: CrowdFit = result["_fit"]
    regions: list[Region] = result["_regions"]
    online = result.get("_online")
    # The scene alone when there is no online estimate to show beside it.
    fig = plt.figure(figsize=(11, 8.5) if online else (7.5, 9.5), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.25)) if online else fig.add_gridspec(1, 1)
    ax = fig.add_subplot(grid[:, 0])
    _draw_scene(ax, fit, regions, result["_scene"], sequence)
    if online:
        axes = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
        _draw_online(*axes, online, result["online"]["series"])
    w = result["window"]
    title = (
        f"{result['data']} ({result['protocol']['name']} protocol): {result['pedestrians']} "
        f"pedestrians over {result['steps']} steps of {w['bin_seconds']:g} s (t = "
        f"{w['start_s']:g}-{w['end_s']:g} s); groups together "
        f"{_pct(result['groups_together'])} (chance {_pct(result['groups_together_chance'])})"
    )
    near = result.get("kinds_vs_destinations")
    if near is not None:
        title += (
            f"\nmembers ending within {near['near_m']:.2g} m of a destination: exit sets "
            f"{_pct(near['exit']['fraction'])} (chance {_pct(near['exit']['chance'])}); away, "
            f"waiting sets {_pct(near['waiting']['fraction'])} "
            f"(chance {_pct(near['waiting']['chance'])})"
        )
    width = 120 if online else 75  # characters that fit across the canvas at fontsize 10
    fig.suptitle("\n".join(textwrap.fill(line, width) for line in title.split("\n")), fontsize=10)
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
        colour[r.label] = set_colour(r.label)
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
        tone, style = KIND_STYLES[kind]
        ax_kinds.plot(t, counts, style, color=tone, label=kind, lw=1.2)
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
