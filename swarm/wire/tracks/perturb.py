"""Perturbed copies of a recording, to try the crowd path on data it was not built around:
frames dropped, ids renumbered, an irregular gap, time reversed. Pure functions; each
returns new Tracks with the groups and destinations carried along (ids renamed with them)
and the same ``dt``. tools/crowd_generality.py and tests/crowd/test_crowd_generality.py use
them; write them out with swarm.wire.tracks.write to test a format too.
"""

from __future__ import annotations

import numpy as np

from swarm.wire.tracks.model import Tracks
from swarm.wire.tracks.read import tracks_from_arrays


def _copy(tracks: Tracks, name: str, keep=None, *, times=None, ids=None, groups=None) -> Tracks:
    keep = np.ones(tracks.n_rows, dtype=bool) if keep is None else keep
    return tracks_from_arrays(
        name,
        (tracks.times if times is None else times)[keep],
        (tracks.ids if ids is None else ids)[keep],
        tracks.positions[keep],
        dt=tracks.dt,
        groups=tracks.groups if groups is None else groups,
        destinations=tracks.destinations,
    )


def drop_instants(tracks: Tracks, fraction: float, rng: np.random.Generator) -> Tracks:
    """Without ``fraction`` of the annotated instants (whole frames), chosen by ``rng``."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction must be in [0, 1), got {fraction}")
    instants = tracks.instants()
    keep = np.ones(tracks.n_rows, dtype=bool)
    for k in rng.choice(len(instants), size=int(fraction * len(instants)), replace=False):
        keep[instants[k][1]] = False
    return _copy(tracks, f"{tracks.name}-dropped", keep)


def renumber(tracks: Tracks, rng: np.random.Generator, *, first: int = 10_000) -> Tracks:
    """Every id replaced by another (a random one-to-one map onto ``first``, ``first + 1``,
    ...); ``mapping`` of old to new ids is ``renumbering(tracks, rng)``."""
    mapping = renumbering(tracks, rng, first=first)
    ids = np.array([mapping[i] for i in tracks.ids.tolist()], dtype=np.int64)
    groups = tuple(tuple(mapping.get(i, i) for i in g) for g in tracks.groups)
    return _copy(tracks, f"{tracks.name}-renumbered", ids=ids, groups=groups)


def renumbering(tracks: Tracks, rng: np.random.Generator, *, first: int = 10_000) -> dict:
    """The map ``renumber`` applies (the same ``rng`` state gives the same map)."""
    old = tracks.pedestrians.tolist()
    new = (first + rng.permutation(len(old))).tolist()
    return dict(zip(old, new, strict=True))


def irregular_gap(tracks: Tracks, after: float, shift: float) -> Tracks:
    """Every time after ``after`` s moved ``shift`` s later: one gap that is not a whole
    number of steps (a recording paused and restarted off its beat)."""
    times = np.where(tracks.times > after, tracks.times + shift, tracks.times)
    return _copy(tracks, f"{tracks.name}-irregular", times=times)


def reverse_time(tracks: Tracks) -> Tracks:
    """Played backwards: ``t -> duration - t`` (who entered now leaves, and the reverse)."""
    return _copy(tracks, f"{tracks.name}-reversed", times=tracks.duration - tracks.times)
