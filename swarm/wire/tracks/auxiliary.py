"""The files beside a recording (groups, destinations, homography, info), read leniently.

They are annotations of the main file, not the data: a flaw in one costs only what it
holds, never the run. Each reader returns what it could read and a list of warnings that
name the file, the line and what was done ("id 238 listed twice: kept once", "line
skipped"); a file that cannot be used at all is one warning and an empty result.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from swarm.wire.tracks.model import Homography


def read_groups(text: str, path: Path | str) -> tuple[tuple[tuple[int, ...], ...], list[str]]:
    """Each non-blank line of a ``groups.txt``: the ids of one group (a repeated id is kept
    once; a line with something that is not an id is skipped)."""
    groups, warnings = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        members: list[int] = []
        for item in fields:
            value = _whole(item)
            if value is None:
                warnings.append(f"{path}, line {number}: {item[:20]!r} is not an id: line skipped")
                members = []
                break
            if value in members:
                warnings.append(f"{path}, line {number}: id {value} listed twice: kept once")
                continue
            members.append(value)
        if members:
            groups.append(tuple(members))
    return tuple(groups), warnings


def read_destinations(text: str, path: Path | str) -> tuple[np.ndarray, list[str]]:
    """The (k, 2) points of a ``destinations.txt`` (metres); a line that is not two finite
    numbers is skipped."""
    points, warnings = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        values = [_finite(item) for item in fields]
        if len(values) != 2 or any(v is None for v in values):
            warnings.append(f"{path}, line {number}: not two numbers (x y): line skipped")
            continue
        points.append(values)
    return np.array(points, dtype=float).reshape(-1, 2), warnings


def read_homography(text: str, path: Path | str) -> tuple[Homography | None, list[str]]:
    """The homography of an ``H.txt`` (3 rows of 3 finite numbers), or None and why."""
    rows = [line.split() for line in text.splitlines() if line.strip()]
    values = [[_finite(item) for item in row] for row in rows]
    if len(values) != 3 or any(len(row) != 3 or None in row for row in values):
        return None, [f"{path}: not 3 rows of 3 numbers: the homography is not used"]
    try:
        return Homography(np.array(values, dtype=float)), []
    except ValueError as exc:
        return None, [f"{path}: {exc}: the homography is not used"]


def _finite(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _whole(text: str) -> int | None:
    value = _finite(text)
    if value is None or value < 0 or abs(value - round(value)) > 1e-6:
        return None
    return round(value)
