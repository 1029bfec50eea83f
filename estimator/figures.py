"""Figures of coherent sets: particles at their reference positions, coloured by set.

Every set is drawn in its colour of swarm.wire.colours (the same in every figure and in
the live view) with a key on the canvas; axes carry their units and titles the time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from swarm.wire.colours import set_colour, set_rgb

from .clustering import label_mapping

# A field of view: (xmin, xmax, ymin, ymax), as observers and scenarios write it.
Rectangle = tuple[float, float, float, float]


def colours_matched_to(labels: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Renumber ``labels`` after the truth sets they overlap most, so that the same colour
    means the same set in every panel."""
    n_sets = int(max(labels.max(), truth.max())) + 1
    return label_mapping(labels, truth, n_sets)[labels]


def scatter_sets(
    ax,
    positions: np.ndarray,
    labels: np.ndarray,
    title: str,
    n_sets: int,
    units: str | None = None,
    key: bool = True,
) -> None:
    """Particles coloured by set (swarm.wire.colours), axes in ``units``, a key of the sets."""
    del n_sets  # the palette fixes each set's colour, whatever the number of sets
    ax.scatter(
        positions[:, 0],
        positions[:, 1],
        c=set_rgb(labels) / 255.0,
        s=0.5 if positions.shape[0] > 5000 else 2,
        rasterized=True,
        linewidths=0,
    )
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    suffix = f" ({units})" if units else ""
    ax.set_xlabel(f"x{suffix}", fontsize=8)
    ax.set_ylabel(f"y{suffix}", fontsize=8)
    if key:
        add_set_key(ax, labels)


def add_set_key(ax, labels: np.ndarray, **legend: object) -> None:
    """A legend on the canvas with one entry per set present, in its colour."""
    from matplotlib.lines import Line2D

    present = sorted(int(k) for k in np.unique(labels) if k >= 0)
    handles = [
        Line2D([], [], ls="", marker="o", ms=5, color=set_colour(k), label=f"set {k}")
        for k in present
    ]
    options = {"fontsize": 6, "loc": "upper right", "framealpha": 0.8, "ncol": min(len(handles), 5)}
    options.update(legend)
    ax.add_artist(ax.legend(handles=handles, **options))


