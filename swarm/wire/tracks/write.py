"""Writing tracks back in each format (conversions, and recordings made in code).

Numbers are written with Python's shortest exact repr, so a file read back gives the same
floats. A format of frame numbers needs frames: a recording read from one keeps its own;
one stamped in seconds gets ``round(t * fps)`` at ``fps`` (DEFAULT_FPS unless given).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarm.wire.tracks.model import Tracks
from swarm.wire.tracks.timing import DEFAULT_FPS


def frame_numbers(tracks: Tracks, fps: float | None = None) -> np.ndarray:
    if tracks.frames is not None and fps is None:
        return tracks.frames
    return np.rint(tracks.times * (fps or tracks.timing.fps or DEFAULT_FPS)).astype(np.int64)


def write_obsmat(tracks: Tracks, path: str | Path, *, fps: float | None = None) -> None:
    """``frame id pos_x pos_z pos_y v_x v_z v_y`` rows (velocities 0 when not known)."""
    frames = frame_numbers(tracks, fps)
    velocities = np.zeros_like(tracks.positions) if tracks.velocities is None else tracks.velocities
    lines = [
        f"{f} {i} {x!r} 0.0 {y!r} {u!r} 0.0 {v!r}"
        for f, i, (x, y), (u, v) in zip(
            frames.tolist(), tracks.ids.tolist(), tracks.positions.tolist(), velocities.tolist(),
            strict=True,
        )
    ]  # fmt: skip
    Path(path).write_text("\n".join(lines) + "\n")


def write_plain(
    tracks: Tracks, path: str | Path, *, fps: float | None = None, sep: str = "\t"
) -> None:
    """``frame id x y`` rows, as the ETH/UCY files of trajectory-prediction code."""
    frames = frame_numbers(tracks, fps)
    lines = [
        sep.join((str(f), str(i), repr(x), repr(y)))
        for f, i, (x, y) in zip(
            frames.tolist(), tracks.ids.tolist(), tracks.positions.tolist(), strict=True
        )
    ]
    Path(path).write_text("\n".join(lines) + "\n")


def write_csv(tracks: Tracks, path: str | Path) -> None:
    """A header ``t,id,x,y``, then one row a position (t in seconds)."""
    lines = ["t,id,x,y"] + [
        f"{t!r},{i},{x!r},{y!r}"
        for t, i, (x, y) in zip(
            tracks.times.tolist(), tracks.ids.tolist(), tracks.positions.tolist(), strict=True
        )
    ]
    Path(path).write_text("\n".join(lines) + "\n")


def write_annotations(tracks: Tracks, folder: str | Path) -> None:
    """The files beside a recording that it carries: ``info.txt`` (its clock, in the words
    swarm.wire.tracks.timing reads), ``groups.txt`` (one group's ids a line) and
    ``destinations.txt`` (``x y`` a line), the last two only when there is something."""
    folder = Path(folder)
    clock = f"The annotation has a timestep of {tracks.dt!r} seconds."
    if tracks.timing.fps is not None:
        clock = f"This sequence was shot at {tracks.timing.fps!r} fps. " + clock
    (folder / "info.txt").write_text(clock + "\n")
    if tracks.groups:
        lines = [" ".join(str(i) for i in group) for group in tracks.groups]
        (folder / "groups.txt").write_text("\n".join(lines) + "\n")
    if tracks.destinations is not None and len(tracks.destinations):
        lines = [f"{x!r} {y!r}" for x, y in np.asarray(tracks.destinations).tolist()]
        (folder / "destinations.txt").write_text("\n".join(lines) + "\n")
