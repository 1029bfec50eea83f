"""The clock of a recording: seconds per annotation step, and frames per second when the
rows carry frame numbers, read from what the data says and checked against it.

A recording annotated at regular steps has one gap between consecutive annotated frames
(or times) far more often than any other; a few irregular gaps (an odd frame, an edit)
and dropped frames (gaps of two or three steps) do not change that typical gap, where
the greatest common divisor of the gaps would fall to 1 at the first odd one. The rules,
in order: what the caller gives (``--fps``, ``--dt``), else what ``info.txt`` states
("shot at 25 fps", "a timestep of 0.4 seconds", "annotated at 2.5 fps"), is taken as it
is; the missing one of the pair follows from the typical gap; with neither, frames are
taken at DEFAULT_FPS (that of the ETH/BIWI and UCY videos). ``Timing.how`` says which
applied.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from swarm.wire.tracks.model import Timing

DEFAULT_FPS = 25.0
"""Frame rate assumed for frame numbers when nothing states one (ETH/BIWI and UCY)."""
AGREEMENT = 0.05  # relative difference between a stated step and the data's, still "agrees"

_NUMBER = r"(\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)"
_SHOT_AT = re.compile(rf"shot at\s+{_NUMBER}\s*fps", re.IGNORECASE)
_TIMESTEP = re.compile(rf"time\s*step of\s+{_NUMBER}\s*s", re.IGNORECASE)
_ANNOTATED_AT = re.compile(rf"annotat\w*\s+(?:was\s+)?done\s+at\s+{_NUMBER}\s*fps", re.I)


@dataclass(frozen=True)
class Stated:
    """What a sequence's ``info.txt`` says of its clock (None where it says nothing)."""

    fps: float | None = None
    dt: float | None = None


def read_info(text: str) -> Stated:
    """The frame rate ("shot at 25 fps") and annotation step ("a timestep of 0.4 seconds",
    or "annotation was done at 2.5 fps") an ``info.txt`` states."""
    fps = _positive(_SHOT_AT.search(text))
    dt = _positive(_TIMESTEP.search(text))
    if dt is None:
        rate = _positive(_ANNOTATED_AT.search(text))
        dt = None if rate is None else 1.0 / rate
    return Stated(fps, dt)


def _positive(match: re.Match[str] | None) -> float | None:
    if match is None:
        return None
    value = float(match.group(1))
    return value if value > 0 else None


@dataclass(frozen=True)
class Gaps:
    """The gaps between consecutive distinct stamps: the typical one, its share, and how
    many are neither it nor a whole multiple of it (irregular)."""

    typical: float
    share: float
    irregular: int
    count: int

    def describe(self, unit: str) -> str:
        text = f"typical gap {self.typical:g} {unit} ({100 * self.share:.1f}% of {self.count})"
        if self.irregular:
            text += f", {self.irregular} irregular"
        return text


def typical_gap(stamps: np.ndarray, quantum: float = 1.0) -> Gaps | None:
    """The most frequent gap between consecutive distinct ``stamps`` (rounded to
    ``quantum``: 1 for frame numbers); None with fewer than two stamps."""
    distinct = np.unique(stamps)
    if distinct.size < 2:
        return None
    gaps = np.rint(np.diff(distinct) / quantum).astype(np.int64)
    values, counts = np.unique(gaps[gaps > 0], return_counts=True)
    if values.size == 0:
        return None
    typical = int(values[np.argmax(counts)])  # ties: the smallest gap
    multiple = gaps % typical == 0
    return Gaps(
        typical=typical * quantum,
        share=float(counts.max() / gaps.size),
        irregular=int((~multiple).sum()),
        count=int(gaps.size),
    )


def frame_timing(
    frames: np.ndarray, stated: Stated, *, fps: float | None = None, dt: float | None = None
) -> Timing:
    """The timing of rows stamped with frame numbers (see the module docstring)."""
    gaps = typical_gap(frames)
    gap = 1 if gaps is None else int(gaps.typical)
    facts = [] if gaps is None else [gaps.describe("frames")]
    if fps is not None or dt is not None:  # given: what info.txt says is what is disputed
        fps_source = None if fps is None else "given"
        dt_source = None if dt is None else "given"
    else:
        fps, dt = stated.fps, stated.dt
        fps_source = None if fps is None else "stated in info.txt"
        dt_source = None if dt is None else "stated in info.txt"
    if fps is not None and dt is None:
        dt, dt_source = gap / fps, "the typical gap / fps"
    elif dt is not None and fps is None:
        fps, fps_source = gap / dt, "the typical gap / dt"
    elif fps is None and dt is None:
        fps, fps_source = DEFAULT_FPS, "assumed: nothing states a frame rate"
        dt, dt_source = gap / fps, "the typical gap / fps"
    assert fps is not None and dt is not None
    _check_positive(fps=fps, dt=dt)
    if not math.isclose(gap / fps, dt, rel_tol=AGREEMENT):
        facts.append(
            f"the typical gap is {gap / fps:g} s at {fps:g} fps, not the {dt:g} s step: "
            "times follow the frame rate"
        )
    how = f"dt {dt:g} s ({dt_source}), {fps:g} fps ({fps_source}); " + "; ".join(facts)
    return Timing(dt=float(dt), fps=float(fps), frame_gap=gap, how=how.rstrip("; "))


def time_timing(times: np.ndarray, *, dt: float | None = None) -> Timing:
    """The timing of rows stamped in seconds: the step given, else the typical gap (to the
    millisecond)."""
    gaps = typical_gap(times, quantum=1e-3)
    if dt is not None:
        _check_positive(dt=dt)
        how = f"dt {dt:g} s (given)"
        if gaps is not None:
            how += f"; {gaps.describe('s')}"
        return Timing(float(dt), None, None, how)
    if gaps is None:
        return Timing(1.0, None, None, "dt 1 s (assumed: the recording has a single time)")
    return Timing(gaps.typical, None, None, f"dt {gaps.typical:g} s ({gaps.describe('s')})")


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{name} must be a positive number, got {value}")
