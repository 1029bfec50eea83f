"""The two solvers: the exact one against the paper's formulas written out independently
here, and the low-rank (Nystrom) one against the exact one."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator import OnlineCoherentSets
from estimator.kernels import GaussianKernel
from estimator.solvers import NystromMap, Workspace
from robots.flows import BickleyJet, DoubleGyre, advect, grid_particles, uniform_particles

SIGMA = 0.75
EPS = 1e-3


def with_missing(trajectory, n_rows=8, seed=2):
    """A copy with ``n_rows`` random particles unobserved (NaN rows) in every later snapshot,
    plus one row in the last snapshot with a single NaN coordinate."""
    out = trajectory.copy()
    rng = np.random.default_rng(seed)
    for t in range(1, len(out)):
        out[t, rng.choice(out.shape[1], n_rows, replace=False)] = np.nan
    out[-1, 0, 1] = np.nan
    return out


@pytest.fixture(scope="module")
def small_gyre():
    """60 particles of the double gyre at t = 0, 10/3, 20/3, 10."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 60, np.random.default_rng(0))
    return advect(flow, x0, np.linspace(0.0, 10.0, 4))


@pytest.fixture(scope="module")
def trajectories():
    """Small trajectories for solver comparisons: a double gyre and a Bickley jet (whose x
    wraps), each also with missing rows."""
    flow = DoubleGyre()
    gyre = advect(
        flow, uniform_particles(flow, 120, np.random.default_rng(1)), np.linspace(0, 20, 5)
    )
    jet = BickleyJet()
    bickley = advect(jet, grid_particles(jet, 16, 6), np.linspace(0, 40, 5))
    return {
        "gyre": gyre,
        "gyre-missing": with_missing(gyre),
        "bickley": bickley,
        "bickley-missing": with_missing(bickley),
    }


# ---------------------------------------------------------------- independent reference


def gaussian_gram(a, b, sigma):
    return np.exp(-((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2) / (2 * sigma**2))


def centred(gram):
    n = gram.shape[0]
    centring = np.eye(n) - np.ones((n, n)) / n
    return centring @ gram @ centring


def paper_operator(
    trajectory, *, sigma, eps, scale_eps=True, centre=False, offline=False, decay=1.0
):
    """M = (G_XX + n eps I)^-1 [mean_i B_i] G_XX written out with dense numpy, and G_XX.

    B_i = (G_OO + |O| eps I)^-1 G_OO on the observed rows/columns O of snapshot i (a row
    with any NaN is unobserved) and zero elsewhere; with ``decay`` the mean weighs snapshot
    i of t by decay^(t - i); ``offline`` keeps only the latest snapshot.
    """
    x = trajectory[0]
    n = x.shape[0]
    gram_x = gaussian_gram(x, x, sigma)
    if centre:
        gram_x = centred(gram_x)
    snapshots = trajectory[-1:] if offline else trajectory[1:]
    weights = decay ** np.arange(len(snapshots) - 1, -1, -1, dtype=float)
    inner = np.zeros((n, n))
    for weight, y in zip(weights, snapshots, strict=True):
        idx = np.flatnonzero(~np.isnan(y).any(axis=1))
        gram_y = gaussian_gram(y[idx], y[idx], sigma)
        if centre:
            gram_y = centred(gram_y)
        reg = eps * len(idx) if scale_eps else eps
        term = np.zeros((n, n))
        term[np.ix_(idx, idx)] = np.linalg.inv(gram_y + reg * np.eye(len(idx))) @ gram_y
        inner += weight * term
    inner /= weights.sum()
    reg = eps * n if scale_eps else eps
    return np.linalg.inv(gram_x + reg * np.eye(n)) @ inner @ gram_x, gram_x


def paper_eigenpairs(trajectory, k, **options):
    """Top-k rho^2 (descending) and eigenfunction values G_XX v at the particles."""
    operator, gram_x = paper_operator(trajectory, **options)
    eigenvalues, vectors = np.linalg.eig(operator)
    order = np.argsort(-eigenvalues.real)[:k]
    assert np.abs(eigenvalues[order].imag).max() < 1e-10
    return eigenvalues[order].real, gram_x @ vectors[:, order].real


def abs_cosines(a, b):
    """|cos| of the angle between matching columns: 1 when equal up to sign and scale."""
    return np.abs((a * b).sum(axis=0)) / (np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0))


# ---------------------------------------------------------------- exact solver = paper

PAPER_CASES = {
    "online": dict(),
    "offline": dict(offline=True),
    "online-missing": dict(missing=True),
    "offline-missing": dict(offline=True, missing=True),
    "unscaled-eps": dict(scale_eps=False),
    "unscaled-eps-missing": dict(scale_eps=False, missing=True),
    "centred": dict(centre=True),
    "centred-missing": dict(centre=True, missing=True),
    "decay-0.5": dict(decay=0.5),
    "decay-0.5-missing": dict(decay=0.5, missing=True),
}


