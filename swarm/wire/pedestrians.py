"""Pedestrian tracks in the ETH/BIWI (EWAP) format: parse a sequence folder, no zenoh.

A sequence folder holds (only ``obsmat.txt`` is required):

- ``obsmat.txt``: one row per (frame, pedestrian), 8 whitespace-separated numbers
  ``frame id pos_x pos_z pos_y v_x v_z v_y``. Positions are metres and velocities m/s on
  the ground plane; ``pos_z`` and ``v_z`` are not used. The ground-plane coordinates are
  columns 3 and 5 (1-based), which become ``positions[:, 0]`` (x) and ``[:, 1]`` (y).
  Frames without any pedestrian are simply absent (the time axis has holes).
- ``H.txt``: the 3 x 3 homography between image and ground plane (:class:`Homography`).
- ``groups.txt``: one line per group of pedestrians who walked together (their ids).
- ``info.txt``: the creators' note; its "shot at N fps" gives the video frame rate.

Timing comes from the frame numbers. The annotation step (in frames) is the greatest
common divisor of the gaps between distinct annotated frames (10 in ``hotel``: frames 1,
11, 21, ...); the frame rate is the ``fps`` argument, else the one ``info.txt`` states,
else :data:`DEFAULT_FPS` (25, that of the ETH/BIWI videos). Then ``dt`` = step / fps
(0.4 s in ``hotel``), ``step_index`` = (frame - first frame) / step, and ``time`` =
(frame - first frame) / fps, so the first annotated frame is t = 0. A frame number that
is not on the step grid cannot happen (the step divides every gap) and a missing frame is
just a step nobody was seen in.

Every parsing error is a :class:`PedestrianFormatError` (a ValueError) that names the
file, the 1-based line and, where it applies, the 1-based column: a row with the wrong
number of columns, text (or NaN, inf) where a number belongs, a frame or id that is not a
non-negative whole number, a (frame, id) pair given twice, an empty file.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import reduce
from pathlib import Path

import numpy as np

OBSMAT = "obsmat.txt"
HOMOGRAPHY = "H.txt"
GROUPS = "groups.txt"
INFO = "info.txt"

OBSMAT_COLUMNS = 8
COLUMN_NAMES = ("frame_number", "pedestrian_id", "pos_x", "pos_z", "pos_y", "v_x", "v_z", "v_y")
DEFAULT_FPS = 25.0
"""Video frame rate of the ETH/BIWI sequences, used when neither the caller nor
``info.txt`` gives one."""

_FPS_TEXT = re.compile(r"(\d+(?:\.\d+)?)\s*fps", re.IGNORECASE)
_WHOLE_TOLERANCE = 1e-6  # frame numbers and ids are written as floats (1.0000000e+00)


class PedestrianFormatError(ValueError):
    """A sequence file that does not fit its format; says which file, line and column."""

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


# --------------------------------------------------------------------------------------
# The homography.


@dataclass(frozen=True, eq=False)
class Homography:
    """The 3 x 3 matrix of ``H.txt``: homogeneous image coordinates to ground metres.

    ``to_world`` applies ``matrix`` to ``(a, b, 1)`` and divides by the third coordinate;
    ``to_image`` applies its inverse to ``(x, y, 1)``. The image coordinates are in the
    order the matrix uses, which the ETH/BIWI release does not document: for ``hotel``
    ``to_image`` of every annotated position is a whole pixel (to 1e-4) with ``a`` in
    107..518 and ``b`` in 2..720 of the 576 x 720 video, so there ``a`` is the row and
    ``b`` the column (the annotators clicked pixels; the positions are their images).
    """

    matrix: np.ndarray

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

    inverse: np.ndarray = field(init=False, repr=False)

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


# --------------------------------------------------------------------------------------
# The sequence.


@dataclass(frozen=True, eq=False)
class PedestrianSequence:
    """One sequence: every annotated (frame, pedestrian) row, sorted by frame then id.

    Per row: ``frames`` (int64), ``ids`` (int64), ``positions`` (float, metres, (m, 2):
    x = pos_x, y = pos_y), ``velocities`` (m/s, (m, 2)), ``step_index`` (int64, annotation
    steps since the first annotated frame) and ``times`` (seconds since it). Arrays are
    read-only. ``groups`` are the lines of ``groups.txt`` (tuples of ids; empty without
    the file), ``homography`` None without ``H.txt``.
    """

    name: str
    frames: np.ndarray
    ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    fps: float
    frame_step: int
    groups: tuple[tuple[int, ...], ...] = ()
    homography: Homography | None = None
    step_index: np.ndarray = field(init=False, repr=False)
    times: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        first = int(self.frames[0])
        steps = (self.frames - first) // self.frame_step
        times = (self.frames - first) / self.fps
        for arr in (self.frames, self.ids, self.positions, self.velocities, steps, times):
            arr.flags.writeable = False
        object.__setattr__(self, "step_index", steps)
        object.__setattr__(self, "times", times)

    @property
    def dt(self) -> float:
        """Seconds between annotation steps (frame_step / fps)."""
        return self.frame_step / self.fps

    @property
    def n_rows(self) -> int:
        return int(self.ids.size)

    @property
    def pedestrians(self) -> np.ndarray:
        """The distinct pedestrian ids, sorted."""
        return np.unique(self.ids)

    @property
    def n_steps(self) -> int:
        """Annotation steps from the first annotated frame to the last, both included."""
        return int(self.step_index[-1]) + 1

    @property
    def annotated_steps(self) -> np.ndarray:
        """The distinct steps that hold at least one pedestrian, sorted."""
        return np.unique(self.step_index)

    def time_of_step(self, step) -> np.ndarray | float:
        return np.asarray(step) * self.dt

    def trajectory(self, pedestrian: int) -> tuple[np.ndarray, np.ndarray]:
        """``(times, positions)`` of one pedestrian, in time order."""
        rows = np.flatnonzero(self.ids == pedestrian)
        if rows.size == 0:
            raise KeyError(f"no pedestrian {pedestrian} in {self.name}")
        return self.times[rows], self.positions[rows]

    def frame_rows(self) -> list[tuple[int, np.ndarray]]:
        """``[(step, rows)]`` for each annotated step, in order (rows index the arrays)."""
        steps = self.step_index
        cuts = np.flatnonzero(np.diff(steps)) + 1
        return [(int(steps[r[0]]), r) for r in np.split(np.arange(steps.size), cuts)]

    def bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``((xmin, xmax), (ymin, ymax))`` of every annotated position."""
        lo, hi = self.positions.min(axis=0), self.positions.max(axis=0)
        return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


