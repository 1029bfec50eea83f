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
