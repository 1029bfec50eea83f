"""Reference coherent sets computed from the true flow without the kernel estimators.

Ulam's transfer operator (Froyland, Santitissadeekorn and Monahan, Chaos 2010) from boxes
of advected samples, for the final lag or averaged over every lag (the discrete dynamic
Laplacian), and, for the Bickley jet, the cells of its steady stream function in the
frame of its fastest wave (Rypina et al. 2007). Table I scores the estimators against
them as well, so its truth does not favour one operator by construction (docs/estimator.md)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import eigsh

from robots.flows import BickleyJet, Flow, advect

from .clustering import cluster_eigenfunctions

# Snapshots per call of the integrator: bounds the memory of the sample trajectory.
ADVECT_CHUNK = 50


@dataclass(frozen=True)
class BoxGrid:
    """A regular grid of boxes over a flow's domain at the reference time.

    ``box`` is the target side length; each axis gets a whole number of boxes, so the
    actual sides (``sides``) are within rounding of it.
    """

    bounds: tuple[tuple[float, float], tuple[float, float]]
    shape: tuple[int, int]
    period_x: float | None = None

    @classmethod
    def over(cls, flow: Flow, box: float) -> BoxGrid:
        if not box > 0:
            raise ValueError(f"box must be positive, got {box!r}")
        (x0, x1), (y0, y1) = flow.bounds
        shape = (max(1, round((x1 - x0) / box)), max(1, round((y1 - y0) / box)))
        return cls(flow.bounds, shape, flow.period[0])

    @property
    def n_boxes(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def sides(self) -> tuple[float, float]:
        (x0, x1), (y0, y1) = self.bounds
        return ((x1 - x0) / self.shape[0], (y1 - y0) / self.shape[1])

    def index(self, points: np.ndarray) -> np.ndarray:
        """Box of each point at the reference time (points outside go to the nearest box)."""
        (x0, _), (y0, _) = self.bounds
        hx, hy = self.sides
        ix = np.clip(np.floor((points[:, 0] - x0) / hx).astype(np.intp), 0, self.shape[0] - 1)
        iy = np.clip(np.floor((points[:, 1] - y0) / hy).astype(np.intp), 0, self.shape[1] - 1)
        return ix * self.shape[1] + iy

    def samples(self, per_side: int) -> tuple[np.ndarray, np.ndarray]:
        """A regular per_side x per_side sub-grid in every box: (points (m, 2), box of each)."""
        if per_side < 1:
            raise ValueError(f"per_side must be at least 1, got {per_side!r}")
        (x0, _), (y0, _) = self.bounds
        hx, hy = self.sides
        offsets = (np.arange(per_side) + 0.5) / per_side
        bx, by, ox, oy = np.meshgrid(
            np.arange(self.shape[0]), np.arange(self.shape[1]), offsets, offsets, indexing="ij"
        )
        points = np.stack([x0 + (bx + ox).ravel() * hx, y0 + (by + oy).ravel() * hy], axis=-1)
        return points, (bx * self.shape[1] + by).ravel()

    def image_boxes(self, positions: np.ndarray) -> np.ndarray:
        """Boxes of the same size at a later time, numbered 0.. over the occupied ones only.

        The image may leave the reference domain along an open axis (the Bickley jet's y),
        so later boxes are not clipped: every position falls in a box of its own row.
        """
        (x0, _), (y0, _) = self.bounds
        hx, hy = self.sides
        ix = np.floor((positions[:, 0] - x0) / hx).astype(np.int64)
        if self.period_x is not None:
            ix %= self.shape[0]
        iy = np.floor((positions[:, 1] - y0) / hy).astype(np.int64)
        ix -= ix.min()
        iy -= iy.min()
        _, occupied = np.unique(ix * (iy.max() + 1) + iy, return_inverse=True)
        return occupied.ravel()


def transition_matrix(source: np.ndarray, target: np.ndarray, n_source: int) -> sparse.csr_matrix:
    """Ulam's matrix: P[i, j] = fraction of the samples of source box i found in target box j."""
    source = np.asarray(source, dtype=np.intp)
    target = np.asarray(target, dtype=np.intp)
    if source.shape != target.shape:
        raise ValueError(f"source {source.shape} and target {target.shape} differ in shape")
    counts = np.bincount(source, minlength=n_source)
    if (counts == 0).any():
        raise ValueError("every source box needs at least one sample")
    weights = 1.0 / counts[source]
    shape = (n_source, int(target.max()) + 1)
    return sparse.csr_matrix((weights, (source, target)), shape=shape)


def forward_backward(transition: sparse.csr_matrix) -> sparse.csr_matrix:
    """L L^T with L = diag(p)^1/2 P diag(q)^-1/2, p uniform and q = p P (symmetric, top
    eigenvalue 1 with eigenvector sqrt(p))."""
    n = transition.shape[0]
    p = np.full(n, 1.0 / n)
    q = transition.T @ p
    inverse_q = np.zeros_like(q)
    inverse_q[q > 0] = 1.0 / q[q > 0]
    left = sparse.diags(np.sqrt(p)) @ transition
    return (left @ sparse.diags(inverse_q) @ left.T).tocsr()


def leading_eigenvectors(
    operator: sparse.spmatrix, k: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The k largest eigenpairs of a symmetric operator, largest first."""
    n = operator.shape[0]
    if k >= n - 1:
        values, vectors = np.linalg.eigh(operator.toarray())
    else:
        start = rng.standard_normal(n)
        values, vectors = eigsh(operator, k=k, which="LA", v0=start)
    order = np.argsort(values)[::-1][:k]
    return values[order], vectors[:, order]


def sample_positions(
    flow: Flow, points: np.ndarray, times: Sequence[float]
) -> Iterator[tuple[int, np.ndarray]]:
    """(index, positions) of the sample points at every time after the first, advected in
    chunks of snapshots so that memory stays bounded."""
    times = np.asarray(times, dtype=float)
    current = points
    for start in range(0, len(times) - 1, ADVECT_CHUNK):
        stop = min(start + ADVECT_CHUNK, len(times) - 1)
        chunk = advect(flow, current, times[start : stop + 1])
        for offset in range(1, chunk.shape[0]):
            yield start + offset, chunk[offset]
        current = chunk[-1]


@dataclass(frozen=True)
class TransferOperatorSets:
    """Coherent sets of the boxes of ``grid``; ``labels(points)`` maps reference positions."""

    grid: BoxGrid
    box_labels: np.ndarray
    eigenvalues: np.ndarray

    def labels(self, points: np.ndarray) -> np.ndarray:
        return self.box_labels[self.grid.index(np.asarray(points, dtype=float))]


def transfer_operator_truths(
    flow: Flow,
    times: Sequence[float],
    *,
    n_sets: int,
    box: float,
    per_side: int,
    rng: np.random.Generator,
    restarts: int = 50,
) -> dict[str, TransferOperatorSets]:
    """Both Ulam truths of the interval ``times[0]..times[-1]`` from one advection of the
    samples: "final_lag" (the pair of end times) and "time_averaged" (every lag in ``times``
    averaged, as the online operator weights them)."""
    if len(times) < 2:
        raise ValueError("times needs the reference and at least one later time")
    grid = BoxGrid.over(flow, box)
    points, source = grid.samples(per_side)
    total = None
    final = None
    n_lags = len(times) - 1
    for index, positions in sample_positions(flow, points, times):
        operator = forward_backward(
            transition_matrix(source, grid.image_boxes(positions), grid.n_boxes)
        )
        total = operator if total is None else total + operator
        if index == n_lags:
            final = operator
    result = {}
    for name, operator in (("final_lag", final), ("time_averaged", total / n_lags)):
        values, vectors = leading_eigenvectors(operator, n_sets, rng)
        functions = vectors * np.sqrt(grid.n_boxes)  # divided by sqrt(p)
        clustering = cluster_eigenfunctions(functions, n_sets, rng, n_init=restarts)
        result[name] = TransferOperatorSets(grid, clustering.labels, values)
    return result


def _bisect(function, low: np.ndarray, high: np.ndarray, iterations: int = 60) -> np.ndarray:
    """Element-wise root of ``function`` between ``low`` and ``high`` (a sign change each)."""
    low, high = low.astype(float).copy(), high.astype(float).copy()
    at_low = np.sign(function(low))
    for _ in range(iterations):
        middle = 0.5 * (low + high)
        same = np.sign(function(middle)) == at_low
        low = np.where(same, middle, low)
        high = np.where(same, high, middle)
    return 0.5 * (low + high)


def bickley_cells(flow: BickleyJet, points: np.ndarray, t0: float = 0.0) -> np.ndarray:
    """Cell of each point (n, 2) at time t0 in the co-moving stream function of the jet and
    its fastest wave (the last one), whose vortex rows the jet's coherent sets sit in.

    In the frame moving with that wave (speed c, wavenumber k, amplitude e) the stream
    function psi + c y is steady. Its critical lines (zonal velocity = c) carry a row of
    cat's eyes each, bounded by the separatrix through the row's saddles. Labels: 0 the
    northern background, 1..m the northern eyes (m = wavelengths in the period), m + 1 the
    jet, m + 2..2m + 1 the southern eyes, 2m + 2 the southern background (2m + 3 cells).
    """
    points = np.asarray(points, dtype=float)
    u0, l0 = flow.u0, flow.l0
    k, c, e = flow.wavenumbers[-1], flow.wave_speeds[-1], flow.wave_amplitudes[-1]
    if not 0 < c < u0:
        raise ValueError("the fastest wave must be slower than the jet for critical lines")
    waves = round(k * flow.x_period / (2 * np.pi))
    x, y = points[:, 0], points[:, 1]
    phase = k * (x - c * t0)

    def stream(cos_phase, y):
        eta = y / l0
        return u0 * l0 * (-np.tanh(eta) + e * cos_phase / np.cosh(eta) ** 2) + c * y

    def slip(cos_phase):  # zonal velocity minus c, as a function of y
        return lambda y: u0 / np.cosh(y / l0) ** 2 * (1 + 2 * e * np.tanh(y / l0) * cos_phase) - c

    far = np.full(1, 20.0 * l0)
    zero = np.zeros(1)
    # Northern eyes are minima of the stream function, with saddles where cos(phase) = 1;
    # southern eyes are maxima, with saddles where cos(phase) = -1.
    north_saddle = stream(1.0, _bisect(slip(1.0), zero, far)[0])
    south_saddle = stream(-1.0, _bisect(slip(-1.0), -far, zero)[0])
    cos_phase = np.cos(phase)
    north_line = _bisect(slip(cos_phase), np.zeros_like(x), np.full_like(x, far[0]))
    south_line = _bisect(slip(cos_phase), np.full_like(x, -far[0]), np.zeros_like(x))
    value = stream(cos_phase, y)
    north_eye = (y > south_line) & (value < north_saddle)
    south_eye = (y < north_line) & (value > south_saddle)
    labels = np.full(x.size, waves + 1)  # the jet
    labels[(y >= north_line) & ~north_eye] = 0
    labels[(y <= south_line) & ~south_eye] = 2 * waves + 2
    north_index = np.floor(phase / (2 * np.pi)).astype(int) % waves
    south_index = np.floor(phase / (2 * np.pi) + 0.5).astype(int) % waves
    labels[north_eye] = 1 + north_index[north_eye]
    labels[south_eye] = waves + 2 + south_index[south_eye]
    return labels
