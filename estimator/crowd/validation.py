"""Checking a crowd's coherent sets against what the dataset's own annotations say:
``groups.txt`` (people who walked together should share a set), beside what chance gives."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class GroupAgreement:
    """How many of the annotated groups fall in one coherent set, and what chance gives.

    ``fraction``: of the groups with every member tracked (``considered``), those whose
    members all share a set. ``chance_*``: the same fraction when the same pedestrians are
    dealt at random into sets of the same sizes (a uniform random permutation of the
    labels): ``chance_exact`` its expectation, sum over groups of
    sum_k C(s_k, g) / C(n, g), divided by the number of groups; ``chance_mean`` /
    ``chance_std`` over ``draws`` seeded draws; ``p_value`` the share of draws at least as
    high as ``fraction`` (with the +1 correction). ``skipped``: groups with a member not
    tracked in the window (left out, not counted as failures).
    """

    fraction: float | None
    considered: int
    skipped: int
    chance_exact: float | None
    chance_mean: float | None
    chance_std: float | None
    p_value: float | None
    draws: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def group_agreement(
    ids: np.ndarray,
    labels: np.ndarray,
    groups,
    rng: np.random.Generator,
    draws: int = 2000,
) -> GroupAgreement:
    """Group agreement of ``labels`` (see :class:`GroupAgreement`)."""
    ids = np.asarray(ids)
    labels = np.asarray(labels)
    column = {int(pid): j for j, pid in enumerate(ids.tolist())}
    members = []
    skipped = 0
    for group in groups:
        if len(group) < 2:
            continue
        if all(int(pid) in column for pid in group):
            members.append(np.array([column[int(pid)] for pid in group]))
        else:
            skipped += 1
    if not members:
        return GroupAgreement(None, 0, skipped, None, None, None, None, draws)
    fraction = _together(labels, members)
    sizes = np.bincount(labels)
    n = labels.size
    exact = float(
        np.mean(
            [sum(math.comb(int(s), g.size) for s in sizes) / math.comb(n, g.size) for g in members]
        )
    )
    chance = np.array([_together(rng.permutation(labels), members) for _ in range(draws)])
    p_value = float((1 + np.count_nonzero(chance >= fraction - 1e-12)) / (draws + 1))
    return GroupAgreement(
        fraction=fraction,
        considered=len(members),
        skipped=skipped,
        chance_exact=exact,
        chance_mean=float(chance.mean()),
        chance_std=float(chance.std()),
        p_value=p_value,
        draws=draws,
    )


def _together(labels: np.ndarray, members: list[np.ndarray]) -> float:
    return float(np.mean([np.all(labels[g] == labels[g[0]]) for g in members]))


# --------------------------------------------------------------------------------------
# Kinds against destinations.txt.

NEAR_OF_EDGE = 2.0
"""A position is near a destination within this many times the regions' edge distance."""


def destination_distance(points: np.ndarray, destinations, bounds) -> np.ndarray:
    """Each point's distance to the nearest destination, as a place people leave by:

    - a destination inside the scene's bounding box, or just outside it (within one
      diagonal: a door beside the view), is the nearest point of the box to it;
    - one far outside (further than a diagonal: a direction, like hotel's points 10^5 m
      up and down the street) is the whole side of the box that the line from the box's
      centre towards it crosses: people leave that way anywhere along it.
    """
    (x0, x1), (y0, y1) = bounds
    lo, hi = np.array([x0, y0]), np.array([x1, y1])
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    diagonal = float(np.hypot(*(hi - lo)))
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    best = np.full(pts.shape[0], np.inf)
    for point in np.asarray(destinations, dtype=float).reshape(-1, 2):
        clipped = np.clip(point, lo, hi)
        if np.linalg.norm(point - clipped) <= diagonal:
            d = np.linalg.norm(pts - clipped, axis=1)
        else:
            offset = (point - centre) / np.maximum(half, 1e-12)
            axis = int(np.argmax(np.abs(offset)))  # the side the ray leaves through
            side = hi[axis] if offset[axis] > 0 else lo[axis]
            d = np.abs(pts[:, axis] - side)
        best = np.minimum(best, d)
    return best


@dataclass(frozen=True)
class KindAgreement:
    """Of the ``members`` of a kind's regions, ``hits`` ended where the kind says (exit:
    near a destination; waiting: away from them); ``chance`` is the share of every tracked
    pedestrian that did (what random sets of the same sizes give), ``p_value`` the
    hypergeometric chance of at least ``hits`` among ``members`` drawn at random."""

    members: int
    hits: int
    fraction: float | None
    chance: float | None
    p_value: float | None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def kinds_vs_destinations(
    regions, ids: np.ndarray, last_positions: np.ndarray, destinations, bounds, edge: float
) -> dict[str, Any] | None:
    """Whether exit regions' members end near a destination and waiting regions' away
    from them, beside chance (None without destinations). ``last_positions`` are the
    tracked pedestrians' last positions in the window, in the order of ``ids``; near is
    within NEAR_OF_EDGE x ``edge`` (the regions' own edge distance)."""
    from scipy.stats import hypergeom

    if destinations is None or len(destinations) == 0:
        return None
    near_m = NEAR_OF_EDGE * edge
    near = destination_distance(last_positions, destinations, bounds) <= near_m
    column = {int(pid): j for j, pid in enumerate(np.asarray(ids).tolist())}
    out: dict[str, Any] = {
        "near_m": near_m,
        "destinations": len(destinations),
        "tracked": int(near.size),
        "ended_near": int(near.sum()),
    }
    for kind, wanted in (("exit", True), ("waiting", False)):
        rows = [column[m] for r in regions if r.kind == kind for m in r.members if m in column]
        hits = int((near[rows] == wanted).sum()) if rows else 0
        pool = int((near == wanted).sum())
        result = KindAgreement(
            members=len(rows),
            hits=hits,
            fraction=hits / len(rows) if rows else None,
            chance=pool / near.size if near.size else None,
            p_value=float(hypergeom.sf(hits - 1, near.size, pool, len(rows))) if rows else None,
        )
        out[kind] = result.to_dict()
    return out


def mirrored_motion(forward, backward) -> dict[str, float | int]:
    """Of the pedestrians two windows both track (each ``(ids, MemberMotion)``, one of the
    recording and one of it played backwards): the share whose entry became an exit, and
    whose exit became an entry."""
    (ids, ahead), (ids_back, back) = forward, backward
    common, here, there = np.intersect1d(ids, ids_back, return_indices=True)
    if common.size == 0:
        raise ValueError("the two windows track no pedestrian in common")
    return {
        "common": int(common.size),
        "entry_became_exit": float((ahead.enters[here] == back.exits[there]).mean()),
        "exit_became_entry": float((ahead.exits[here] == back.enters[there]).mean()),
    }
