"""Online coherent sets from tracked positions (Salam, Edwards and Hsieh, RA-L 2022)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

from .accumulator import RunningMean
from .blas import limited_blas
from .checks import number_in, positive_int, positive_number
from .clustering import cluster_eigenfunctions
from .confidence import centre_scores, membership_confidence, soft_assignment
from .kernels import make_kernel
from .set_count import AUTO, MIN_SETS, PATIENCE, HeldCount, held_count, spectral_count
from .solvers import SOLVERS, ExactSolver, NystromSolver

OPERATORS = ("online", "offline")

STATE_VERSION = 1
"""Version of ``get_state``'s map; ``from_state`` refuses any other."""
BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64")
"""Random generators whose state ``get_state`` can save (plain integers and strings)."""
_FITTED = {  # state name -> attribute: what an update learns
    "eigenvalues": "eigenvalues_",
    "eigenfunctions": "eigenfunctions_",
    "coefficients": "_coefficients",
    "value_scale": "_value_scale",
    "cluster_centers": "cluster_centers_",
    "labels": "labels_",
}

log = logging.getLogger(__name__)


class OnlineCoherentSets(BaseEstimator):
    """Coherent sets of tracked particles, updated after every snapshot.

    The first call to :meth:`partial_fit` gives the reference positions X of n particles
    (shape (n, d), all finite). Every later call gives the same particles, in the same row
    order, at a later time. After each later snapshot the estimator updates the running
    mean of the operator's inner factor, solves the eigenproblem of

        M_t = (G_XX + n eps I)^-1 [ mean_i (G_YiYi + n eps I)^-1 G_YiYi ] G_XX

    and clusters the dominant eigenfunctions with k-means: ``labels_[j]`` is the coherent
    set of particle j, and ``confidence_[j]`` in [0, 1] how clearly it belongs there (its
    soft assignment to the centres, estimator.confidence; ``predict_proba`` at any point).
    With ``operator="offline"`` the mean holds only the latest snapshot (the paper's offline
    operator at the lag of that snapshot).

    Missing data: a row of a later snapshot that holds a NaN means that particle was not
    observed then. That snapshot's inner factor is computed from the observed particles
    only (their Gram matrix, regularised with eps times their number) and is zero on the
    rows and columns of the unobserved ones: the snapshot still updates the operator with
    what was seen, says nothing about the particles it did not see, and keeps its full
    weight in the time average. Every particle keeps a label (from its reference position).

    Labels are stable: each new clustering is matched to the previous one, so a set keeps
    its number from one snapshot to the next.

    Parameters
    ----------
    n_sets : number of coherent sets (k-means clusters), or "auto": the count is chosen
        after every update from the spectrum, between 2 and ``max_sets``, and changes only
        once a new count has won ``count_patience`` updates in a row (estimator/set_count.py
        gives the criterion and its references). ``n_sets_`` is the count in force;
        ``eigenvalues_`` then holds ``max_sets + 1`` values and the first ``n_sets_``
        eigenfunctions are clustered.
    max_sets, count_patience : the largest count "auto" may choose, and its hysteresis.
    n_eigenvectors : dominant eigenfunctions clustered; default ``n_sets`` (must be left
        unset with "auto").
    kernel : "gaussian" (exp(-|x - y|^2 / (2 sigma^2))) or "polynomial" ((x.y + coef0)^degree).
    sigma : Gaussian bandwidth.
    degree, coef0 : polynomial kernel parameters.
    period : per-axis period for domains that wrap (Gaussian only), e.g. (20.0, None);
        the wrapped axis is embedded on a circle so the kernel stays positive definite.
    eps : Tikhonov regulariser of the inverses.
    scale_eps : regularise with n * eps, as the paper writes (True), or with eps alone,
        as the d3s/deeptime codes do (False).
    centre : centre the Gram matrices (G <- N G N) as d3s/deeptime do; the paper does not.
    operator : "online" (time average over every snapshot) or "offline" (latest only).
    decay : with the online operator, the factor by which older snapshots' weight is
        multiplied at each new one; 1.0 (default) is the paper's plain average.
    solver : "nystrom" (default, low rank, cost linear in n) or "exact" (dense, O(n^3)).
    n_features : Nystrom landmarks; with n_features >= n (and precision "double") it
        reproduces the exact solver.
    precision : "single" (default) or "double": the floating type of the Nystrom solver's
        per-snapshot n x m blocks. Single halves an update's main cost and moves the
        dominant rho^2 by a few 1e-6 on the paper's double gyre (swarm bench estimator);
        the m x m algebra and the running mean are double either way. The exact solver is
        always double.
    n_init : k-means++ restarts per solve.
    random_state : seed (or Generator) for landmarks and k-means.
    blas_threads : BLAS threads during an update; None leaves the library's default. The
        default 1 suits small machines: idle BLAS threads spin and slow the element-wise
        work between the matrix products, and the service around it needs a core.
    """

    def __init__(
        self,
        n_sets: int | str = 3,
        *,
        max_sets: int = 10,
        count_patience: int = PATIENCE,
        n_eigenvectors: int | None = None,
        kernel: str = "gaussian",
        sigma: float = 1.0,
        degree: int = 2,
        coef0: float = 1.0,
        period: tuple[float | None, ...] | None = None,
        eps: float = 1e-3,
        scale_eps: bool = True,
        centre: bool = False,
        operator: str = "online",
        decay: float = 1.0,
        solver: str = "nystrom",
        n_features: int = 100,
        precision: str = "single",
        n_init: int = 10,
        random_state: int | np.random.Generator | None = None,
        blas_threads: int | None = 1,
    ):
        self.n_sets = n_sets
        self.max_sets = max_sets
        self.count_patience = count_patience
        self.n_eigenvectors = n_eigenvectors
        self.kernel = kernel
        self.sigma = sigma
        self.degree = degree
        self.coef0 = coef0
        self.period = period
        self.eps = eps
        self.scale_eps = scale_eps
        self.centre = centre
        self.operator = operator
        self.decay = decay
        self.solver = solver
        self.n_features = n_features
        self.precision = precision
        self.n_init = n_init
        self.random_state = random_state
        self.blas_threads = blas_threads

    # ------------------------------------------------------------------ public API

    def partial_fit(self, snapshot, y=None) -> OnlineCoherentSets:
        """Absorb one snapshot: the reference on the first call, a later time after that."""
        with limited_blas(self.blas_threads):
            if not hasattr(self, "solver_"):
                self._start(snapshot)
            else:
                self._update(snapshot)
        return self

    def fit(self, trajectory, y=None) -> OnlineCoherentSets:
        """Start afresh and absorb ``trajectory[0]`` (the reference), ``trajectory[1]``, ..."""
        trajectory = np.asarray(trajectory, dtype=float)
        if trajectory.ndim != 3:
            raise ValueError(
                "trajectory must be 3-D (n_snapshots, n_particles, n_dims), "
                f"got shape {trajectory.shape}"
            )
        if trajectory.shape[0] < 2:
            raise ValueError(
                "trajectory needs the reference and at least one later snapshot, "
                f"got {trajectory.shape[0]}"
            )
        fresh = self._fresh_copy()
        with limited_blas(self.blas_threads):
            fresh._start(trajectory[0])
            for snapshot in trajectory[1:]:
                fresh._update(snapshot)
        self.__dict__.update(fresh.__dict__)
        return self

    def predict(self, points) -> np.ndarray:
        """Coherent set of any positions at the reference time (nearest k-means centre of
        the eigenfunction values there)."""
        points = self._as_points(points, "points")
        if not np.isfinite(points).all():
            raise ValueError("points must be finite (no NaN or inf)")
        values = self.transform(points)
        return centre_scores(values, self.cluster_centers_).argmin(axis=1)

    def predict_proba(self, points) -> np.ndarray:
        """(n_points, n_sets) probability of each set at positions at the reference time;
        rows sum to 1 and their argmax is ``predict`` (estimator.confidence)."""
        points = self._as_points(points, "points")
        if not np.isfinite(points).all():
            raise ValueError("points must be finite (no NaN or inf)")
        return soft_assignment(self.transform(points), self.cluster_centers_)

    def transform(self, points) -> np.ndarray:
        """Values of the dominant eigenfunctions (as clustered) at positions at the
        reference time."""
        self._check_fitted()
        points = self._as_points(points, "points")
        if points.shape[1] != self.reference_.shape[1]:
            raise ValueError(
                f"points have {points.shape[1]} dimensions, the reference has "
                f"{self.reference_.shape[1]}"
            )
        return self.solver_.evaluate(points, self._coefficients) * self._value_scale

    # ------------------------------------------------------------------ state

    def get_state(self) -> dict[str, Any]:
        """Everything this estimator has learned, as a versioned map of plain values and
        numpy arrays, from which ``from_state`` rebuilds an estimator that goes on exactly
        as this one would (its k-means random generator included).

        Cheap: the arrays are this estimator's own (an update replaces them, it never
        writes into them), so the map stays consistent while the estimator goes on.
        ValueError before the reference, or when ``random_state`` is neither an int nor
        None (a Generator's identity cannot be saved).
        """
        if not hasattr(self, "solver_"):
            raise ValueError("the estimator has no reference yet: nothing to save")
        params = plain_params(self.get_params())
        rng_state = self._rng.bit_generator.state
        if rng_state.get("bit_generator") not in BIT_GENERATORS:
            raise ValueError(f"cannot save a {rng_state.get('bit_generator')} generator state")
        fitted = None
        if hasattr(self, "labels_"):
            fitted = {name: getattr(self, attr) for name, attr in _FITTED.items()}
        acc = self.accumulator_
        return {
            "version": STATE_VERSION,
            "params": params,
            "reference": self.reference_,
            "n_eigenvectors": int(self.n_eigenvectors_),
            "landmark_order": getattr(self.solver_, "landmark_order", None),
            "solver_digest": self.solver_.digest(),
            "total": acc.total,
            "weight": float(acc.weight),
            "count": int(acc.count),
            "n_snapshots": int(self.n_snapshots_),
            "rng_state": rng_state,
            "n_observed": getattr(self, "n_observed_", None),
            "fitted": fitted,
            "set_count": None if self._count is None else self._count.as_list(),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> OnlineCoherentSets:
        """The estimator ``get_state`` saved; ValueError naming what does not fit.

        The matrices the solver derives from the reference are computed again (they are
        most of the memory); if they differ from the saved ones' digest (another BLAS
        library rounding differently) a warning is logged: the sets may then differ from
        an uninterrupted run's in the last digits.
        """
        if state.get("version") != STATE_VERSION:
            raise ValueError(
                f"state version {state.get('version')!r}, this estimator reads {STATE_VERSION}"
            )
        params = dict(state["params"])
        if isinstance(params.get("period"), list):
            params["period"] = tuple(params["period"])
        for name, low in (("random_state", 0), ("blas_threads", 1)):
            value = params.get(name)
            if not (value is None or (type(value) is int and value >= low)):
                raise ValueError(
                    f"parameter {name}={value!r:.40} is not an integer >= {low} or None"
                )
        try:
            est = cls(**params)
        except TypeError as exc:
            raise ValueError(f"estimator parameters do not fit: {exc}") from None
        with limited_blas(est.blas_threads):
            try:
                est._start(state["reference"], landmark_order=state["landmark_order"])
            except (TypeError, ValueError) as exc:  # a parameter of the wrong type, too
                raise ValueError(f"the estimator refuses it: {exc}") from None
        if est.solver_.digest() != state["solver_digest"]:
            log.warning(
                "the rebuilt solver differs from the one saved (another BLAS library?); the "
                "sets may differ in the last digits from an uninterrupted run"
            )
        if state["n_eigenvectors"] != est.n_eigenvectors_:
            raise ValueError(f"n_eigenvectors {state['n_eigenvectors']} != {est.n_eigenvectors_}")
        total, weight = state["total"], state["weight"]
        size = est.solver_.term_size
        if total is not None:
            if total.shape != (size, size):
                raise ValueError(f"running mean has shape {total.shape}, expected {(size, size)}")
            if not (math.isfinite(weight) and weight > 0):
                raise ValueError(f"running mean weight {weight} is not > 0")
        est.accumulator_ = RunningMean(
            None if total is None else total.copy(), weight, state["count"]
        )
        est.n_snapshots_ = state["n_snapshots"]
        est._rng = _generator(state["rng_state"])
        if est.n_sets == AUTO and state.get("set_count") is not None:
            est._count = HeldCount.from_list(state["set_count"], est.max_sets)
        fitted = state["fitted"]
        if fitted is not None:
            est._check_fitted_state(fitted)
            for name, attr in _FITTED.items():
                setattr(est, attr, fitted[name].copy())
            est.n_observed_ = int(state["n_observed"] or 0)
            est.n_sets_ = int(fitted["cluster_centers"].shape[0])
            est.confidence_ = membership_confidence(est.eigenfunctions_, est.cluster_centers_)
        elif state["n_snapshots"]:
            raise ValueError(f"{state['n_snapshots']} snapshots absorbed but no labels")
        return est

    def _check_fitted_state(self, fitted: Mapping[str, np.ndarray]) -> None:
        n = self.reference_.shape[0]
        k = fitted["eigenfunctions"].shape[1] if fitted["eigenfunctions"].ndim == 2 else -1
        n_sets = k if self.n_sets == AUTO else self.n_sets  # auto: k sets on k functions
        if self.n_sets == AUTO and (self._count is None or self._count.current != k):
            raise ValueError(f"{k} sets clustered but the set count state says otherwise")
        expected = {
            "eigenvalues": (self.n_eigenvectors_ if self.n_sets == AUTO else k,),
            "eigenfunctions": (n, k),
            "value_scale": (k,),
            "cluster_centers": (n_sets, k),
            "labels": (n,),
        }
        for name, shape in expected.items():
            if fitted[name].shape != shape:
                raise ValueError(f"{_FITTED[name]} has shape {fitted[name].shape}, not {shape}")
        coefficients = fitted["coefficients"]
        if coefficients.ndim != 2 or coefficients.shape[1] != k:
            raise ValueError(f"_coefficients has shape {coefficients.shape}")
        labels = fitted["labels"]
        if labels.size and (labels.min() < 0 or labels.max() >= n_sets):
            raise ValueError(f"labels outside [0, {n_sets})")

    # ------------------------------------------------------------------ internals

    def _fresh_copy(self) -> OnlineCoherentSets:
        return type(self)(**self.get_params())

    def _check_params(self, n_particles: int, n_dims: int):
        if self.solver not in SOLVERS:
            raise ValueError(
                f"unknown solver {self.solver!r}; expected one of {', '.join(SOLVERS)}"
            )
        if self.operator not in OPERATORS:
            raise ValueError(
                f"unknown operator {self.operator!r}; expected one of {', '.join(OPERATORS)}"
            )
        if self.n_sets == AUTO:
            n_sets = positive_int("max_sets", self.max_sets)
            if n_sets < MIN_SETS:
                raise ValueError(f"max_sets must be at least {MIN_SETS}, got {n_sets}")
            positive_int("count_patience", self.count_patience)
            if self.n_eigenvectors is not None:
                raise ValueError('n_eigenvectors must be left unset with n_sets="auto"')
            n_eig = n_sets + 1  # the gap after max_sets must be seen
        else:
            if isinstance(self.n_sets, str):
                raise ValueError(
                    f'n_sets must be a positive integer or "auto", got {self.n_sets!r}'
                )
            n_sets = positive_int("n_sets", self.n_sets)
            n_eig = positive_int(
                "n_eigenvectors", n_sets if self.n_eigenvectors is None else self.n_eigenvectors
            )
        if n_particles < n_sets:
            raise ValueError(f"{n_particles} particles are fewer than n_sets={n_sets}")
        if n_eig > n_particles:
            raise ValueError(f"n_eigenvectors={n_eig} exceeds the {n_particles} particles")
        positive_number("eps", self.eps)
        number_in("decay", self.decay, 0.0, 1.0)
        n_features = positive_int("n_features", self.n_features)
        if self.solver == "nystrom" and n_eig > n_features:
            raise ValueError(f"n_eigenvectors={n_eig} exceeds n_features={n_features}")
        positive_int("n_init", self.n_init)
        kernel = make_kernel(
            self.kernel,
            sigma=self.sigma,
            degree=self.degree,
            coef0=self.coef0,
            period=self.period,
            n_dims=n_dims,
        )
        return kernel, int(n_eig)

    @staticmethod
    def _as_points(array, what: str) -> np.ndarray:
        try:
            raw = np.asarray(array)
        except ValueError as err:  # ragged nested sequences
            raise ValueError(f"{what} must be a numeric array: {err}") from None
        if raw.dtype.kind not in "biuf":
            raise ValueError(f"{what} must be a numeric array of real numbers, got {raw.dtype}")
        points = raw.astype(float, copy=False)
        if points.ndim != 2:
            raise ValueError(f"{what} must be 2-D (n_particles, n_dims), got shape {points.shape}")
        return points

    def _start(self, snapshot, landmark_order: np.ndarray | None = None) -> None:
        reference = self._as_points(snapshot, "reference snapshot")
        n, d = reference.shape
        kernel, n_eig = self._check_params(n, d)
        bad = np.flatnonzero(~np.isfinite(reference).all(axis=1))
        if bad.size:
            raise ValueError(
                f"reference snapshot has NaN or inf in {bad.size} rows "
                f"(first: {bad[:5].tolist()}); "
                "every particle must be observed at the reference time"
            )
        reference = reference.copy()
        reference.flags.writeable = False
        # Independent streams, so that both solvers cluster with the same random numbers.
        rng_landmarks, rng_kmeans = np.random.default_rng(self.random_state).spawn(2)
        eps, scale_eps, centre = float(self.eps), bool(self.scale_eps), bool(self.centre)
        solver: ExactSolver | NystromSolver
        if self.solver == "exact":
            solver = ExactSolver(kernel, reference, eps=eps, scale_eps=scale_eps, centre=centre)
        else:
            solver = NystromSolver(
                kernel,
                reference,
                eps=eps,
                scale_eps=scale_eps,
                centre=centre,
                n_features=self.n_features,
                rng=rng_landmarks,
                landmark_order=landmark_order,
                precision=self.precision,
            )
        self.reference_ = reference
        self.n_eigenvectors_ = n_eig
        self.solver_ = solver
        self.accumulator_ = RunningMean()
        self.n_snapshots_ = 0
        self._rng = rng_kmeans
        self._count: HeldCount | None = None

    def _update(self, snapshot) -> None:
        snapshot = self._as_points(snapshot, "snapshot")
        n, d = self.reference_.shape
        if snapshot.shape != (n, d):
            raise ValueError(
                f"snapshot has shape {snapshot.shape}, but the reference has {n} particles in "
                f"{d} dimensions: every snapshot must hold the same particles in the same order"
            )
        if np.isinf(snapshot).any():
            raise ValueError("snapshot holds inf; mark an unobserved particle with a NaN row")
        observed = observed_rows(snapshot)
        if not observed.any():
            raise ValueError("snapshot observes no particle (every row is NaN)")

        # Everything below works on locals; the estimator changes only once all succeeded.
        term = self.solver_.snapshot_term(snapshot, observed)
        decay = 0.0 if self.operator == "offline" else float(self.decay)
        accumulator = self.accumulator_.added(term, decay)
        pairs = self.solver_.solve(accumulator.mean, self.n_eigenvectors_)
        count, clustered, proposed = self._count, pairs, None
        if self.n_sets == AUTO:
            proposed = spectral_count(pairs.eigenvalues, self.max_sets, centred=bool(self.centre))
            count = held_count(self._count, proposed, int(self.count_patience))
            n_sets = count.current
            clustered = pairs.first(n_sets)  # k sets on k eigenfunctions, as the paper
        else:
            n_sets = int(self.n_sets)
        scale = _value_scale(clustered.values)
        values = clustered.values * scale
        previous = getattr(self, "labels_", None)
        clustering = cluster_eigenfunctions(
            values,
            n_sets,
            self._rng,
            previous=previous,
            previous_sets=getattr(self, "n_sets_", None),
            n_init=self.n_init,
        )

        self.accumulator_ = accumulator
        self.n_snapshots_ += 1
        self.n_observed_ = int(observed.sum())
        self._count = count
        self.n_sets_ = int(n_sets)
        self.proposed_n_sets_ = int(n_sets) if proposed is None else proposed
        self.eigenvalues_ = pairs.eigenvalues
        self.eigenfunctions_ = values
        self._coefficients = clustered.coefficients
        self._value_scale = scale
        self.cluster_centers_ = clustering.centers
        self.labels_ = clustering.labels
        self.confidence_ = membership_confidence(values, clustering.centers)

    def _check_fitted(self) -> None:
        if not hasattr(self, "labels_"):
            raise NotFittedError(
                "OnlineCoherentSets needs the reference snapshot and at least one later "
                "snapshot before it has coherent sets"
            )


def observed_rows(points: np.ndarray) -> np.ndarray:
    """Which rows hold no NaN (True: the particle was observed). Column by column: numpy's
    ``any(axis=1)`` over rows of two values is several times slower (tools/update_pieces.py)."""
    missing = np.isnan(points[:, 0])
    for column in points.T[1:]:
        missing |= np.isnan(column)
    return ~missing


def _value_scale(values: np.ndarray) -> np.ndarray:
    """Per-eigenfunction factor giving unit mean square over the particles and a fixed sign
    (largest-magnitude value positive), so both solvers cluster the same numbers."""
    return value_scale_of(*value_moments(values), values.shape[0])


def value_moments(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column: the sum of squares and the value of largest magnitude (the first such).
    Those of disjoint particle sets combine: sums add, the larger magnitude wins."""
    columns = np.ascontiguousarray(values.T)  # reductions along rows, not down columns
    peak = columns[np.arange(columns.shape[0]), np.abs(columns).argmax(axis=1)]
    return np.einsum("ij,ij->i", columns, columns), peak


def value_scale_of(sum_squares: np.ndarray, peak: np.ndarray, n: int) -> np.ndarray:
    """``_value_scale`` from the particles' ``value_moments`` (n particles)."""
    rms = np.sqrt(sum_squares / n)
    rms[rms == 0] = 1.0
    sign = np.sign(peak)
    sign[sign == 0] = 1.0
    return sign / rms


def plain_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """get_params() as plain values (tuples as lists); an int or None random_state only."""
    out: dict[str, Any] = {}
    for name, value in params.items():
        if isinstance(value, tuple):
            value = list(value)
        elif isinstance(value, np.generic):
            value = value.item()
        if name == "random_state" and not (value is None or isinstance(value, int)):
            raise ValueError("only an estimator seeded with an int (or None) can be saved")
        out[name] = value
    return out


def _generator(state: Mapping[str, Any]) -> np.random.Generator:
    name = state.get("bit_generator") if isinstance(state, Mapping) else None
    if name not in BIT_GENERATORS:
        raise ValueError(f"unsupported random generator {name!r}")
    bit_generator = getattr(np.random, name)()
    try:
        bit_generator.state = dict(state)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise ValueError(f"random generator state is refused: {exc}") from None
    return np.random.Generator(bit_generator)
