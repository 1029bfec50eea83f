"""The coherent sets a fusion service publishes, as a test receives them: grouped by world
time, waited on with a timeout, and compared field by field."""

from __future__ import annotations

import threading
from collections import defaultdict

import numpy as np

from support.resilience import TIMEOUT
from swarm.wire import schemas


class SetsRecorder:
    """Every CoherentSets published, grouped by world time."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_t: dict[float, list[schemas.CoherentSets]] = defaultdict(list)

    def on_sample(self, sample) -> None:
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.by_t[sets.t].append(sets)
            self.cond.notify_all()

    def wait(self, predicate, what: str, timeout: float = TIMEOUT) -> None:
        """Wait until ``predicate(by_t)``; fails the test after ``timeout`` s."""
        assert self.try_wait(predicate, timeout), (
            f"{what} within {timeout} s; sets at {len(self.by_t)} times"
        )

    def try_wait(self, predicate, timeout: float = TIMEOUT) -> bool:
        """Wait until ``predicate(by_t)`` or ``timeout`` s; whether it came true."""
        with self.cond:
            return self.cond.wait_for(lambda: predicate(self.by_t), timeout)

    def snapshot(self) -> dict[float, list[schemas.CoherentSets]]:
        with self.cond:
            return {t: list(sets) for t, sets in self.by_t.items()}


def differences(a: schemas.CoherentSets, b: schemas.CoherentSets) -> list[str]:
    """What differs between two sets for one world time (nothing, if all is well)."""
    out = []
    for name in ("ids", "labels", "eigenvalues", "positions"):
        if not np.array_equal(getattr(a, name), getattr(b, name), equal_nan=name == "positions"):
            out.append(name)
    for name in ("step", "n_observed"):
        if getattr(a, name) != getattr(b, name):
            out.append(f"{name} {getattr(a, name)} != {getattr(b, name)}")
    if set(a.source_stamps) != set(b.source_stamps):
        out.append(f"sources {sorted(a.source_stamps)} != {sorted(b.source_stamps)}")
    return out