def draw_fields_of_view(ax, fields: Sequence[Rectangle]) -> None:
    """Each observer's field of view as a dashed outline (what the fusion could see)."""
    from matplotlib.patches import Rectangle as Box

    for i, (x0, x1, y0, y1) in enumerate(fields):
        ax.add_patch(
            Box((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", lw=0.9, ec="black",
                label="fields of view" if i == 0 else None)
        )  # fmt: skip


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def sets_beside_truth_figure(
    positions: np.ndarray,
    labels: np.ndarray,
    truth: np.ndarray,
    ari: float,
    path: Path,
    *,
    t: float | None = None,
    units: str | None = None,
    fields_of_view: Sequence[Rectangle] = (),
) -> None:
    """The fusion's final coherent sets (of time ``t``) beside the sets computed offline
    from the full truth, at the particles' reference positions, coloured alike, with the
    observers' fields of view."""
    plt = _pyplot()
    n_sets = int(max(labels.max(), truth.max())) + 1
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), squeeze=False, layout="constrained")
    at = "" if t is None else f" at t = {t:g}"
    # The truth is renumbered after the fusion's sets, not the other way round: the fusion's
    # set k keeps its own colour here, as in every figure and the live view that show it.
    scatter_sets(
        axes[0, 0],
        positions,
        labels,
        f"fusion service{at} (live, noisy partial views): ARI {ari:.3f}",
        n_sets,
        units,
    )
    if fields_of_view:
        draw_fields_of_view(axes[0, 0], fields_of_view)
        axes[0, 0].legend(fontsize=6, loc="lower right", framealpha=0.8)
    scatter_sets(
        axes[0, 1],
        positions,
        colours_matched_to(truth, labels),
        f"offline{at}, from the world's full truth",
        n_sets,
        units,
        key=False,  # one key per figure: the colours are the same in both panels
    )
    fig.suptitle("particles at their reference positions (t = 0), coloured by set", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


# The truth drawn beside the main one, and the truths whose ARI curves the figure shows.
SECOND_TRUTH = "transfer_time_averaged"
CURVE_STYLES = {"online": "-", "offline": "--"}


def table1_figure(
    results: dict,
    path: Path,
    *,
    flow_titles: Mapping[str, str] | None = None,
    truth_titles: Mapping[str, str] | None = None,
    units: Mapping[str, tuple[str, str]] | None = None,
) -> None:
    """Like the paper's Fig. 7: per flow, the main truth and the transfer-operator truth, the
    offline and the online sets late in the run, and the ARI of both over time against both
    truths. ``*_titles`` give the readable names of flows and truths; ``units`` maps a flow
    to its (length, time) units."""
    plt = _pyplot()
    flow_titles, truth_titles, units = flow_titles or {}, truth_titles or {}, units or {}
    fig, axes = plt.subplots(
        len(results),
        5,
        figsize=(19, 3.4 * len(results)),
        squeeze=False,
        gridspec_kw={"width_ratios": [1, 1, 1, 1, 0.8]},
        layout="constrained",
    )
    for row, (name, (case, result)) in zip(axes, results.items(), strict=False):
        flow = flow_titles.get(name, name)
        length, time_unit = units.get(name, ("", ""))
        positions = result.reference
        main = result.truth
        scatter_sets(
            row[0],
            positions,
            main,
            f"{flow}: truth, {truth_titles.get(result.main_truth, result.main_truth)}",
            case.n_sets,
            length,
        )
        second = SECOND_TRUTH if SECOND_TRUTH != result.main_truth else "offline_final_lag"
        scatter_sets(
            row[1],
            positions,
            colours_matched_to(result.truths[second], main),
            f"truth, {truth_titles.get(second, second)}",
            case.n_sets,
            length,
            key=False,  # the row's first panel has the key
        )
        when = f"t = {result.late_time:g}{' ' + time_unit if time_unit else ''}"
        for ax, operator in zip(row[2:4], ("offline", "online"), strict=False):
            labels = colours_matched_to(result.late_labels[operator], main)
            scatter_sets(
                ax, positions, labels, f"{operator} at {when}", case.n_sets, length, key=False
            )
        for truth, colour in ((result.main_truth, "black"), (second, "0.55")):
            for operator, style in CURVE_STYLES.items():
                row[4].plot(
                    result.times,
                    result.per_snapshot[truth][operator][:, 0],
                    style,
                    color=colour,
                    lw=1.2,
                    label=f"{operator} vs {truth_titles.get(truth, truth)}",
                )
        if case.burn_in > 0:
            start = case.burn_in * case.horizon
            row[4].axvline(
                start, color="grey", lw=0.8, ls=":", label=f"scored from t = {start:g} (burn-in)"
            )
        row[4].set_ylim(0, 1.02)
        row[4].set_xlabel(f"t ({time_unit})" if time_unit else "t", fontsize=8)
        row[4].set_ylabel("adjusted Rand index", fontsize=8)
        row[4].set_title(f"{flow}: ARI over time", fontsize=9)
        row[4].legend(fontsize=6, loc="lower right")
        row[4].tick_params(labelsize=7)
    fig.suptitle(
        "particles at their reference positions (t = 0), coloured by set; same colour, same set",
        fontsize=9,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def calibration_figure(
    report: Mapping,
    names: Sequence[str],
    path: Path,
    *,
    titles: Mapping[str, str] | None = None,
    chosen: str,
    truth: str,
    other_truth: str,
) -> None:
    """`swarm bench confidence`: per flow, the fraction of particles whose label disagrees
    with ``truth`` in each confidence decile, for every measure (the chosen one thick, its
    second-half curve dashed, and against ``other_truth`` dotted). Measures take the
    palette's colours in a fixed order."""
    plt = _pyplot()
    titles = titles or {}
    columns = min(len(names), 2)
    rows = -(-len(names) // columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(5.2 * columns, 3.6 * rows), squeeze=False, layout="constrained"
    )
    deciles = None
    for ax, name in zip(axes.flat, names, strict=False):
        windows = report[name][truth]
        measures = [m for m in windows["scored"] if m != "snapshots"]
        for i, measure in enumerate(measures):
            disagreement = 100 * np.array(windows["scored"][measure]["disagreement"])
            deciles = np.arange(1, disagreement.size + 1)
            thick = measure == chosen
            ax.plot(
                deciles,
                disagreement,
                "-o",
                color=set_colour(i),
                lw=2.2 if thick else 1.0,
                ms=4 if thick else 2.5,
                label=f"{measure} (AUC {windows['scored'][measure]['auc']})",
            )
            if thick and "second_half" in windows:
                late = 100 * np.array(windows["second_half"][measure]["disagreement"])
                ax.plot(
                    deciles, late, "--", color=set_colour(i), lw=1.4, label=f"{measure}, 2nd half"
                )
                ends = 100 * np.array(report[name][other_truth]["scored"][measure]["disagreement"])
                ax.plot(
                    deciles,
                    ends,
                    ":",
                    color=set_colour(i),
                    lw=1.6,
                    label=f"{measure} vs {other_truth}",
                )
        ax.set_title(titles.get(name, name), fontsize=9)
        ax.set_xlabel("confidence decile (1 = least sure)", fontsize=8)
        ax.set_ylabel("labels disagreeing with the truth (%)", fontsize=8)
        if deciles is not None:
            ax.set_xticks(deciles)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6, loc="upper right")
    for ax in list(axes.flat)[len(names) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"membership confidence: labels disagreeing with the truth ({truth} unless said) per "
        "confidence decile, snapshots after the burn-in pooled",
        fontsize=9,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
