"""What the fusion last published, frozen for its queries.

A query is answered from the last published sets and the estimator as it was when they
were made, never from the estimator being updated: ``Published`` holds the sets and a
shallow copy of the estimator (an update replaces the estimator's arrays, it never writes
into them, so the copy keeps the arrays of that update). Reading it needs no lock, so a
flood of large queries cannot hold the estimator up (their number of points is budgeted:
estimator.services.limits).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from estimator.blas import limited_blas
from estimator.online import OnlineCoherentSets
from swarm.wire.schemas import CoherentSets, SetsReply

CHUNK = 8192  # points labelled at a time


@dataclass(frozen=True, eq=False)
class Published:
    """The sets last published (None before the first) and the estimator that made them."""

    sets: CoherentSets | None = None
    model: OnlineCoherentSets | None = None

    @classmethod
    def of(cls, sets: CoherentSets | None, estimator: OnlineCoherentSets) -> Published:
        """Freeze ``estimator`` as it is now, beside ``sets`` (call between two updates)."""
        if sets is None:
            return cls()
        return cls(sets, copy.copy(estimator))

    def answer(self, points: np.ndarray | None) -> SetsReply:
        """The sets, and the labels of ``points`` if given (and there are sets)."""
        if self.sets is None or self.model is None or points is None:
            return SetsReply(self.sets)
        # As the estimator's updates: spinning BLAS threads would take the other core. In
        # chunks, so that the estimator's thread gets the interpreter between them.
        model = self.model
        with limited_blas(model.blas_threads):
            labels = [model.predict(points[i : i + CHUNK]) for i in range(0, len(points), CHUNK)]
        return SetsReply(self.sets, np.concatenate(labels) if labels else model.predict(points))
