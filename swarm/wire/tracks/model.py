"""What a recording of tracks is once read: rows of (time, id, position), its timing, and
what the files beside it said (groups, destinations, a homography), whatever the format."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


class TrackFormatError(ValueError):
    """A track file that does not fit its format; says which file, line and column."""

    def __init__(self, path: Path | str, problem: str, line: int | None = None, column=None):
        where = str(path)
        if line is not None:
            where += f", line {line}"
        if column is not None:
            where += f", column {column}"
        super().__init__(f"{where}: {problem}")
        self.path = Path(path)
        self.line = line
        self.column = column
        self.problem = problem


@dataclass(frozen=True)
class Timing:
    """How the recording's clock was read: ``dt`` seconds between annotation steps; for a
    format of frame numbers, ``fps`` frames a second and ``frame_gap`` frames a step (the
    typical gap between annotated frames); ``how`` says in words what was chosen and why."""

    dt: float
    fps: float | None
    frame_gap: int | None
    how: str

    def to_dict(self) -> dict[str, Any]:
        return {"dt": self.dt, "fps": self.fps, "frame_gap": self.frame_gap, "how": self.how}


@dataclass(frozen=True, eq=False)
class Homography:
    """The 3 x 3 matrix of an ``H.txt``: homogeneous image coordinates to ground metres.

    ``to_world`` applies ``matrix`` to ``(a, b, 1)`` and divides by the third coordinate;
    ``to_image`` applies its inverse. The order of the image coordinates is the matrix's,
    which the ETH/BIWI release does not document (docs/crowd.md: for hotel, a is the row).
    """

    matrix: np.ndarray
    inverse: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        matrix = np.array(self.matrix, dtype=float)
        if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
            raise ValueError(f"a homography is a finite 3 x 3 matrix, got shape {matrix.shape}")
        if abs(np.linalg.det(matrix)) < 1e-300 or np.linalg.cond(matrix) > 1e15:
            raise ValueError("the homography is singular (it has no inverse)")
        matrix.flags.writeable = False
        inverse = np.linalg.inv(matrix)
        inverse.flags.writeable = False
        object.__setattr__(self, "matrix", matrix)
        object.__setattr__(self, "inverse", inverse)

    def to_world(self, image_points) -> np.ndarray:
        """Ground-plane metres (n, 2) of image points (n, 2)."""
        return _apply(self.matrix, image_points, "image_points")

    def to_image(self, world_points) -> np.ndarray:
        """Image coordinates (n, 2) of ground-plane points (n, 2) in metres."""
        return _apply(self.inverse, world_points, "world_points")


def _apply(matrix: np.ndarray, points, what: str) -> np.ndarray:
    xy = np.asarray(points, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"{what} must have shape (n, 2), got {xy.shape}")
    out = np.c_[xy, np.ones(len(xy))] @ matrix.T
    w = out[:, 2:]
    if (np.abs(w) < 1e-12).any():
        raise ValueError(f"{what} holds points the homography sends to infinity")
    return out[:, :2] / w


@dataclass(frozen=True, eq=False)
class Tracks:
    """Every row of a recording, sorted by time then id: ``times`` (s since the first
    row), ``ids`` (int64), ``positions`` ((m, 2) metres), ``step_index`` (annotation steps
    since the first row, ``round(t / dt)``), and where the format has them ``frames`` and
    ``velocities``. ``groups`` (tuples of ids), ``destinations`` ((k, 2) metres) and
    ``homography`` come from the files beside it (empty or None without them);
    ``warnings`` says what in those files was skipped or mended. Arrays are read-only.
    """

    name: str
    format: str
    times: np.ndarray
    ids: np.ndarray
    positions: np.ndarray
    timing: Timing
    frames: np.ndarray | None = None
    velocities: np.ndarray | None = None
    groups: tuple[tuple[int, ...], ...] = ()
    destinations: np.ndarray | None = None
    homography: Homography | None = None
    warnings: tuple[str, ...] = ()
    source: Path | None = None
    step_index: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        steps = np.rint(self.times / self.timing.dt).astype(np.int64)
        for arr in (self.times, self.ids, self.positions, steps, self.frames, self.velocities):
            if arr is not None:
                arr.flags.writeable = False
        object.__setattr__(self, "step_index", steps)

    @property
    def dt(self) -> float:
        """Seconds between annotation steps."""
        return self.timing.dt

    @property
    def n_rows(self) -> int:
        return int(self.ids.size)

    @property
    def pedestrians(self) -> np.ndarray:
        """The distinct track ids, sorted."""
        return np.unique(self.ids)

    @property
    def n_steps(self) -> int:
        """Annotation steps from the first row to the last, both included."""
        return int(self.step_index[-1]) + 1

    @property
    def annotated_steps(self) -> np.ndarray:
        """The distinct steps that hold at least one track, sorted."""
        return np.unique(self.step_index)

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def trajectory(self, track: int) -> tuple[np.ndarray, np.ndarray]:
        """``(times, positions)`` of one track, in time order."""
        rows = np.flatnonzero(self.ids == track)
        if rows.size == 0:
            raise KeyError(f"no track {track} in {self.name}")
        return self.times[rows], self.positions[rows]

    def instants(self) -> list[tuple[float, np.ndarray]]:
        """``[(t, rows)]`` for each distinct time, in order (rows index the arrays)."""
        cuts = np.flatnonzero(np.diff(self.times)) + 1
        groups = np.split(np.arange(self.times.size), cuts)
        return [(float(self.times[rows[0]]), rows) for rows in groups]

    def snapshots(self):
        """``(t, ids, positions)`` of each distinct time, in order: what an observer of the
        recording reports."""
        for t, rows in self.instants():
            yield t, self.ids[rows], self.positions[rows]

    def bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``((xmin, xmax), (ymin, ymax))`` of every position."""
        lo, hi = self.positions.min(axis=0), self.positions.max(axis=0)
        return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))
