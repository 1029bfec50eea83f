"""The particle tracks a planner needs, from the fusion service's published sets. No zenoh.

A ``TrackBook`` keeps the fused positions each CoherentSets message carries and, with the
labels of the final sets, gives the ``SetTracks`` the coherent strategy plans on
(docs/planning.md: which messages and particles it keeps)."""

from __future__ import annotations

import numpy as np

from planner.strategy import SetTracks
from swarm.wire.schemas import CoherentSets

__all__ = ["TrackBook"]


class TrackBook:
    """Fused positions of the tracked particles, one row per sets message, in time order.

    ``max_samples`` bounds memory: past it, every other sample is dropped (the reference
    stays), so a long run keeps a thinned track rather than growing without end.
    """

    def __init__(self, max_samples: int = 2000):
        if max_samples < 2:
            raise ValueError(f"max_samples must be at least 2, got {max_samples}")
        self.max_samples = max_samples
        self.ids: np.ndarray | None = None
        self._keep: np.ndarray | None = None  # rows of the message's ids that we track
        self._times: list[float] = []
        self._positions: list[np.ndarray] = []
        self.ignored = 0

    @property
    def samples(self) -> int:
        return len(self._times)

    @property
    def latest_t(self) -> float | None:
        return self._times[-1] if self._times else None

    def add(self, sets: CoherentSets) -> bool:
        """Record one sets message; False when it is ignored (no positions, or not newer)."""
        if sets.positions is None or (self._times and sets.t <= self._times[-1]):
            self.ignored += 1
            return False
        if self.ids is None:
            seen = np.all(np.isfinite(sets.positions), axis=1)
            if not seen.any():
                self.ignored += 1
                return False
            self.ids = sets.ids[seen]
            positions = sets.positions[seen]
        else:
            positions = self._aligned(sets)
        self._times.append(float(sets.t))
        self._positions.append(np.array(positions, dtype=float))
        if len(self._times) > self.max_samples:
            self._times = self._times[:1] + self._times[2::2]
            self._positions = self._positions[:1] + self._positions[2::2]
        return True

    def _aligned(self, sets: CoherentSets) -> np.ndarray:
        """This message's positions in the order of ``ids``; NaN for ids it lacks."""
        assert self.ids is not None
        out = np.full((self.ids.size, 2), np.nan)
        rows, found = _rows_of(sets.ids, self.ids)
        out[found] = sets.positions[rows[found]]
        return out

    def set_tracks(self, ids: np.ndarray, labels: np.ndarray) -> SetTracks:
        """The tracks with the labels of the fusion's sets (``labels[j]`` of ``ids[j]``).

        Tracked particles the sets do not label are left out. Raises ValueError when
        nothing is recorded yet or no tracked particle is labelled.
        """
        if self.ids is None or not self._times:
            raise ValueError("no fused positions recorded yet")
        rows, labelled = _rows_of(np.asarray(ids), self.ids)
        if not labelled.any():
            raise ValueError("the sets label none of the tracked particles")
        positions = np.stack(self._positions)[:, labelled]
        track_labels = np.asarray(labels)[rows[labelled]]
        return SetTracks(track_labels, positions, np.asarray(self._times))


def _rows_of(haystack: np.ndarray, needles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each needle, its row in ``haystack`` (any order, unique values) and whether it
    is there at all: ``(rows, found)``; ``rows`` is meaningful only where ``found``."""
    order = np.argsort(haystack, kind="stable")
    ordered = haystack[order]
    if ordered.size == 0:
        return np.zeros(needles.size, dtype=np.intp), np.zeros(needles.size, dtype=bool)
    where = np.clip(np.searchsorted(ordered, needles), 0, ordered.size - 1)
    return order[where], ordered[where] == needles
