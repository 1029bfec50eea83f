"""How sure a set is: soft assignments to the k-means centres in eigenfunction space.

For a point with eigenfunction values v, nearest centre c_a and any other centre c_j,

    z_j = (|v - c_j|^2 - |v - c_a|^2) / |c_a - c_j|^2

is its distance to the bisecting hyperplane of the two centres (the k-means boundary between
their sets) in units of half their separation: 0 on the boundary, 1 at c_a (z_a = 0). The
soft assignment is p_j ∝ exp(-z_j / TEMPERATURE), so its rows sum to 1 and its argmax is the
nearest centre (``predict``); the confidence is its top probability rescaled to [0, 1],
(k p_max - 1) / (k - 1): 0 where every set is as likely, 1 deep inside one. Normalising each
pair by its own separation (where a softmax of raw distances uses one scale for all) keeps
sets whose centres lie far apart from looking sure everywhere. Cheap: O(n k) per update.
docs/estimator.md ("Confidence") gives the measured choice among the alternatives.
"""

from __future__ import annotations

import numpy as np

TEMPERATURE = 0.5
"""Softness of the assignment, in units of z: a point at its centre with one competitor at
z = 1 gets p = 1 / (1 + e^-2) = 0.88. The calibration hardly depends on it (0.25 to 1.0:
AUC within 0.01; `swarm bench confidence --temperature`, docs/estimator.md)."""


def centre_scores(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(n, k) |v - c|^2 - |v|^2 of eigenfunction values (n, d) and centres (k, d): the
    squared distances less a per-row constant (which changes no argmin nor difference). The
    one formula ``predict`` and the soft assignment share, so their argmin and argmax agree."""
    return _scores_by_centre(values, centers).T


def _scores_by_centre(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """``centre_scores`` as (k, n)."""
    scores: np.ndarray = (-2.0 * centers) @ values.T
    scores += (centers * centers).sum(axis=1)[:, None]
    return scores


def boundary_margins(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(n, k) z_j of the module doc: 0 for the nearest centre, and 0 as well for a centre
    that coincides with it (the two cannot be told apart)."""
    return np.ascontiguousarray(_margins_by_centre(values, centers).T)


def _margins_by_centre(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """``boundary_margins`` as (k, n), one centre at a time on contiguous rows: every update
    needs it for every tracked particle, and the (n, k) layout's per-row steps measured
    slower (tools/update_pieces.py)."""
    scores = _scores_by_centre(values, centers)
    nearest = np.zeros(values.shape[0], dtype=np.intp)
    best = scores[0].copy()
    for j in range(1, centers.shape[0]):
        closer = scores[j] < best  # the first of equal centres, as argmin
        nearest[closer] = j
        np.minimum(best, scores[j], out=best)
    gaps = ((centers[:, None, :] - centers[None]) ** 2).sum(axis=2)  # (k, k): |c_a - c_j|^2
    inverse = np.divide(1.0, gaps, out=np.zeros_like(gaps), where=gaps > 0)
    scores -= best
    for j, row in enumerate(scores):  # a gather per centre: the (n, k) one measured slower
        row *= inverse[:, j][nearest]
    n = values.shape[0]
    scores.reshape(-1)[nearest * n + np.arange(n)] = 0.0  # exactly, whatever the rounding
    return scores


def _weights(values: np.ndarray, centers: np.ndarray, temperature: float) -> np.ndarray:
    """exp(-z / temperature): the nearest centre's weight is exactly 1."""
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature!r}")
    margins = boundary_margins(values, centers)
    margins *= -1.0 / temperature
    return np.exp(margins, out=margins)


def soft_assignment(
    values: np.ndarray, centers: np.ndarray, temperature: float = TEMPERATURE
) -> np.ndarray:
    """(n, k) probability of each set at each point: rows sum to 1, argmax = nearest centre."""
    weights = _weights(values, centers, temperature)
    weights /= weights.sum(axis=1, keepdims=True)
    return weights


def confidence_of(proba: np.ndarray) -> np.ndarray:
    """(n,) confidence in [0, 1] from (n, k) soft assignments: (k p_max - 1) / (k - 1)."""
    return _rescaled(proba.max(axis=1), proba.shape[1])


def _rescaled(top: np.ndarray, k: int) -> np.ndarray:
    if k == 1:
        return np.ones(top.shape[0])
    return np.clip((k * top - 1.0) / (k - 1.0), 0.0, 1.0)


def membership_confidence(
    values: np.ndarray, centers: np.ndarray, temperature: float = TEMPERATURE
) -> np.ndarray:
    """(n,) confidence of each point's set (the module doc): ``confidence_of`` the soft
    assignment, whose top probability is 1 / (sum of the weights)."""
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature!r}")
    margins = _margins_by_centre(values, centers)
    margins *= -1.0 / temperature
    total = np.exp(margins, out=margins).sum(axis=0)
    return _rescaled(1.0 / total, centers.shape[0])


def margin_ratio(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Alternative measured beside it: 1 - d_1 / d_2 (nearest and second-nearest centre
    distances; the simplified silhouette of the centroid partition), in [0, 1]."""
    ordered = np.sort(centre_scores(values, centers) + (values * values).sum(axis=1)[:, None], 1)
    ordered = np.maximum(ordered, 0.0)
    if ordered.shape[1] == 1:
        return np.ones(ordered.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.sqrt(ordered[:, 0] / ordered[:, 1])
    return np.clip(1.0 - np.nan_to_num(ratio, nan=1.0), 0.0, 1.0)


def spread_softmax(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Alternative measured beside it: the top posterior of an isotropic Gaussian mixture at
    the k-means centres, its variance the mean within-set spread per dimension (k-means is
    this mixture's hard limit), rescaled to [0, 1] as ``confidence_of``."""
    distances = centre_scores(values, centers)
    distances += (values * values).sum(axis=1)[:, None]
    nearest = np.maximum(distances.min(axis=1), 0.0)
    variance = max(float(nearest.mean()) / values.shape[1], 1e-300)
    logits = -(distances - nearest[:, None]) / (2.0 * variance)
    weights = np.exp(logits)
    return confidence_of(weights / weights.sum(axis=1, keepdims=True))


def label_persistence(history: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Alternative measured beside it: the fraction of the last snapshots' labels (rows of
    ``history``, (w, n)) equal to the current ``labels`` (n,)."""
    return (np.asarray(history) == labels[None]).mean(axis=0)


# What `swarm bench confidence` compares: name -> f(eigenfunction values, centres).
ALTERNATIVES = {
    "boundary_softmax": membership_confidence,
    "margin_ratio": margin_ratio,
    "spread_softmax": spread_softmax,
}