# --------------------------------------------------------------------------------------
# Parsing.


REPOSITORY_ROOT = Path(__file__).resolve().parents[2]


def resolve_folder(folder: str | Path) -> Path:
    """``folder`` as given when it exists (or is absolute); a relative one that does not
    exist from the current directory is looked up from the repository root, so that
    ``../shared/data/eth_biwi/hotel`` in deploy/hotel.toml works from any directory."""
    path = Path(folder)
    if path.is_absolute() or path.exists():
        return path
    candidate = REPOSITORY_ROOT / path
    return candidate if candidate.exists() else path


def load_sequence(folder: str | Path, *, fps: float | None = None) -> PedestrianSequence:
    """Read a sequence folder (see the module docstring); PedestrianFormatError if malformed.

    A relative ``folder`` missing from the current directory is looked up from the
    repository root (:func:`resolve_folder`)."""
    folder = resolve_folder(folder)
    obsmat = folder / OBSMAT
    if not obsmat.is_file():
        raise PedestrianFormatError(obsmat, "missing (a sequence folder needs obsmat.txt)")
    table = parse_obsmat(obsmat.read_text(encoding="utf-8", errors="replace"), obsmat)
    info = folder / INFO
    if fps is None and info.is_file():
        fps = fps_from_info(info.read_text(encoding="utf-8", errors="replace"))
    fps = DEFAULT_FPS if fps is None else float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    h_path = folder / HOMOGRAPHY
    homography = parse_homography(h_path.read_text(), h_path) if h_path.is_file() else None
    g_path = folder / GROUPS
    groups = parse_groups(g_path.read_text(), g_path) if g_path.is_file() else ()
    return sequence_from_table(table, folder.name, fps=fps, groups=groups, homography=homography)


def sequence_from_table(
    table: np.ndarray,
    name: str,
    *,
    fps: float = DEFAULT_FPS,
    groups: tuple[tuple[int, ...], ...] = (),
    homography: Homography | None = None,
) -> PedestrianSequence:
    """A sequence from an already checked (m, 8) obsmat table (any row order)."""
    frames = np.rint(table[:, 0]).astype(np.int64)
    ids = np.rint(table[:, 1]).astype(np.int64)
    order = np.lexsort((ids, frames))
    frames, ids, table = frames[order], ids[order], table[order]
    distinct = np.unique(frames)
    gaps = np.diff(distinct)
    frame_step = int(reduce(math.gcd, gaps.tolist(), 0)) or 1
    return PedestrianSequence(
        name=name,
        frames=frames,
        ids=ids,
        positions=np.ascontiguousarray(table[:, [2, 4]]),
        velocities=np.ascontiguousarray(table[:, [5, 7]]),
        fps=float(fps),
        frame_step=frame_step,
        groups=groups,
        homography=homography,
    )


