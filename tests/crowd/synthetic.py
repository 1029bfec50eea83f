"""Small synthetic sequences in the ETH/BIWI format, for the crowd tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def obsmat_line(frame: int, pid: int, x: float, y: float, vx=0.0, vy=0.0) -> str:
    values = (frame, pid, x, 0.0, y, vx, 0.0, vy)
    return " ".join(f"{v: .7e}" for v in values)


def write_sequence(
    folder: Path,
    rows,
    *,
    groups=(),
    homography: np.ndarray | None = None,
    info: str | None = None,
) -> Path:
    """A sequence folder from ``rows`` of (frame, id, x, y)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "obsmat.txt").write_text(
        "\n".join(obsmat_line(int(f), int(i), float(x), float(y)) for f, i, x, y in rows) + "\n"
    )
    if groups:
        (folder / "groups.txt").write_text("\n".join(" ".join(map(str, g)) for g in groups) + "\n")
    if homography is not None:
        (folder / "H.txt").write_text(
            "\n".join(" ".join(f"{v: .7e}" for v in row) for row in homography) + "\n"
        )
    if info is not None:
        (folder / "info.txt").write_text(info)
    return folder


def three_streams(
    per_stream: int = 12,
    *,
    frame_step: int = 10,
    stagger: int = 3,
    still: bool = True,
    start_frame: int = 1,
    still_steps: int = 20,
):
    """Rows (frame, id, x, y) of a synthetic street, 0.4 s steps at 25 fps:

    - stream A: people entering at the bottom (y = -8) walking up at 1.4 m/s, x ~ 3;
    - stream B: people entering at the top (y = +4) walking down at 1.4 m/s, x ~ 1;
    - stream C (``still``): people standing at a stop, x ~ -2, y ~ -4 (a few cm of jitter);

    each person appears ``stagger`` steps after the previous one of its stream and stays
    9 steps (walkers cross about 5 m; then they are gone), so no snapshot holds everyone.
    Ids: A 1.., B 101.., C 201... Returns the rows and the ids of each stream.
    """
    rng = np.random.default_rng(7)
    rows = []
    streams = {"A": [], "B": [], "C": []}
    for k in range(per_stream):
        for name, base, x0, y0, vy in (("A", 1, 3.0, -8.0, 1.4), ("B", 101, 1.0, 4.0, -1.4)):
            pid = base + k
            streams[name].append(pid)
            x = x0 + rng.normal(0, 0.15)
            for step in range(9):
                s = k * stagger + step
                rows.append((start_frame + frame_step * s, pid, x, y0 + vy * 0.4 * step))
        if still:
            pid = 201 + k
            streams["C"].append(pid)
            x, y = -2.0 + rng.normal(0, 0.3), -4.0 + rng.normal(0, 0.5)
            for step in range(still_steps):
                s = k * stagger + step
                jitter = rng.normal(0, 0.02, size=2)
                rows.append((start_frame + frame_step * s, pid, x + jitter[0], y + jitter[1]))
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows, streams


def queue_scene(rng: np.random.Generator, *, per_stream: int = 14, duration: float = 120.0):
    """Rows (frame, id, x, y) of a slow queue, 0.4 s steps at 25 fps, built so that playing
    it backwards swaps its entries and exits:

    - stream E (ids 1..): people come in at the left edge (x = -12) at 8-60 s and shuffle
      right at 0.1 m/s, still in view at the end;
    - stream X (ids 101..): E mirrored in space and time: in view from the start at
      x = 0.8-6, shuffling right at 0.1 m/s until they leave at the right edge (x = 12);
    - stream W (ids 201..): people standing at (0, 6) the whole time (a few cm of jitter).
    """
    times = np.arange(0.0, duration + 1e-9, 0.4)
    rows, streams = [], {"E": [], "X": [], "W": []}
    for k in range(per_stream):
        arrive = rng.uniform(8.0, 60.0)
        y = rng.uniform(-3.0, -1.0)
        for name, base, sign in (("E", 1, 1.0), ("X", 101, -1.0)):
            pid = base + k
            streams[name].append(pid)
            for t in times:
                # X(t) is E(duration - t) mirrored in x: x -> -x.
                s = t if sign > 0 else duration - t
                if s < arrive:
                    continue
                x = -12.0 + 0.1 * (s - arrive)
                rows.append((round(25 * t), pid, sign * x, y if sign > 0 else -y))
        pid = 201 + k
        streams["W"].append(pid)
        home = np.array([0.0, 6.0]) + rng.normal(0.0, 0.5, size=2)
        for t in times:
            x, yy = home + rng.normal(0.0, 0.02, size=2)
            rows.append((round(25 * t), pid, x, yy))
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows, streams
