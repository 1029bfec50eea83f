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
from swarm.wire.schemas import MAX_PROBABILITIES, CoherentSets, SetsReply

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

    def answer(self, points: np.ndarray | None, probabilities: bool = False) -> SetsReply:
        """The sets, and the labels of ``points`` if given (and there are sets), with each
        point's probability of every set if asked (ValueError when they would not fit in
        one reply: ask for fewer points)."""
        if self.sets is None or self.model is None or points is None:
            return SetsReply(self.sets)
        model = self.model
        if probabilities and len(points) * self.sets.n_sets > MAX_PROBABILITIES:
            raise ValueError(
                f"probabilities of {len(points)} points x {self.sets.n_sets} sets exceed "
                f"{MAX_PROBABILITIES} values: ask for fewer points"
            )
        # As the estimator's updates: spinning BLAS threads would take the other core. In
        # chunks, so that the estimator's thread gets the interpreter between them.
        labels, proba = [], []
        with limited_blas(model.blas_threads):
            for i in range(0, len(points), CHUNK):
                if probabilities:
                    chunk = model.predict_proba(points[i : i + CHUNK])
                    proba.append(chunk.astype(np.float32))
                    labels.append(chunk.argmax(axis=1))
                else:
                    labels.append(model.predict(points[i : i + CHUNK]))
        if not labels:  # no points: the estimator still checks their shape
            labels.append(model.predict(points))
            if probabilities:
                proba.append(np.zeros((0, self.sets.n_sets), np.float32))
        return SetsReply(
            self.sets, np.concatenate(labels), np.concatenate(proba) if probabilities else None
        )
