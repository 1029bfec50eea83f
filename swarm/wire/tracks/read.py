"""``load_tracks(path)``: a recording from a file or a folder, whatever its format.

A folder holding ``obsmat.txt`` is an ETH/BIWI sequence; any other folder must hold one
track file (``.txt``, ``.csv`` or ``.tsv`` that is not one of the auxiliary files). The
format of the main file comes from its content (swarm.wire.tracks.formats); the files
beside it (``info.txt``, ``groups.txt``, ``destinations.txt``, ``H.txt``) are read
leniently (swarm.wire.tracks.auxiliary), and the timing follows swarm.wire.tracks.timing.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from swarm.wire.tracks import auxiliary, formats, timing
from swarm.wire.tracks.model import Timing, TrackFormatError, Tracks

log = logging.getLogger(__name__)

OBSMAT = "obsmat.txt"
INFO, GROUPS, DESTINATIONS, HOMOGRAPHY = "info.txt", "groups.txt", "destinations.txt", "H.txt"
TRACK_SUFFIXES = (".txt", ".csv", ".tsv")
_NOT_TRACKS = {INFO, GROUPS, DESTINATIONS, HOMOGRAPHY, "static.txt", "readme.txt"}


def main_file(path: str | Path) -> Path:
    """The track file of ``path`` (a file, or a folder as the module docstring says)."""
    path = Path(path)
    if not path.exists():
        raise TrackFormatError(path, "no such file or folder")
    if path.is_file():
        return path
    if (path / OBSMAT).is_file():
        return path / OBSMAT
    candidates = sorted(
        p
        for p in path.iterdir()
        if p.is_file()
        and p.suffix.lower() in TRACK_SUFFIXES
        and p.name.lower() not in _NOT_TRACKS
        and not p.name.lower().startswith("h-")
    )
    if not candidates:
        raise TrackFormatError(path, "no track file in the folder (obsmat.txt, *.txt, *.csv)")
    if len(candidates) > 1:
        names = ", ".join(p.name for p in candidates)
        raise TrackFormatError(path, f"several track files ({names}): give the one to read")
    return candidates[0]


def load_tracks(path: str | Path, *, fps: float | None = None, dt: float | None = None) -> Tracks:
    """Read a recording (see the module docstring). ``fps`` and ``dt`` override what the
    data says of its clock. TrackFormatError for a main file that does not fit its format;
    flaws in the auxiliary files are ``Tracks.warnings`` (and logged), never errors."""
    main = main_file(path)
    folder = main.parent
    text = main.read_text(encoding="utf-8", errors="replace")
    fmt = formats.sniff(text, main)
    rows = formats.parse(text, main, fmt)
    warnings = list(rows.notes)
    stated = timing.Stated()
    if (folder / INFO).is_file():
        stated = timing.read_info(_text(folder / INFO))
    if rows.framed:
        clock = timing.frame_timing(rows.stamps, stated, fps=fps, dt=dt)
        assert clock.fps is not None
        times = (rows.stamps - rows.stamps.min()) / clock.fps
    else:
        if fps is not None:
            warnings.append(f"{main.name}: --fps is for frame numbers; this file has times")
        clock = timing.time_timing(rows.stamps, dt=dt)
        times = rows.stamps - rows.stamps.min()
    groups: tuple[tuple[int, ...], ...] = ()
    destinations = homography = None
    if (folder / GROUPS).is_file():
        groups, more = auxiliary.read_groups(_text(folder / GROUPS), folder / GROUPS)
        warnings += more
    if (folder / DESTINATIONS).is_file():
        destinations, more = auxiliary.read_destinations(
            _text(folder / DESTINATIONS), folder / DESTINATIONS
        )
        warnings += more
    if (folder / HOMOGRAPHY).is_file():
        homography, more = auxiliary.read_homography(
            _text(folder / HOMOGRAPHY), folder / HOMOGRAPHY
        )
        warnings += more
    order = np.lexsort((rows.ids, times))
    name = folder.name if main.name == OBSMAT else main.stem
    tracks = Tracks(
        name=name,
        format=fmt,
        times=np.ascontiguousarray(times[order], dtype=float),
        ids=np.ascontiguousarray(rows.ids[order], dtype=np.int64),
        positions=np.ascontiguousarray(rows.positions[order], dtype=float),
        timing=clock,
        frames=rows.stamps[order].astype(np.int64) if rows.framed else None,
        velocities=None if rows.velocities is None else rows.velocities[order],
        groups=groups,
        destinations=destinations,
        homography=homography,
        warnings=tuple(warnings),
        source=main,
    )
    log.info("%s (%s): %d rows, %d tracks; timing: %s", main, fmt, tracks.n_rows,
             tracks.pedestrians.size, clock.how)  # fmt: skip
    for warning in warnings:
        log.warning("%s", warning)
    return tracks


def tracks_from_arrays(
    name: str,
    times: np.ndarray,
    ids: np.ndarray,
    positions: np.ndarray,
    *,
    dt: float,
    groups: tuple[tuple[int, ...], ...] = (),
    destinations: np.ndarray | None = None,
) -> Tracks:
    """Tracks made in code (tests, conversions): rows in any order, times in seconds."""
    times = np.asarray(times, dtype=float)
    order = np.lexsort((np.asarray(ids), times))
    return Tracks(
        name=name,
        format="arrays",
        times=times[order] - times.min(),
        ids=np.asarray(ids, dtype=np.int64)[order],
        positions=np.asarray(positions, dtype=float).reshape(-1, 2)[order],
        timing=Timing(float(dt), None, None, f"dt {dt:g} s (given)"),
        groups=groups,
        destinations=destinations,
    )


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8", errors="replace")


def add_timing_arguments(parser: argparse.ArgumentParser) -> None:
    """``--fps`` and ``--dt``: the recording's clock, when what it says is wrong or missing."""
    parser.add_argument(
        "--fps", type=float, help="frames per second of the frame numbers (default: stated "
        "in info.txt, else from the typical frame gap and the step, else 25)"
    )  # fmt: skip
    parser.add_argument(
        "--dt", type=float, help="seconds between annotation steps (default: stated in "
        "info.txt, else from the typical gap)"
    )  # fmt: skip
