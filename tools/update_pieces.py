"""The forms of an update's pieces that were chosen by measurement, each beside the other.

On double-gyre values and features of n particles, one BLAS thread, the median CPU time
(thread time, so other work on the machine moves it less) of:

- ``Phi^T Phi`` as a symmetric rank-k update (syrk) and as a full product (gemm): the
  solver uses gemm (estimator.solvers.feature_products);
- the k-means search's product on the transposed view of an n x d array and on a
  contiguous d x n copy: the clustering keeps the copy (estimator.clustering._partials);
- a snapshot's features Phi = k(Y, Z) R from one n x m kernel block and block by block:
  the solver goes block by block (estimator.solvers.NystromMap);
- the membership confidence on the (n, k) layout (as it was) and one centre at a time
  (estimator.confidence.membership_confidence);
- a warm-started Lloyd run on every point with a full search each step and with the
  bounded searches of estimator.clustering.LocalPoints.

    .venv/bin/python tools/update_pieces.py --particles 20000
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np
import scipy.linalg

from estimator import OnlineCoherentSets
from estimator.benchmark import particle_trajectory
from estimator.blas import limited_blas
from estimator.clustering import LocalPoints, centres_of, lloyd_on
from estimator.confidence import TEMPERATURE, membership_confidence


def median_ms(work: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.thread_time()
        work()
        times.append(time.thread_time() - start)
    return 1e3 * float(np.median(times))


def confidence_by_rows(values: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """The membership confidence as it was computed before, on the (n, k) layout (the
    same arithmetic as estimator.confidence, row by row): the form it replaced."""
    scores = values @ (-2.0 * centres.T) + (centres * centres).sum(axis=1)
    nearest = scores.argmin(axis=1)
    gaps = ((centres[:, None, :] - centres[None]) ** 2).sum(axis=2)
    inverse = np.divide(1.0, gaps, out=np.zeros_like(gaps), where=gaps > 0)
    scores -= np.take_along_axis(scores, nearest[:, None], axis=1)
    scores *= np.take(inverse, nearest, axis=0)
    scores[np.arange(scores.shape[0]), nearest] = 0.0
    total = np.exp(scores * (-1.0 / TEMPERATURE)).sum(axis=1)
    k = centres.shape[0]
    return np.clip((k / total - 1.0) / (k - 1.0), 0.0, 1.0)


class FullSearches(LocalPoints):
    """LocalPoints whose every search looks at all points (no bounds kept)."""

    def _labelled(self, centers):
        self._bounds = None
        self._last = None
        return super()._labelled(centers)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--particles", type=int, default=20_000, help="n (default: 20000)")
    parser.add_argument("--repeats", type=int, default=30, help="timings per form (default: 30)")
    args = parser.parse_args(argv)
    n = args.particles
    trajectory = particle_trajectory(n, np.arange(0.0, 6.05, 0.1), seed=0)
    estimator = OnlineCoherentSets(n_sets=3, sigma=0.75, random_state=0)
    for snapshot in trajectory[:-1]:
        estimator.partial_fit(snapshot)
    previous_labels, previous_centres = estimator.labels_, estimator.cluster_centers_
    estimator.partial_fit(trajectory[-1])
    values = estimator.eigenfunctions_
    features = estimator.solver_.features_x.astype(np.float32)
    centres = estimator.cluster_centers_
    values_t = np.ascontiguousarray(values.T)  # made once per k-means, as LocalPoints does

    def warm_lloyd(points_type: type[LocalPoints]) -> None:
        points = points_type(values, previous_labels)
        lloyd_on(points, centres_of(points.previous_sums(3), previous_centres))

    feature_map = estimator.solver_.feature_map
    projection = feature_map.projection.astype(np.float32)
    snapshot = trajectory[-1]

    def features_whole() -> None:
        feature_map.kernel.gram(snapshot, feature_map.landmarks, np.float32) @ projection

    rows = {
        "features, one n x m block": features_whole,
        "features, block by block": lambda: feature_map(snapshot, np.float32),
        "Phi^T Phi, syrk": lambda: scipy.linalg.blas.ssyrk(1.0, features, trans=1, lower=1),
        "Phi^T Phi, gemm": lambda: features.T @ features,
        "search product, transposed view": lambda: values[:3] @ (-2.0 * values.T),
        "search product, contiguous copy": lambda: values[:3] @ values_t,
        "confidence, (n, k) rows": lambda: confidence_by_rows(values, centres),
        "confidence, one centre at a time": lambda: membership_confidence(values, centres),
        "warm Lloyd, full searches": lambda: warm_lloyd(FullSearches),
        "warm Lloyd, bounded searches": lambda: warm_lloyd(LocalPoints),
    }
    print(f"n = {n:,}, features {features.shape[1]}, one BLAS thread, median CPU ms:")
    with limited_blas(1):
        for name, work in rows.items():
            print(f"  {name:<34} {median_ms(work, args.repeats):8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