def parse_obsmat(text: str, path: str | Path = OBSMAT) -> np.ndarray:
    """The (m, 8) float table of an obsmat text, checked row by row.

    Blank lines are skipped. Refused, naming line and column: a row without exactly 8
    columns, a value that is not a finite number, a frame number or id that is not a
    non-negative whole number, a (frame, id) pair seen before; and a text without rows.
    """
    rows: list[list[float]] = []
    seen: dict[tuple[int, int], int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != OBSMAT_COLUMNS:
            raise PedestrianFormatError(
                path,
                f"expected {OBSMAT_COLUMNS} columns ({' '.join(COLUMN_NAMES)}), got {len(fields)}",
                number,
            )
        values = [_number(path, number, col, text_) for col, text_ in enumerate(fields, 1)]
        frame = _whole(path, number, 1, values[0], fields[0])
        pid = _whole(path, number, 2, values[1], fields[1])
        first = seen.setdefault((frame, pid), number)
        if first != number:
            raise PedestrianFormatError(
                path,
                f"pedestrian {pid} appears twice in frame {frame} (first on line {first})",
                number,
            )
        rows.append(values)
    if not rows:
        raise PedestrianFormatError(path, "no rows: the file is empty")
    return np.array(rows, dtype=float)


def _number(path, line: int, column: int, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise PedestrianFormatError(
            path, f"{COLUMN_NAMES[column - 1]}: {text[:40]!r} is not a number", line, column
        ) from None
    if not math.isfinite(value):
        raise PedestrianFormatError(
            path, f"{COLUMN_NAMES[column - 1]}: {text[:40]!r} is not a finite number", line, column
        )
    return value


def _whole(path, line: int, column: int, value: float, text: str) -> int:
    rounded = round(value)
    if rounded < 0 or abs(value - rounded) > _WHOLE_TOLERANCE:
        raise PedestrianFormatError(
            path,
            f"{COLUMN_NAMES[column - 1]}: {text[:40]!r} is not a non-negative whole number",
            line,
            column,
        )
    return int(rounded)


def parse_homography(text: str, path: str | Path = HOMOGRAPHY) -> Homography:
    """The homography of an ``H.txt`` text: 3 lines of 3 finite numbers."""
    lines = [(n, line.split()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if len(lines) != 3:
        raise PedestrianFormatError(path, f"expected 3 rows of 3 numbers, got {len(lines)} rows")
    matrix = []
    for number, fields in lines:
        if len(fields) != 3:
            raise PedestrianFormatError(path, f"expected 3 columns, got {len(fields)}", number)
        row = []
        for col, item in enumerate(fields, 1):
            try:
                value = float(item)
            except ValueError:
                raise PedestrianFormatError(
                    path, f"{item[:40]!r} is not a number", number, col
                ) from None
            if not math.isfinite(value):
                raise PedestrianFormatError(path, f"{item!r} is not finite", number, col)
            row.append(value)
        matrix.append(row)
    try:
        return Homography(np.array(matrix))
    except ValueError as exc:
        raise PedestrianFormatError(path, str(exc)) from None


def parse_groups(text: str, path: str | Path = GROUPS) -> tuple[tuple[int, ...], ...]:
    """The groups of a ``groups.txt`` text: each non-blank line, the ids on it."""
    groups = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        members = []
        for col, item in enumerate(fields, 1):
            try:
                value = float(item)
            except ValueError:
                raise PedestrianFormatError(
                    path, f"{item[:40]!r} is not a pedestrian id", number, col
                ) from None
            if not math.isfinite(value) or value < 0 or abs(value - round(value)) > 1e-6:
                raise PedestrianFormatError(
                    path, f"{item[:40]!r} is not a pedestrian id", number, col
                )
            members.append(round(value))
        if len(set(members)) != len(members):
            raise PedestrianFormatError(path, "a group lists one id twice", number)
        groups.append(tuple(members))
    return tuple(groups)


def fps_from_info(text: str) -> float | None:
    """The frame rate an ``info.txt`` states ("shot at 25 fps"), or None."""
    shot = re.search(r"shot at\s+(\d+(?:\.\d+)?)\s*fps", text, re.IGNORECASE)
    match = shot or _FPS_TEXT.search(text)
    if match is None:
        return None
    value = float(match.group(1))
    return value if value > 0 else None
