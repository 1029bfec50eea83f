"""Every parameter of the crowd protocol, in one frozen dataclass (docs/crowd.md says what
each one does and why its default is what it is)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from estimator.checks import non_negative_number, positive_int, positive_number
from estimator.online import OnlineCoherentSets
from estimator.solvers import SOLVERS

AGGREGATES = ("mean", "sample")
FILLS = ("missing", "hold")


@dataclass(frozen=True)
class CrowdSettings:
    """Every parameter of the crowd protocol (see the module docstring)."""

    # Protocol steps.
    steps: int = 51
    stride: int = 12
    start: int = 0
    aggregate: str = "mean"
    fill: str = "hold"
    min_seen: int = 1
    # Estimator.
    n_sets: int = 3
    n_eigenvectors: int = 3
    degree: int = 2
    coef0: float = 1.0
    eps: float = 1e-3
    scale_eps: bool = True
    centre_gram: bool = False
    centre_coordinates: bool = True
    solver: str = "nystrom"
    n_features: int = 100
    n_init: int = 10
    seed: int = 0
    # Online: forgetting.
    window: int = 51
    decay: float = 1.0
    # Regions and kinds (estimator.regions).
    wait_speed: float = 0.3
    edge: float = 1.0
    majority: float = 0.5
    # Group agreement.
    chance_draws: int = 2000

    def __post_init__(self) -> None:
        for name in (
            "steps",
            "stride",
            "min_seen",
            "n_sets",
            "n_eigenvectors",
            "degree",
            "n_features",
            "n_init",
            "window",
            "chance_draws",
        ):
            positive_int(name, getattr(self, name))
        if not isinstance(self.start, int) or isinstance(self.start, bool) or self.start < 0:
            raise ValueError(f"start must be a non-negative integer, got {self.start!r}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {AGGREGATES}, got {self.aggregate!r}")
        if self.fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {self.fill!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.n_eigenvectors > self.n_features:
            raise ValueError(
                f"n_eigenvectors ({self.n_eigenvectors}) exceeds n_features ({self.n_features})"
            )
        non_negative_number("coef0", self.coef0)
        positive_number("eps", self.eps)
        non_negative_number("wait_speed", self.wait_speed)
        non_negative_number("edge", self.edge)
        if not (0.0 < self.decay <= 1.0):
            raise ValueError(f"decay must be in (0, 1], got {self.decay!r}")
        if not (0.0 < self.majority <= 1.0):
            raise ValueError(f"majority must be in (0, 1], got {self.majority!r}")

    def bin_seconds(self, dt: float) -> float:
        return self.stride * dt

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def estimator(self) -> OnlineCoherentSets:
        """The estimator of one window (a fresh one each time)."""
        return OnlineCoherentSets(
            n_sets=self.n_sets,
            n_eigenvectors=self.n_eigenvectors,
            kernel="polynomial",
            degree=self.degree,
            coef0=self.coef0,
            eps=self.eps,
            scale_eps=self.scale_eps,
            centre=self.centre_gram,
            decay=self.decay,
            solver=self.solver,
            n_features=self.n_features,
            n_init=self.n_init,
            random_state=self.seed,
        )
