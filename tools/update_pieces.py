"""The forms of an update's pieces that were chosen by measurement, each beside the other.

On double-gyre values and features of n particles, one BLAS thread, the median CPU time
(thread time, so other work on the machine moves it less) of:

- ``Phi^T Phi`` as a symmetric rank-k update (syrk) and as a full product (gemm): the
  solver uses gemm (estimator.solvers.feature_products);
- a snapshot's n x m single-precision kernel block from one product on augmented
  coordinates and an exp (as it was) and compiled (estimator.kernel_passes);
- a snapshot's features Phi = k(Y, Z) R from one n x m kernel block and block by block:
  the solver goes block by block (estimator.solvers.NystromMap);
- the same features after three float64 n x m arrays were made and freed (as the
  benchmark's floor block did between updates), in new arrays and in reused memory: the
  solver reuses (estimator.solvers.Workspace), so its pages stay mapped;
- the rows of a snapshot that hold no NaN, by ``any(axis=1)`` and column by column
  (estimator.online.observed_rows);
- the membership confidence on the (n, k) layout (as it was) and one centre at a time
  (estimator.confidence.membership_confidence);
- Lloyd's k-means in numpy (a few whole-array calls per step, as it was) and compiled
  (estimator.lloyd_passes): a restart's run on the 2,000-point subsample, and a
  warm-started run on every point (numpy with a full search each step; compiled with the
  bounded searches of LocalPoints.lloyd). Before the compiled passes, the numpy run with
  bounded searches measured 2.27 ms at 20,000 (this tool, commit e2ba02d).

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
from estimator.clustering import (
    RESTART_SAMPLE,
    LocalPoints,
    centres_of,
    kmeans_plusplus,
    lloyd,
    lloyd_on,
)
from estimator.confidence import TEMPERATURE, membership_confidence
from estimator.kernels import augmented_gaussian
from estimator.online import observed_rows
from estimator.solvers import Workspace


def median_ms(
    work: Callable[[], object], repeats: int, before: Callable[[], object] = lambda: None
) -> float:
    """Median CPU ms of ``work``, each run after an untimed call of ``before``."""
    times = []
    for _ in range(repeats):
        before()
        start = time.thread_time()
        work()
        times.append(time.thread_time() - start)
    return 1e3 * float(np.median(times))


def free_large_blocks(n: int, m: int) -> None:
    """Make three float64 n x m arrays, all alive at once, then free them: what the
    benchmark's floor block did between updates before it reused its memory. Past the
    allocator's threshold such frees go back to the system, and the next arrays made
    fault their pages in again."""
    blocks = [np.ones((n, m)) for _ in range(3)]
    del blocks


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


def numpy_lloyd(points: np.ndarray, centers: np.ndarray, max_iter: int = 100) -> np.ndarray:
    """Lloyd's iterations as numpy whole-array steps (the form the compiled run replaced):
    nearest centre by one product and a loop over the centres, sums by the indicator
    product. Returns the labels."""
    points_t = np.ascontiguousarray(points.T)
    augmented = np.hstack([points, np.ones((points.shape[0], 1))])
    index = np.arange(centers.shape[0])[:, None]

    def nearest(centers: np.ndarray) -> np.ndarray:
        partial = (-2.0 * centers) @ points_t + (centers * centers).sum(axis=1)[:, None]
        labels = np.zeros(partial.shape[1], dtype=np.intp)
        best = partial[0].copy()
        for j in range(1, centers.shape[0]):
            labels[partial[j] < best] = j
            np.minimum(best, partial[j], out=best)
        return labels

    labels = nearest(centers)
    for _ in range(max_iter):
        totals = (labels == index).astype(float) @ augmented
        filled = totals[:, -1] > 0
        centers = centers.copy()
        centers[filled] = totals[filled, :-1] / totals[filled, -1:]
        new_labels = nearest(centers)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
    return labels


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

    warm_start = centres_of(LocalPoints(values, previous_labels).previous_sums(3), previous_centres)
    sample = values[np.random.default_rng(0).choice(n, min(n, RESTART_SAMPLE), replace=False)]
    restart_start = kmeans_plusplus(sample, 3, np.random.default_rng(1))

    feature_map = estimator.solver_.feature_map
    projection = feature_map.projection.astype(np.float32)
    snapshot = trajectory[-1]

    def features_whole() -> None:
        feature_map.kernel.gram(snapshot, feature_map.landmarks, np.float32) @ projection

    centred = snapshot - feature_map.landmarks.mean(axis=0)  # as GaussianKernel.gram shifts
    landmarks = feature_map.landmarks - feature_map.landmarks.mean(axis=0)
    scale = -0.5 / feature_map.kernel.sigma**2

    workspace = Workspace()

    def free_blocks() -> None:
        free_large_blocks(n, feature_map.landmarks.shape[0])

    rows = {
        "kernel block, augmented product": lambda: augmented_gaussian(
            centred, landmarks, scale, np.float32
        ),
        "kernel block, compiled": lambda: feature_map.kernel.gram(
            snapshot, feature_map.landmarks, np.float32
        ),
        "features, one n x m block": features_whole,
        "features, block by block": lambda: feature_map(snapshot, np.float32),
        "features after freed blocks, new arrays": (
            lambda: feature_map(snapshot, np.float32),
            free_blocks,
        ),
        "features after freed blocks, workspace": (
            lambda: feature_map(snapshot, np.float32, workspace),
            free_blocks,
        ),
        "observed rows, any(axis=1)": lambda: ~np.isnan(snapshot).any(axis=1),
        "observed rows, column by column": lambda: observed_rows(snapshot),
        "Phi^T Phi, syrk": lambda: scipy.linalg.blas.ssyrk(1.0, features, trans=1, lower=1),
        "Phi^T Phi, gemm": lambda: features.T @ features,
        "confidence, (n, k) rows": lambda: confidence_by_rows(values, centres),
        "confidence, one centre at a time": lambda: membership_confidence(values, centres),
        "restart Lloyd, numpy": lambda: numpy_lloyd(sample, restart_start),
        "restart Lloyd, compiled": lambda: lloyd(sample, restart_start),
        "warm Lloyd, numpy full searches": lambda: numpy_lloyd(values, warm_start),
        "warm Lloyd, compiled bounded": lambda: lloyd_on(LocalPoints(values), warm_start),
    }
    print(f"n = {n:,}, features {features.shape[1]}, one BLAS thread, median CPU ms:")
    with limited_blas(1):
        for name, row in rows.items():
            work, before = row if isinstance(row, tuple) else (row, lambda: None)
            print(f"  {name:<40} {median_ms(work, args.repeats, before):8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