@pytest.mark.parametrize("case", PAPER_CASES.values(), ids=PAPER_CASES)
def test_exact_solver_matches_paper_formula(small_gyre, case):
    """Eigenvalues to 1e-8 and eigenfunction values (up to sign/scale) of the exact solver
    equal the dense formula of the science notes, including the missing-data rule."""
    options = dict(case)
    trajectory = with_missing(small_gyre) if options.pop("missing", False) else small_gyre
    options = dict(sigma=SIGMA, eps=EPS, **options)
    k = 4
    expected_values, expected_functions = paper_eigenpairs(trajectory, k, **options)
    # Distinct eigenvalues, so that each eigenfunction is defined up to sign and scale.
    assert np.diff(expected_values).max() < -1e-4

    est = OnlineCoherentSets(
        3,
        n_eigenvectors=k,
        solver="exact",
        sigma=SIGMA,
        eps=EPS,
        scale_eps=options.get("scale_eps", True),
        centre=options.get("centre", False),
        operator="offline" if options.get("offline") else "online",
        decay=options.get("decay", 1.0),
        random_state=0,
    ).fit(trajectory)

    np.testing.assert_allclose(est.eigenvalues_, expected_values, rtol=1e-8)
    assert est.eigenfunctions_.shape == (trajectory.shape[1], k)
    np.testing.assert_allclose(abs_cosines(est.eigenfunctions_, expected_functions), 1.0, atol=1e-8)


def test_online_and_offline_differ(small_gyre):
    """Guard for the test above: the two operators are really different on this data."""
    online, _ = paper_eigenpairs(small_gyre, 3, sigma=SIGMA, eps=EPS)
    offline, _ = paper_eigenpairs(small_gyre, 3, sigma=SIGMA, eps=EPS, offline=True)
    assert np.abs(online - offline).max() > 1e-3


def test_exact_term_is_zero_on_unobserved_particles(small_gyre):
    """The offline mean is one snapshot's B: zero on unobserved rows and columns, and
    (G_OO + |O| eps I)^-1 G_OO on the observed block."""
    trajectory = with_missing(small_gyre)
    est = OnlineCoherentSets(solver="exact", operator="offline", sigma=SIGMA, eps=EPS).fit(
        trajectory
    )
    last = trajectory[-1]
    missing = np.isnan(last).any(axis=1)
    assert missing.sum() == 9  # 8 NaN rows and a row with one NaN coordinate
    term = est.accumulator_.mean
    assert not term[missing].any() and not term[:, missing].any()
    seen = last[~missing]
    gram = gaussian_gram(seen, seen, SIGMA)
    block = np.linalg.solve(gram + EPS * len(seen) * np.eye(len(seen)), gram)
    np.testing.assert_allclose(term[np.ix_(~missing, ~missing)], block, rtol=1e-7, atol=1e-9)


# ---------------------------------------------------------------- Nystrom = exact

KERNELS = {
    "gaussian": ("gyre", dict(sigma=SIGMA)),
    "periodic-gaussian": ("bickley", dict(sigma=1.0, period=(BickleyJet().x_period, None))),
    "polynomial": ("gyre", dict(kernel="polynomial", degree=2)),
}


def fit_pair(trajectory, n_features, precision="double", **params):
    """The exact and the Nystrom estimator fitted on the same data with the same seed (in
    double precision unless said: the exact solver's)."""
    exact = OnlineCoherentSets(solver="exact", random_state=0, **params).fit(trajectory)
    low_rank = OnlineCoherentSets(
        solver="nystrom", n_features=n_features, precision=precision, random_state=0, **params
    ).fit(trajectory)
    return exact, low_rank


@pytest.mark.parametrize("missing", [False, True], ids=["complete", "missing-rows"])
@pytest.mark.parametrize("kernel", KERNELS.values(), ids=KERNELS)
def test_single_precision_blocks_keep_the_spectrum_and_the_labels(trajectories, kernel, missing):
    """float32 n x m blocks (the default) against the exact solver, every particle a
    landmark (the worst conditioning the landmark spectra get): rho^2 within 1e-4, the
    same labels."""
    name, params = kernel
    trajectory = trajectories[f"{name}-missing" if missing else name]
    exact, single = fit_pair(trajectory, trajectory.shape[1], precision="single", **params)
    np.testing.assert_allclose(single.eigenvalues_, exact.eigenvalues_, rtol=0, atol=1e-4)
    assert adjusted_rand_score(exact.labels_, single.labels_) == 1.0


def test_features_made_in_a_workspace_are_the_features(trajectories):
    """A workspace changes where the features are made, not what they are: equal to a map
    without one, in reused memory at the next call, growing when a larger set needs it."""
    trajectory = trajectories["gyre"]
    reference = trajectory[0]
    feature_map = NystromMap.build(GaussianKernel(SIGMA), reference[:20], np.float32)
    workspace = Workspace()
    first = feature_map(trajectory[1], np.float32, workspace)
    np.testing.assert_array_equal(first, feature_map(trajectory[1], np.float32))
    second = feature_map(trajectory[2], np.float32, workspace)
    assert np.shares_memory(first, second)
    np.testing.assert_array_equal(second, feature_map(trajectory[2], np.float32))
    larger = np.concatenate([trajectory[1], trajectory[2]])
    grown = feature_map(larger, np.float32, workspace)
    np.testing.assert_array_equal(grown, feature_map(larger, np.float32))


