"""What ``swarm crowd`` reports of a recording, as a JSON-ready dict: the single window's
sets and regions, their agreement with the dataset's groups and destinations beside
chance, the recording's timing and what was read, and the online estimate over it all."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from estimator.crowd import (
    CrowdEstimate,
    CrowdSettings,
    fit_window,
    group_agreement,
    online_estimates,
    scene_hull,
    sequence_window,
)
from estimator.crowd.protocol import Choice, track_motion
from estimator.crowd.regions import (
    KINDS,
    MemberMotion,
    distance_to_polygon,
    infer_regions,
    member_motion,
)
from estimator.crowd.validation import kinds_vs_destinations


def analyse(sequence, choice: Choice, *, online: bool = True) -> dict[str, Any]:
    """Everything ``swarm crowd`` writes for the recording ``sequence`` (a
    swarm.wire.tracks.Tracks) under the protocol ``choice``, as a JSON-ready dict (plus
    private keys for the figure: ``_fit``, ``_regions``, ``_scene``, ``_online``)."""
    settings = choice.settings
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
    destinations = kinds_vs_destinations(
        regions, fit.ids, fit.window.last, sequence.destinations, sequence.bounds(),
        settings.edge,
    )  # fmt: skip
    out: dict[str, Any] = {
        "data": sequence.name,
        "format": sequence.format,
        "timing": sequence.timing.to_dict(),
        "warnings": list(sequence.warnings),
        "protocol": choice.to_dict(),
        "pedestrians": fit.n_pedestrians,
        "steps": int(window.n_steps),
        "snapshots": fit.n_snapshots,
        "sets": [r.to_dict() for r in regions],
        "groups_together": groups.fraction,
        "groups_together_chance": groups.chance_mean,
        "groups": groups.to_dict(),
        "kinds_vs_destinations": destinations,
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
        "settings": {**settings.to_dict(), "kernel": "polynomial"},
        "_fit": fit,
        "_regions": regions,
        "_scene": scene,
    }
    if online:
        estimates = online_estimates(sequence, settings)
        out["online"] = _online_dict(estimates, sequence, settings)
        out["_online"] = estimates
    return out


def window_motion(sequence, choice: Choice) -> tuple[np.ndarray, MemberMotion]:
    """The ids the single window tracks and their motion facts (who entered, who left):
    what must mirror when the recording is played backwards."""
    result = analyse(sequence, choice, online=False)
    fit = result["_fit"]
    return fit.ids, member_motion(fit.window, result["_scene"], choice.settings)


def _sequence_dict(sequence, settings: CrowdSettings) -> dict[str, Any]:
    dwell, speeds = track_motion(sequence)
    firsts = np.array([sequence.trajectory(pid)[1][0] for pid in sequence.pedestrians.tolist()])
    edge = distance_to_polygon(firsts, scene_hull(sequence.positions))
    quantiles = (10, 25, 50, 75, 90)
    return {
        "rows": sequence.n_rows,
        "pedestrians": int(sequence.pedestrians.size),
        "annotated_steps": int(sequence.annotated_steps.size),
        "duration_s": sequence.duration,
        "groups": len(sequence.groups),
        "destinations": 0 if sequence.destinations is None else len(sequence.destinations),
        "homography": sequence.homography is not None,
        "time_in_view_s": {
            "what": "each pedestrian's last minus first observation (seen twice or more)",
            **{f"p{q}": float(np.percentile(dwell, q)) for q in quantiles if dwell.size},
        },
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


def _online_dict(estimates: list[CrowdEstimate], sequence, settings: CrowdSettings) -> dict:
    groups = sequence.groups
    rows = []
    present: Counter[str] = Counter()
    together, chance = [], []
    near = {"exit": [0, 0, 0.0], "waiting": [0, 0, 0.0]}  # members, hits, expected hits
    for est in estimates:
        check = kinds_vs_destinations(
            est.regions, est.fit.ids, est.fit.window.last, sequence.destinations,
            sequence.bounds(), settings.edge,
        )  # fmt: skip
        for kind, counts in near.items() if check is not None else ():
            got = check[kind]
            counts[0] += got["members"]
            counts[1] += got["hits"]
            counts[2] += got["members"] * (got["chance"] or 0.0)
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
        "kinds_vs_destinations": None
        if sequence.destinations is None
        else {
            kind: {
                "members": m,
                "hits": h,
                "fraction": h / m if m else None,
                "chance": e / m if m else None,
            }
            for kind, (m, h, e) in near.items()
        },
        "series": rows,
    }
