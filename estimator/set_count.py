"""How many coherent sets: the count read from the operator's spectrum, held against flicker.

The criterion (``spectral_count``). A coherent set is a set whose indicator the operator
nearly keeps: k sets that hardly disperse make k eigenvalues rho^2 near 1 (the constant
function, which the operator always keeps, among them), and the next ones fall away. So the
number of sets is the number of eigenvalues before a spectral gap, as Froyland,
Santitissadeekorn and Monahan (Chaos, 2010) read it for finite-time coherent sets and von
Luxburg (A tutorial on spectral clustering, Statistics and Computing, 2007, Sec. 8.3) states
the eigengap heuristic. Two choices are ours:

- Hierarchy: a flow may have gaps at several levels (the Bickley jet's jet splits the
  domain in two, a large gap after 2; its nine cells make another after 9). The count is the
  LARGEST k in 2..max_sets whose gap is at least ``GAP_FRACTION`` (one half) of the largest
  gap: the finest partition whose sets are as clearly separated as the clearest split.
- The constant function. A centred operator (centre=True, the d3s/deeptime convention)
  has removed it; its eigenvalue is put back as 1 so both conventions count the same sets.

One setting for every flow: ``GAP_FRACTION = 0.5``, chosen on the double gyre, the Bickley
jet, the tank gyre and the stirred cells of 3, 4 and 5 (robots.flows.MixedCells) among 0.5,
0.7 and 0.85, and checked on flows not looked at then (``swarm bench set-count``).
Measured there, the tank gyre gives 2, not the paper's 3: its spectrum has two isolated
eigenvalues (the constant and the core-versus-rim function) and then a near-degenerate pair
(an angular mode the gyre shears away); a third set from the paper's k-means on three
eigenfunctions splits the rim by angle, which the rotation mixes. No gap puts 3 there.

Early in a run nothing has dispersed yet and every rho^2 is near 1: the count proposed
then is near max_sets, and only once the flow has separated its sets does it mean anything
(the double gyre needs about 8 of its periods; docs/estimator.md "How many sets").

Cost: the count reads eigenvalues the update has already solved (max_sets + 1 of them, so
the gap after max_sets is known): O(max_sets) per update, nothing per particle.

Hysteresis (``held_count``): the count changes only once another count has been proposed
for ``patience`` consecutive updates, so a count near a tie does not flicker between
snapshots. The first proposal is taken at once (there is nothing to hold yet).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AUTO = "auto"
"""The ``n_sets`` value that asks for the count to be chosen."""
MIN_SETS = 2
GAP_FRACTION = 0.5
"""A gap at least this fraction of the largest one marks a level of sets."""
PATIENCE = 5
"""Consecutive updates a new count must win before it replaces the current one."""


def full_spectrum(eigenvalues: np.ndarray, *, centred: bool) -> np.ndarray:
    """The dominant rho^2 in descending order with the constant function's 1 put back when
    the operator was centred (centring removes it)."""
    values = np.asarray(eigenvalues, dtype=float)
    if values.ndim != 1 or not np.isfinite(values).all():
        raise ValueError("eigenvalues must be a finite 1-D array")
    return np.concatenate(([1.0], values)) if centred else values


def level_gaps(spectrum: np.ndarray, max_sets: int) -> np.ndarray:
    """``gaps[j]``: spectrum[k - 1] - spectrum[k] for k = MIN_SETS + j, k up to max_sets
    (the drop after the k-th eigenvalue)."""
    if spectrum.size < max_sets + 1:
        raise ValueError(
            f"{spectrum.size} eigenvalues cannot show the gap after {max_sets}: need {max_sets + 1}"
        )
    return spectrum[MIN_SETS - 1 : max_sets] - spectrum[MIN_SETS : max_sets + 1]


def spectral_count(
    eigenvalues: np.ndarray,
    max_sets: int,
    *,
    centred: bool,
    gap_fraction: float = GAP_FRACTION,
) -> int:
    """The number of coherent sets the spectrum shows: the largest k in 2..max_sets whose
    gap is at least ``gap_fraction`` of the largest (module docstring)."""
    if max_sets < MIN_SETS:
        raise ValueError(f"max_sets must be at least {MIN_SETS}, got {max_sets}")
    gaps = level_gaps(full_spectrum(eigenvalues, centred=centred), max_sets)
    largest = gaps.max()
    if not largest > 0:  # a flat spectrum shows no level: the coarsest split
        return MIN_SETS
    return MIN_SETS + int(np.flatnonzero(gaps >= gap_fraction * largest).max())


@dataclass(frozen=True)
class HeldCount:
    """The count in force, the count proposed against it and for how many updates in a row."""

    current: int
    candidate: int
    streak: int

    def as_list(self) -> list[int]:
        return [self.current, self.candidate, self.streak]

    @classmethod
    def from_list(cls, values, max_sets: int) -> HeldCount:
        """The state ``as_list`` gave; ValueError when it cannot be one."""
        try:
            current, candidate, streak = (int(v) for v in values)
        except (TypeError, ValueError):
            raise ValueError(f"set count state {values!r:.60} is not three integers") from None
        for name, value in (("current", current), ("candidate", candidate)):
            if not MIN_SETS <= value <= max_sets:
                raise ValueError(f"set count {name}={value} outside [{MIN_SETS}, {max_sets}]")
        if streak < 0:
            raise ValueError(f"set count streak {streak} is negative")
        return cls(current, candidate, streak)


def held_count(state: HeldCount | None, proposed: int, patience: int = PATIENCE) -> HeldCount:
    """The count after one more proposal: it moves to ``proposed`` once that count has been
    proposed ``patience`` updates in a row."""
    if state is None:
        return HeldCount(proposed, proposed, 0)
    if proposed == state.current:
        return HeldCount(state.current, state.current, 0)
    streak = state.streak + 1 if proposed == state.candidate else 1
    if streak >= patience:
        return HeldCount(proposed, proposed, 0)
    return HeldCount(state.current, proposed, streak)
