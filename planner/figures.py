"""The Fig. 9-like picture of the tank: coherent sets, each boat's track, start, goal and
waypoints. Used by ``swarm navigate --figure`` and by ``swarm up`` for the tank scenario.

Sets take their colours from swarm.wire.colours (as in every figure) with a key on the
canvas; the boats are drawn in black and greys with their own line styles, so no boat can
be mistaken for a set."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarm.wire.colours import set_colour, set_rgb

__all__ = ["COLOURS", "BoatPath", "draw_missions"]

# (colour, line style) of each planner's track: no colour of the set palette.
COLOURS = {"coherent": "black", "unaware": "0.35", "oracle": "0.6"}
STYLES = {"coherent": "-", "unaware": "--", "oracle": "-."}


@dataclass(frozen=True)
class BoatPath:
    """What one boat flew: its planner, the legend text, its track and waypoints (k, 2)."""

    planner: str
    label: str
    track: np.ndarray
    waypoints: np.ndarray


def draw_missions(
    path: str | Path,
    *,
    bounds: tuple[tuple[float, float], tuple[float, float]],
    sets_xy: np.ndarray,
    sets_labels: np.ndarray,
    boats: Sequence[BoatPath],
    start: tuple[float, float],
    goal: tuple[float, float],
    title: str,
    sets_time: float | None = None,
) -> None:
    """Write the PNG: particles at their reference positions coloured by coherent set (the
    sets of ``sets_time``), under every boat's track (its waypoints as crosses), the start
    and the goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (xmin, xmax), (ymin, ymax) = bounds
    fig, ax = plt.subplots(figsize=(9, 6.4))
    labels = np.asarray(sets_labels)
    ax.scatter(*np.asarray(sets_xy).T, c=set_rgb(labels) / 255.0, s=7, alpha=0.55, linewidths=0)
    for boat in boats:
        colour = COLOURS.get(boat.planner, "0.2")
        style = STYLES.get(boat.planner, ":")
        if len(boat.track):
            ax.plot(*np.asarray(boat.track).T, style, color=colour, lw=1.8, label=boat.label)
        if len(boat.waypoints):
            ax.plot(*np.asarray(boat.waypoints).T, "x", color=colour, ms=8, mew=2)
    ax.plot(*start, "ko", ms=9, label="start")
    ax.plot(*goal, "k*", ms=14, label="goal")
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    when = "" if sets_time is None else f" (sets of t = {sets_time:g} s)"
    ax.set_title(f"{title}\nparticles at their reference positions, coloured by set{when}")
    from matplotlib.lines import Line2D

    key = [
        Line2D([], [], ls="", marker="o", ms=6, color=set_colour(k), label=f"set {k}")
        for k in sorted(int(k) for k in np.unique(labels) if k >= 0)
    ]
    handles, _ = ax.get_legend_handles_labels()
    # On the canvas, in the middle of the gyre: the missions go around it, not through it.
    ax.legend(handles=handles + key, loc="center", ncol=2, fontsize=7, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
