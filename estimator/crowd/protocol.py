"""The crowd protocol chosen from the recording itself (``auto``), or the paper's reading
of the hotel sequence (``paper``: CrowdSettings' defaults).

``auto`` scales every choice the paper tuned by hand on one scene to the data: bins of
half the median time a pedestrian stays in view (shorter when the window would not fit),
the window where the most tracks are, "still" below a quarter of the walking speed (the
75th percentile of the tracks' median speeds) and the scene's edge 6% of its diagonal.
A choice the caller fixed is kept; ``Choice.derived`` says each value and why. The
reasons for each rule: docs/crowd.md, "The automatic protocol".
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.crowd.binning import bin_of
from estimator.crowd.settings import CrowdSettings

PROTOCOLS = ("auto", "paper")
BIN_OF_DWELL = 0.5
WAIT_OF_WALK = 0.25
WALK_PERCENTILE = 75
EDGE_OF_DIAGONAL = 0.06


@dataclass(frozen=True)
class Choice:
    """The settings a protocol chose, and for each derived field its value and why."""

    name: str
    settings: CrowdSettings
    derived: dict[str, dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "derived": self.derived}


def track_motion(tracks) -> tuple[np.ndarray, np.ndarray]:
    """Per track seen twice or more: its time in view (s) and its median speed (m/s)
    between consecutive observations."""
    dwell, speed = [], []
    order = np.lexsort((tracks.times, tracks.ids))
    ids, times, xy = tracks.ids[order], tracks.times[order], tracks.positions[order]
    cuts = np.flatnonzero(np.diff(ids)) + 1
    for rows in np.split(np.arange(ids.size), cuts):
        if rows.size < 2:
            continue
        t, p = times[rows], xy[rows]
        dwell.append(t[-1] - t[0])
        steps = np.diff(t)
        moving = steps > 0
        speed.append(float(np.median(np.linalg.norm(np.diff(p, axis=0), axis=1)[moving] /
                                     steps[moving])))  # fmt: skip
    return np.array(dwell), np.array(speed)


def choose(tracks, base: CrowdSettings, name: str, fixed: frozenset[str] = frozenset()) -> Choice:
    """The settings of protocol ``name`` for ``tracks``; ``base`` holds every other field
    and the fields in ``fixed``."""
    if name == "paper":
        return Choice("paper", base, {})
    if name != "auto":
        raise ValueError(f"unknown protocol {name!r}; known: {', '.join(PROTOCOLS)}")
    derived: dict[str, dict[str, Any]] = {}
    values: dict[str, Any] = {}
    dwell, speed = track_motion(tracks)
    dt = tracks.dt
    if "stride" not in fixed:
        # In whole steps, rounded half up: a float median a hair under x.5 must not flip
        # the bins of a copy of the data (with a few frames dropped) to another length.
        in_steps = float(np.median(np.rint(dwell / dt))) if dwell.size else 1.0
        typical = in_steps * dt
        stride = max(1, math.floor(BIN_OF_DWELL * in_steps + 0.5))
        why = (
            f"bins of {stride * dt:g} s: half the median time in view ({typical:g} s, "
            f"{dwell.size} tracks seen twice or more), in steps of {dt:g} s"
        )
        fits = max(1, tracks.n_steps // base.steps)  # the longest bins the window fits in
        if stride > fits:
            stride = fits
            why += (
                f"; shortened to {stride * dt:g} s so that {base.steps} bins fit in the "
                f"{tracks.duration:g} s recorded"
            )
        values["stride"] = stride
        derived["stride"] = {"value": stride, "why": why}
    stride = values.get("stride", base.stride)
    if "start" not in fixed:
        steps, start, held = _busiest_window(tracks, stride, base.steps)
        values["start"] = start * stride
        derived["start"] = {
            "value": start * stride,
            "why": f"the {steps} bins from t = {start * stride * dt:g} s hold {held} tracks, "
            "the most of any window that long",
        }
        if steps != base.steps:
            values["steps"] = steps
            derived["steps"] = {"value": steps, "why": "the whole recording is shorter"}
            if base.window > steps:  # the online window cannot be longer either
                values["window"] = steps
                derived["window"] = {"value": steps, "why": "the whole recording is shorter"}
    if "wait_speed" not in fixed and speed.size:
        walk = float(np.percentile(speed, WALK_PERCENTILE))
        values["wait_speed"] = round(WAIT_OF_WALK * walk, 4)
        derived["wait_speed"] = {
            "value": values["wait_speed"],
            "why": f"a quarter of the walking speed, {walk:.3g} m/s (the {WALK_PERCENTILE}th "
            f"percentile of {speed.size} tracks' median speeds)",
        }
    if "edge" not in fixed:
        (x0, x1), (y0, y1) = tracks.bounds()
        diagonal = math.hypot(x1 - x0, y1 - y0)
        values["edge"] = round(EDGE_OF_DIAGONAL * diagonal, 4)
        derived["edge"] = {
            "value": values["edge"],
            "why": f"6% of the scene's diagonal ({diagonal:.3g} m)",
        }
    return Choice("auto", dataclasses.replace(base, **values), derived)


def _busiest_window(tracks, stride: int, steps: int) -> tuple[int, int, int]:
    """``(steps, first bin, tracks held)`` of the window of ``steps`` bins that overlaps
    the most tracks (the middle of equals); fewer steps when the recording is shorter."""
    bin_seconds = stride * tracks.dt
    bins = np.array([bin_of(t, bin_seconds) for t in tracks.times.tolist()])
    n_bins = int(bins.max()) + 1
    steps = min(steps, n_bins)
    order = np.lexsort((bins, tracks.ids))
    ids, bins = tracks.ids[order], bins[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], ids.size] - 1
    first, last = bins[starts], bins[ends]
    # A track overlaps the window [s, s + steps) when first < s + steps and last >= s.
    candidates = np.arange(n_bins - steps + 1)
    held = np.array([int(((first < s + steps) & (last >= s)).sum()) for s in candidates.tolist()])
    # Of equally busy windows, the middle one: the choice then does not depend on which
    # way time runs (a recording played backwards picks the same stretch).
    busiest = np.flatnonzero(held == held.max())
    best = int(busiest[(busiest.size - 1) // 2])
    return steps, int(candidates[best]), int(held[best])
