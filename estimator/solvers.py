"""The two solvers of the coherent-set operator, behind one interface.

Built once on the reference snapshot, a solver answers three pure questions:
``snapshot_term(Y, observed)`` (what one snapshot adds to the running mean, from its
observed particles only), ``solve(mean_term, k)`` (the dominant eigenpairs) and
``evaluate(points, coefficients)`` (eigenfunction values anywhere). ``ExactSolver`` is the
paper's dense formula, the reference the tests trust; ``NystromSolver`` factors every Gram
matrix through m landmark particles: O(n m^2) per snapshot. docs/estimator.md."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from estimator.kernels import Kernel

SOLVERS = ("nystrom", "exact")
PRECISIONS = {"single": np.float32, "double": np.float64}
"""Floating types of the Nystrom solver's n x m blocks (the m x m algebra is always double)."""

FEATURE_BLOCK_ROWS = 8192
"""Rows of the kernel block made at a time (8192 x 100 in single precision: 3 MiB)."""

# Landmark Gram eigenvalues below this fraction of the largest are dropped: they carry
# rounding noise, and the eps regulariser makes their contribution negligible anyway. A
# snapshot's features in single precision keep fewer: its features are scaled by
# eigenvalue^-1/2, which would blow float32's rounding of the kernel block up past use.
_RELATIVE_RANK_TOL: dict[type, float] = {np.float64: 1e-12, np.float32: 1e-9}


@dataclass(frozen=True)
class Eigenpairs:
    """Dominant eigenpairs: rho^2 descending, eigenfunction values at the reference
    particles (n x k), and the coefficients that evaluate them anywhere."""

    eigenvalues: np.ndarray
    values: np.ndarray
    coefficients: np.ndarray

    def first(self, k: int) -> Eigenpairs:
        """The k dominant pairs."""
        return Eigenpairs(self.eigenvalues[:k], self.values[:, :k], self.coefficients[:, :k])


def _regulariser(eps: float, n_used: int, scale_eps: bool) -> float:
    return eps * n_used if scale_eps else eps


def _digest(*parts: np.ndarray) -> str:
    """SHA-256 of matrices as little-endian float64: whether two solvers derived the same."""
    h = hashlib.sha256()
    for part in parts:
        h.update(np.ascontiguousarray(part, dtype="<f8").tobytes())
    return h.hexdigest()


