"""Regions of interest from a crowd's coherent sets: a polygon and a kind for each set.

Pure functions, no zenoh. Each set becomes a :class:`Region`: its **polygon** is the
convex hull of the members' reference positions (their first positions in the window),
counter-clockwise; its **kind** (entry, exit, waiting, other) comes from the members'
motion against the scene's boundary (:func:`member_motion`: who stood still, who came in
or left through the edge within the window) and a majority rule (:func:`_kind`); its
**heading** says how coherently the members walk. The rules and the thresholds
(CrowdSettings ``wait_speed``, ``edge``, ``majority``) are in docs/crowd.md, "Kinds".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError

KINDS = ("entry", "exit", "waiting", "other")
MIN_DURATION = 1.0
"""Seconds a member must be observed over for its speed to count (2.5 observations of
hotel)."""


@dataclass(frozen=True)
class Region:
    """One coherent set as a region of the scene."""

    label: int
    kind: str
    members: tuple[int, ...]
    polygon: tuple[tuple[float, float], ...]
    still_fraction: float | None
    entry_fraction: float
    exit_fraction: float
    median_speed: float | None
    heading_coherence: float | None = None
    heading_deg: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["members"] = list(self.members)
        out["polygon"] = [list(p) for p in self.polygon]
        out["size"] = len(self.members)
        return out


def convex_polygon(points) -> np.ndarray:
    """Counter-clockwise convex hull vertices of ``points`` (k, 2); degenerate inputs give
    their distinct points (sorted), at most two of them for collinear ones (the ends)."""
    pts = np.unique(np.asarray(points, dtype=float).reshape(-1, 2), axis=0)
    if pts.shape[0] < 3:
        return pts
    try:
        return pts[ConvexHull(pts).vertices]
    except QhullError:  # all on a line: its two ends
        direction = pts[-1] - pts[0]
        along = pts @ direction
        return pts[[along.argmin(), along.argmax()]]


def distance_to_polygon(points, polygon) -> np.ndarray:
    """Distance of each point to the polygon's edges (to its vertex or segment when it has
    fewer than three); zero for none of them, so inside points get their distance to the
    boundary. ``polygon`` empty gives inf."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    if poly.shape[0] == 0:
        return np.full(pts.shape[0], np.inf)
    if poly.shape[0] == 1:
        return np.linalg.norm(pts - poly[0], axis=1)
    a = poly
    b = np.roll(poly, -1, axis=0) if poly.shape[0] > 2 else poly[::-1]
    ab = b - a  # (e, 2)
    ap = pts[:, None, :] - a[None]  # (n, e, 2)
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-300)
    s = np.clip((ap * ab[None]).sum(axis=2) / length2, 0.0, 1.0)
    nearest = a[None] + s[..., None] * ab[None]
    return np.linalg.norm(pts[:, None, :] - nearest, axis=2).min(axis=1)


def inside_polygon(points, polygon) -> np.ndarray:
    """True for the points inside (or on) a convex counter-clockwise polygon."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    if poly.shape[0] < 3:
        return np.zeros(pts.shape[0], dtype=bool)
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = (b - a)[None, :, 0] * (pts[:, None, 1] - a[None, :, 1]) - (b - a)[None, :, 1] * (
        pts[:, None, 0] - a[None, :, 0]
    )
    return (cross >= -1e-12).all(axis=1)


@dataclass(frozen=True)
class MemberMotion:
    """Per pedestrian of a window: net speed (NaN when seen too briefly) and whether it
    entered / exited through the scene's edge within the window."""

    speed: np.ndarray
    enters: np.ndarray
    exits: np.ndarray


def member_motion(window, scene, settings) -> MemberMotion:
    """The motion facts the kinds are inferred from (see the module docstring)."""
    duration = window.last_t - window.first_t
    distance = np.linalg.norm(window.last - window.first, axis=1)
    speed = np.where(duration >= MIN_DURATION, distance / np.maximum(duration, 1e-12), np.nan)
    scene = np.asarray(scene, dtype=float).reshape(-1, 2)
    at_edge_first = distance_to_polygon(window.first, scene) <= settings.edge
    at_edge_last = distance_to_polygon(window.last, scene) <= settings.edge
    if scene.shape[0] >= 3:  # outside the hull cannot happen for seen points; be safe
        at_edge_first |= ~inside_polygon(window.first, scene)
        at_edge_last |= ~inside_polygon(window.last, scene)
    after_first_bin = window.first_t >= window.start_t + window.bin_seconds
    before_last_bin = window.last_t < window.end_t - window.bin_seconds
    return MemberMotion(speed, at_edge_first & after_first_bin, at_edge_last & before_last_bin)


def infer_regions(fit, scene, settings) -> list[Region]:
    """One Region per non-empty set of ``fit`` (an estimator.crowd.CrowdFit), by label."""
    motion = member_motion(fit.window, scene, settings)
    regions = []
    for label in range(settings.n_sets):
        mask = fit.labels == label
        if not mask.any():
            continue
        polygon = convex_polygon(fit.reference[mask])
        speeds = motion.speed[mask]
        known = np.isfinite(speeds)
        still = float((speeds[known] <= settings.wait_speed).mean()) if known.any() else None
        enters = motion.enters[mask]
        exits_here = motion.exits[mask] & (
            distance_to_polygon(fit.window.last[mask], polygon) <= settings.edge
        )
        moving = known & (speeds > settings.wait_speed)
        coherence, heading = _heading(fit.window.last[mask] - fit.window.first[mask], moving)
        entry_fraction = float(enters.mean())
        exit_fraction = float(motion.exits[mask].mean())
        kind = _kind(
            still, entry_fraction, exit_fraction, float(exits_here.mean()), settings.majority
        )
        regions.append(
            Region(
                label=label,
                kind=kind,
                members=tuple(int(i) for i in fit.ids[mask]),
                polygon=tuple((float(x), float(y)) for x, y in polygon),
                still_fraction=still,
                entry_fraction=entry_fraction,
                exit_fraction=exit_fraction,
                median_speed=float(np.median(speeds[known])) if known.any() else None,
                heading_coherence=coherence,
                heading_deg=heading,
            )
        )
    return regions


def _heading(displacement: np.ndarray, moving: np.ndarray) -> tuple[float | None, float | None]:
    """Mean resultant length of the moving members' directions (1: all walk the same way,
    about 0: every way) and the mean direction in degrees (0 = +x, 90 = +y)."""
    d = displacement[moving]
    if d.shape[0] == 0:
        return None, None
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    mean = unit.mean(axis=0)
    return float(np.linalg.norm(mean)), float(np.degrees(np.arctan2(mean[1], mean[0])))


def _kind(
    still: float | None, entry: float, exit_: float, exit_here: float, majority: float
) -> str:
    if still is not None and still >= majority:
        return "waiting"
    if entry >= majority and entry > exit_here:
        return "entry"
    if exit_ >= majority and exit_ > entry:
        return "exit"
    return "other"
