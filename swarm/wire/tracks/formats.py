"""The main file of a recording, in each format, read strictly, and the format told from
the content.

- ``biwi``: ETH/BIWI ``obsmat.txt``, 8 numbers a row, ``frame id pos_x pos_z pos_y v_x v_z
  v_y`` (ground-plane columns 3 and 5, metres; velocities 6 and 8, m/s).
- ``plain``: ``frame id x y``, 4 numbers a row separated by tabs, spaces or commas: the
  files most trajectory-prediction code uses for the ETH and UCY scenes.
- ``csv``: a header, then rows; the columns ``t`` (or ``time``, seconds), ``id``, ``x``,
  ``y`` in any order (case does not matter), every other column ignored; ids that are not
  whole numbers (names) are numbered in the order they first appear.

Every flaw is a TrackFormatError naming the file, the 1-based line and column: a row of
the wrong width, text or NaN where a number belongs, a frame or id that is not a whole
non-negative number, one (frame, id) or (t, id) twice, no rows.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarm.wire.tracks.model import TrackFormatError

FORMATS = ("biwi", "plain", "csv")
OBSMAT_COLUMNS = ("frame_number", "pedestrian_id", "pos_x", "pos_z", "pos_y", "v_x", "v_z", "v_y")
PLAIN_COLUMNS = ("frame", "id", "x", "y")
CSV_NAMES = {"t": ("t", "time"), "id": ("id",), "x": ("x",), "y": ("y",)}
_SPLIT = re.compile(r"[,;\t ]+")
_WHOLE_TOLERANCE = 1e-6  # frame numbers and ids written as floats (1.0000000e+00)


@dataclass(frozen=True, eq=False)
class Rows:
    """One recording's rows as read, in file order: ``stamps`` are frame numbers (int64)
    when ``framed``, else seconds."""

    stamps: np.ndarray
    framed: bool
    ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray | None = None
    notes: tuple[str, ...] = ()


def sniff(text: str, path: Path | str) -> str:
    """The format of a main file, from its first row (see the module docstring)."""
    for number, line in enumerate(text.splitlines(), start=1):
        fields = _fields(line)
        if not fields or fields[0].startswith("#"):
            continue
        if not all(_is_number(f) for f in fields):
            return "csv"  # a header
        if len(fields) == len(OBSMAT_COLUMNS):
            return "biwi"
        if len(fields) == len(PLAIN_COLUMNS):
            return "plain"
        raise TrackFormatError(
            path,
            f"cannot tell the format: the first row has {len(fields)} numbers (obsmat.txt "
            f"has 8, 'frame id x y' 4; a CSV needs a header with t, id, x, y)",
            number,
        )
    raise TrackFormatError(path, "no rows: the file is empty")


def parse(text: str, path: Path | str, fmt: str) -> Rows:
    if fmt == "biwi":
        return parse_obsmat(text, path)
    if fmt == "plain":
        return parse_plain(text, path)
    if fmt == "csv":
        return parse_csv(text, path)
    raise ValueError(f"unknown track format {fmt!r}; known: {', '.join(FORMATS)}")


def parse_obsmat(text: str, path: Path | str = "obsmat.txt") -> Rows:
    table = _numeric_rows(text, path, OBSMAT_COLUMNS)
    frames = np.array([_whole(path, n, 1, row[0], OBSMAT_COLUMNS) for n, row in table])
    ids = np.array([_whole(path, n, 2, row[1], OBSMAT_COLUMNS) for n, row in table])
    values = np.array([row for _, row in table], dtype=float)
    _unique(path, [n for n, _ in table], frames, ids, "frame")
    return Rows(frames, True, ids, values[:, [2, 4]], values[:, [5, 7]])


def parse_plain(text: str, path: Path | str) -> Rows:
    table = _numeric_rows(text, path, PLAIN_COLUMNS)
    frames = np.array([_whole(path, n, 1, row[0], PLAIN_COLUMNS) for n, row in table])
    ids = np.array([_whole(path, n, 2, row[1], PLAIN_COLUMNS) for n, row in table])
    values = np.array([row for _, row in table], dtype=float)
    _unique(path, [n for n, _ in table], frames, ids, "frame")
    return Rows(frames, True, ids, values[:, 2:4])


def parse_csv(text: str, path: Path | str) -> Rows:
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip()), None)
    if start is None:
        raise TrackFormatError(path, "no rows: the file is empty")
    dialect = _dialect(lines[start])
    reader = csv.reader(io.StringIO("\n".join(lines[start:])), dialect)
    header = [h.strip().lower() for h in next(reader)]
    column = {}
    for name, aliases in CSV_NAMES.items():
        found = [i for i, h in enumerate(header) if h in aliases]
        if not found:
            raise TrackFormatError(
                path,
                f"the header has no column {' or '.join(aliases)} (it needs t, id, x, y; "
                f"got {', '.join(header)})",
                start + 1,
            )
        column[name] = found[0]
    numbers, times, names, xy = [], [], [], []
    for offset, row in enumerate(reader, start=start + 2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) < len(header):
            raise TrackFormatError(
                path, f"expected {len(header)} columns as the header, got {len(row)}", offset
            )
        numbers.append(offset)
        times.append(_number(path, offset, column["t"] + 1, row[column["t"]], "t"))
        names.append(row[column["id"]].strip())
        xy.append([_number(path, offset, column[c] + 1, row[column[c]], c) for c in ("x", "y")])
    if not numbers:
        raise TrackFormatError(path, "no rows after the header")
    ids, notes = _ids_of(names)
    stamps = np.array(times, dtype=float)
    _unique(path, numbers, stamps, ids, "t")
    return Rows(stamps, False, ids, np.array(xy, dtype=float), notes=notes)


# --------------------------------------------------------------------------------------
# Checks shared by the formats.


def _fields(line: str) -> list[str]:
    stripped = line.strip()
    return _SPLIT.split(stripped) if stripped else []


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _numeric_rows(
    text: str, path: Path | str, columns: Sequence[str]
) -> list[tuple[int, list[float]]]:
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = _fields(line)
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != len(columns):
            raise TrackFormatError(
                path, f"expected {len(columns)} columns ({' '.join(columns)}), got {len(fields)}",
                number,
            )  # fmt: skip
        rows.append(
            (number, [_number(path, number, c, f, columns[c - 1]) for c, f in enumerate(fields, 1)])
        )
    if not rows:
        raise TrackFormatError(path, "no rows: the file is empty")
    return rows


def _number(path: Path | str, line: int, column: int, text: str, name: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise TrackFormatError(
            path, f"{name}: {text.strip()[:40]!r} is not a number", line, column
        ) from None
    if not math.isfinite(value):
        raise TrackFormatError(
            path, f"{name}: {text.strip()[:40]!r} is not a finite number", line, column
        )
    return value


def _whole(path: Path | str, line: int, column: int, value: float, names) -> int:
    rounded = round(value)
    if rounded < 0 or abs(value - rounded) > _WHOLE_TOLERANCE:
        raise TrackFormatError(
            path, f"{names[column - 1]}: {value!r} is not a non-negative whole number", line, column
        )
    return int(rounded)


def _unique(path: Path | str, lines: list[int], stamps: np.ndarray, ids, what: str) -> None:
    """TrackFormatError at the first (stamp, id) pair seen before."""
    seen: dict[tuple[float, int], int] = {}
    for line, stamp, pid in zip(lines, stamps.tolist(), np.asarray(ids).tolist(), strict=True):
        first = seen.setdefault((stamp, pid), line)
        if first != line:
            raise TrackFormatError(
                path, f"id {pid} appears twice at {what} {stamp:g} (first on line {first})", line
            )


def _ids_of(names: list[str]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Whole-number ids as they are; names numbered 0, 1, ... as they first appear."""
    values = [_whole_or_none(name) for name in names]
    if all(v is not None for v in values):
        return np.array(values, dtype=np.int64), ()
    number: dict[str, int] = {}
    ids = np.array([number.setdefault(name, len(number)) for name in names], dtype=np.int64)
    return ids, (f"ids are names: numbered 0 to {len(number) - 1} in the order they appear",)


def _whole_or_none(text: str) -> int | None:
    try:
        value = float(text)
    except ValueError:
        return None
    if not math.isfinite(value) or value < 0 or abs(value - round(value)) > _WHOLE_TOLERANCE:
        return None
    return round(value)


def _dialect(header: str) -> type[csv.Dialect]:
    try:
        return csv.Sniffer().sniff(header, delimiters=",;\t ")
    except csv.Error:
        return csv.excel