def _top_k(eigenvalues: np.ndarray, vectors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(-eigenvalues.real, kind="stable")[:k]
    return eigenvalues[order].real, vectors[:, order].real


class ExactSolver:
    """The dense formulas of the paper: n x n matrices, the reference implementation."""

    def __init__(
        self, kernel: Kernel, reference: np.ndarray, *, eps: float, scale_eps: bool, centre: bool
    ):
        self.kernel = kernel
        self.reference = reference
        self.eps = eps
        self.scale_eps = scale_eps
        self.centre = centre
        n = reference.shape[0]
        self._raw_gram_x = kernel.gram(reference, reference)
        self.gram_x = _centred(self._raw_gram_x) if centre else self._raw_gram_x
        self._reg_x = _regulariser(eps, n, scale_eps)
        self._digest: str | None = None

    @property
    def term_size(self) -> int:
        """The side of the square matrices the running mean holds."""
        return int(self.reference.shape[0])

    def digest(self) -> str:
        """SHA-256 of what this solver derived from the reference (computed once)."""
        if self._digest is None:
            self._digest = _digest(self.gram_x)
        return self._digest

    def snapshot_term(self, snapshot: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """B_i = (G_OO + |O| eps I)^-1 G_OO placed on the observed rows and columns."""
        idx = np.flatnonzero(observed)
        y = snapshot[idx]
        gram = self.kernel.gram(y, y)
        if self.centre:
            gram = _centred(gram)
        reg = _regulariser(self.eps, idx.size, self.scale_eps)
        block = scipy.linalg.solve(gram + reg * np.eye(idx.size), gram, assume_a="pos")
        n = self.reference.shape[0]
        term = np.zeros((n, n))
        term[np.ix_(idx, idx)] = block
        return term

    def solve(self, mean_term: np.ndarray, k: int) -> Eigenpairs:
        """Eigenpairs of M = (G_XX + n eps I)^-1 B G_XX; values at the data are G_XX v."""
        n = self.reference.shape[0]
        operator = np.linalg.solve(self.gram_x + self._reg_x * np.eye(n), mean_term @ self.gram_x)
        eigenvalues, coefficients = np.linalg.eig(operator)
        eigenvalues, coefficients = _top_k(eigenvalues, coefficients, k)
        return Eigenpairs(eigenvalues, self.gram_x @ coefficients, coefficients)

    def evaluate(self, points: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        """f(x) = sum_j v_j k(x, x_j), with the kernel centred like G_XX when centring."""
        cross = self.kernel.gram(points, self.reference)
        if self.centre:
            raw = self._raw_gram_x
            cross = cross - cross.mean(axis=1, keepdims=True) - raw.mean(axis=0) + raw.mean()
        return cross @ coefficients


def _centred(gram: np.ndarray) -> np.ndarray:
    """N G N with N = I - 11^T / n, without forming N."""
    return gram - gram.mean(axis=0) - gram.mean(axis=1, keepdims=True) + gram.mean()


@dataclass
class Workspace:
    """Memory for a solver's per-snapshot blocks, kept from one snapshot to the next.

    An update's largest arrays are its n x m blocks. Made afresh at every update, they can
    land in memory the allocator handed back to the system in between (as it does after
    larger arrays are freed: the benchmark's floor block did that between updates), and
    touching it again costs a page fault per 4 KiB; tools/update_pieces.py times the
    features both ways after such a free. Reused, the pages stay mapped. An array taken
    from here holds until the same name is asked for again.
    """

    spare: float = 0.25
    """Room made beyond what is asked when a buffer grows: the observed count and the
    feature rank move a little between snapshots, and each new largest would otherwise
    reallocate."""
    _buffers: dict[str, np.ndarray] = field(default_factory=dict)

    def array(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """An uninitialised C-contiguous array of this shape and type, in reused memory."""
        size = math.prod(shape)
        buffer = self._buffers.get(name)
        if buffer is None or buffer.dtype != np.dtype(dtype) or buffer.size < size:
            buffer = np.empty(size + int(size * self.spare), dtype)
            self._buffers[name] = buffer
        return buffer[:size].reshape(shape)


@dataclass(frozen=True)
class NystromMap:
    """phi(x) = k(x, Z) R, with R = U Lambda^-1/2 from the landmark Gram K_ZZ = U Lambda U^T,
    so that phi(a) . phi(b) approximates k(a, b) (exactly when a, b are landmarks)."""

    kernel: Kernel
    landmarks: np.ndarray
    projection: np.ndarray

    @classmethod
    def build(cls, kernel: Kernel, landmarks: np.ndarray, dtype: type = np.float64) -> NystromMap:
        """The map for these landmarks, with the spectrum it will be evaluated in ``dtype``
        truncated to what that precision can carry."""
        eigenvalues, vectors = np.linalg.eigh(kernel.gram(landmarks, landmarks))
        keep = eigenvalues > _RELATIVE_RANK_TOL[dtype] * max(eigenvalues[-1], 0.0)
        if not keep.any():
            raise ValueError("the landmark Gram matrix is zero: the kernel sees no structure")
        return cls(kernel, landmarks, vectors[:, keep] / np.sqrt(eigenvalues[keep]))

    def __call__(
        self, points: np.ndarray, dtype: type = np.float64, workspace: Workspace | None = None
    ) -> np.ndarray:
        """The features of ``points`` in ``dtype``: a new array, or with a ``workspace`` one
        in its memory (valid until the workspace makes features again)."""
        projection: np.ndarray = self.projection.astype(dtype, copy=False)
        n, m, r = points.shape[0], self.landmarks.shape[0], projection.shape[1]
        space = workspace or Workspace(spare=0.0)  # without one, every array is new
        out = space.array("features", (n, r), dtype)
        # Block by block: each kernel block is used while it is still in the cache, instead
        # of an n x m block written to memory and read back (tools/update_pieces.py).
        block = space.array("kernel block", (min(n, FEATURE_BLOCK_ROWS), m), dtype)
        for start in range(0, n, FEATURE_BLOCK_ROWS):
            stop = min(start + FEATURE_BLOCK_ROWS, n)
            kernel_block = self.kernel.gram(
                points[start:stop], self.landmarks, dtype, block[: stop - start]
            )
            np.matmul(kernel_block, projection, out=out[start:stop])
        return out


class NystromSolver:
    """Low-rank solver: every Gram matrix factored through m landmark particles.

    The landmarks are particles, not fixed places: a seeded random order of the particles
    is drawn once, and each snapshot uses the first m particles of that order that it
    observed, at their positions in that snapshot. The landmarks thus follow the flow
    (and the crowd) wherever it goes, and missing particles are simply skipped.

    The running mean is the r x r matrix S = mean_i C_i A_i^-1 C_i^T with
    C_i = Phi_X[O]^T Phi_Yi[O] and A_i = Phi_Yi[O]^T Phi_Yi[O] + |O| eps I; the operator's
    nonzero spectrum is that of A_X^-1 S, a symmetric-definite pencil (eigh), and the
    eigenfunction values at the data are Phi_X w.

    ``precision`` is the floating type of the per-snapshot n x m work: the kernel block,
    the features and their two products with n terms (most of an update's time).
    "single" halves that time and memory; on the paper's double gyre the dominant rho^2
    stays within a few 1e-6 of double and the final labels agree (docs/estimator.md). The
    m x m algebra (landmark spectra, Cholesky, the eigenproblem), the reference's features
    and every running sum stay in double, so the errors do not accumulate over snapshots.
    "double" reproduces the exact solver to rounding when n_features >= n.
    """

    def __init__(
        self,
        kernel: Kernel,
        reference: np.ndarray,
        *,
        eps: float,
        scale_eps: bool,
        centre: bool,
        n_features: int,
        rng: np.random.Generator,
        landmark_order: np.ndarray | None = None,
        precision: str = "single",
    ):
        if precision not in PRECISIONS:
            raise ValueError(
                f"unknown precision {precision!r}; expected one of {', '.join(PRECISIONS)}"
            )
        self.kernel = kernel
        self.dtype = PRECISIONS[precision]
        self.eps = eps
        self.scale_eps = scale_eps
        self.centre = centre
        n = reference.shape[0]
        self.n_features = min(int(n_features), n)
        if landmark_order is None:
            self.landmark_order = rng.permutation(n)
        else:  # a rebuilt solver (a saved state): the order it was drawn with
            order = np.asarray(landmark_order)
            if order.shape != (n,) or not np.array_equal(np.sort(order), np.arange(n)):
                raise ValueError(f"landmark order is not a permutation of {n}")
            self.landmark_order = order.astype(np.int64)
        self.feature_map = NystromMap.build(
            kernel, reference[self.landmark_order[: self.n_features]]
        )
        features = self.feature_map(reference)
        self.feature_mean = features.mean(axis=0) if centre else np.zeros(features.shape[1])
        self.features_x = features - self.feature_mean
        reg = _regulariser(eps, n, scale_eps)
        self.gram_features_x = self.features_x.T @ self.features_x + reg * np.eye(features.shape[1])
        # The reference's features as the snapshot products read them (a copy only if single).
        self._features_x_blocks = self.features_x.astype(self.dtype, copy=False)
        self._digest: str | None = None
        self._workspace = Workspace()

    @property
    def term_size(self) -> int:
        """The side of the square matrices the running mean holds (the feature rank)."""
        return int(self.features_x.shape[1])

    def digest(self) -> str:
        """SHA-256 of what this solver derived from the reference (computed once)."""
        if self._digest is None:
            self._digest = _digest(self.features_x, self.gram_features_x, self.feature_mean)
        return self._digest

    def _snapshot_features(self, snapshot: np.ndarray, observed: np.ndarray) -> np.ndarray:
        order = self.landmark_order[observed[self.landmark_order]]
        feature_map = NystromMap.build(self.kernel, snapshot[order[: self.n_features]], self.dtype)
        points = snapshot if observed.all() else snapshot[observed]
        features = feature_map(points, self.dtype, self._workspace)
        if self.centre:
            features -= features.mean(axis=0)
        return features

    def snapshot_term(self, snapshot: np.ndarray, observed: np.ndarray) -> np.ndarray:
        features_y = self._snapshot_features(snapshot, observed)
        blocks = self._features_x_blocks
        features_x = blocks if observed.all() else blocks[observed]
        cross, gram_y = feature_products(features_x, features_y)
        reg = _regulariser(self.eps, features_y.shape[0], self.scale_eps)
        return term_of(cross, gram_y, reg)

    def solve(self, mean_term: np.ndarray, k: int) -> Eigenpairs:
        eigenvalues, vectors = dominant_pencil(mean_term, self.gram_features_x, k)
        return Eigenpairs(eigenvalues, self.features_x @ vectors, vectors)

    def evaluate(self, points: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        return (self.feature_map(points) - self.feature_mean) @ coefficients


def feature_products(
    features_x: np.ndarray, features_y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Phi_X^T Phi_Y and Phi_Y^T Phi_Y in double, from blocks in their working precision.
    Both are full products: OpenBLAS's symmetric rank-k update (syrk) on these tall blocks
    measured slower than gemm, not twice as fast (tools/update_pieces.py)."""
    cross = (features_x.T @ features_y).astype(np.float64, copy=False)
    gram = (features_y.T @ features_y).astype(np.float64, copy=False)
    return cross, gram


def term_of(cross: np.ndarray, gram_y: np.ndarray, reg: float) -> np.ndarray:
    """A snapshot's term C A^-1 C^T from C = Phi_X^T Phi_Y and Phi_Y^T Phi_Y (only its lower
    triangle is read; A adds ``reg`` to its diagonal; ``gram_y`` is modified). These products
    are sums over particles: a sharded fusion adds its shards' before calling this."""
    gram_y[np.diag_indices_from(gram_y)] += reg
    # C A^-1 C^T through a Cholesky factor keeps the result symmetric to rounding.
    half = scipy.linalg.solve_triangular(
        scipy.linalg.cholesky(gram_y, lower=True), cross.T, lower=True
    )
    result: np.ndarray = half.T @ half
    return result


def dominant_pencil(
    mean_term: np.ndarray, gram_features_x: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The k largest eigenvalues (descending) and vectors of the pencil (S, A_X)."""
    r = mean_term.shape[0]
    k = min(k, r)
    eigenvalues, vectors = scipy.linalg.eigh(
        mean_term, gram_features_x, subset_by_index=(r - k, r - 1)
    )
    return eigenvalues[::-1], vectors[:, ::-1]