def test_a_snapshot_term_outlives_the_next_snapshot(trajectories):
    """The terms a solver returns are its own arrays: the next snapshot, made in the same
    workspace, leaves an earlier term as it was."""
    trajectory = trajectories["gyre"]
    solver = OnlineCoherentSets(n_features=20, random_state=0).fit(trajectory[:2]).solver_
    observed = np.ones(trajectory.shape[1], bool)
    first = solver.snapshot_term(trajectory[1], observed)
    kept = first.copy()
    solver.snapshot_term(trajectory[2], observed)
    np.testing.assert_array_equal(first, kept)


def test_unknown_precision_is_refused_by_name(trajectories):
    with pytest.raises(ValueError, match="unknown precision 'half'"):
        OnlineCoherentSets(precision="half").partial_fit(trajectories["gyre"][0])


@pytest.mark.parametrize("missing", [False, True], ids=["complete", "missing-rows"])
@pytest.mark.parametrize("operator", ["online", "offline"])
@pytest.mark.parametrize("kernel", KERNELS.values(), ids=KERNELS)
def test_nystrom_with_all_landmarks_equals_exact(trajectories, kernel, operator, missing):
    """With every particle a landmark the low-rank solver is the exact one: same rho^2,
    same (normalised, sign-fixed) eigenfunctions, same labels and the same map off the data."""
    name, params = kernel
    trajectory = trajectories[f"{name}-missing" if missing else name]
    n = trajectory.shape[1]
    exact, low_rank = fit_pair(trajectory, n, operator=operator, **params)

    np.testing.assert_allclose(low_rank.eigenvalues_, exact.eigenvalues_, rtol=1e-8)
    np.testing.assert_allclose(low_rank.eigenfunctions_, exact.eigenfunctions_, atol=1e-6)
    assert adjusted_rand_score(exact.labels_, low_rank.labels_) == 1.0
    # Eigenfunctions as a map: the same values at positions that are not particles.
    lo, hi = trajectory[0].min(axis=0), trajectory[0].max(axis=0)
    elsewhere = np.random.default_rng(5).uniform(lo, hi, size=(40, 2))
    np.testing.assert_allclose(low_rank.transform(elsewhere), exact.transform(elsewhere), atol=1e-6)


@pytest.mark.parametrize("centre", [False, True], ids=["uncentred", "centred"])
def test_nystrom_with_more_features_than_particles_equals_exact(trajectories, centre):
    """n_features > n is clipped to n and still reproduces the exact solver."""
    trajectory = trajectories["gyre-missing"]
    exact, low_rank = fit_pair(trajectory, 10 * trajectory.shape[1], sigma=SIGMA, centre=centre)
    np.testing.assert_allclose(low_rank.eigenvalues_, exact.eigenvalues_, rtol=1e-8)
    np.testing.assert_allclose(low_rank.eigenfunctions_, exact.eigenfunctions_, atol=1e-6)
    assert adjusted_rand_score(exact.labels_, low_rank.labels_) == 1.0


# ---------------------------------------------------------------- Nystrom ~ exact


@pytest.fixture(scope="module")
def gyre_400():
    """400 double-gyre particles at t = 0, 5, 10, 15, 20 and the exact fits on them
    (online over all snapshots, offline at the last one)."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 400, np.random.default_rng(4))
    trajectory = advect(flow, x0, np.linspace(0.0, 20.0, 5))
    exact = {
        "online": OnlineCoherentSets(3, sigma=SIGMA, solver="exact", random_state=0).fit(
            trajectory
        ),
        "offline": OnlineCoherentSets(3, sigma=SIGMA, solver="exact", random_state=0).fit(
            trajectory[[0, -1]]
        ),
    }
    return trajectory, exact


@pytest.mark.parametrize("seed", [0, 1], ids=lambda s: f"landmarks-seed={s}")
@pytest.mark.parametrize("operator", ["online", "offline"])
def test_nystrom_with_few_features_close_to_exact(gyre_400, operator, seed):
    """The accuracy claim the design rests on: 100 landmarks for 400 particles of a smooth
    flow give the top rho^2 within 1e-3 and (almost) the same coherent sets."""
    trajectory, exact = gyre_400
    data = trajectory if operator == "online" else trajectory[[0, -1]]
    low_rank = OnlineCoherentSets(3, sigma=SIGMA, n_features=100, random_state=seed).fit(data)
    assert low_rank.solver_.feature_map.landmarks.shape[0] == 100
    np.testing.assert_allclose(low_rank.eigenvalues_, exact[operator].eigenvalues_, atol=1e-3)
    assert adjusted_rand_score(exact[operator].labels_, low_rank.labels_) >= 0.98
