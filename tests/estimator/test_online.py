"""The estimator's contract: chunked updates, the running mean, missing rows, input
checks (and that a refused call changes nothing), determinism and predict."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError

from estimator import OnlineCoherentSets
from estimator.accumulator import RunningMean
from estimator.online import observed_rows
from robots.flows import DoubleGyre, advect, uniform_particles

N = 80


@pytest.fixture(scope="module")
def gyre():
    """80 double-gyre particles at t = 0, 4, 8, 12, 16, 20 (read-only)."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, N, np.random.default_rng(0))
    trajectory = advect(flow, x0, np.linspace(0.0, 20.0, 6))
    trajectory.flags.writeable = False
    return trajectory


@pytest.fixture(scope="module")
def gyre_missing(gyre):
    """The same trajectory with 10 random particles unobserved in each later snapshot."""
    out = gyre.copy()
    rng = np.random.default_rng(1)
    for t in range(1, len(out)):
        out[t, rng.choice(N, 10, replace=False)] = np.nan
    out.flags.writeable = False
    return out


def make(**params):
    params = {"n_sets": 3, "sigma": 0.75, "random_state": 0, **params}
    return OnlineCoherentSets(**params)


def stream(est, trajectory):
    """partial_fit the snapshots one by one."""
    for snapshot in trajectory:
        est.partial_fit(snapshot)
    return est


def fitted_state(est):
    """Copies of everything a refused call must leave alone."""
    return {
        "labels_": est.labels_.copy(),
        "eigenvalues_": est.eigenvalues_.copy(),
        "eigenfunctions_": est.eigenfunctions_.copy(),
        "cluster_centers_": est.cluster_centers_.copy(),
        "n_snapshots_": est.n_snapshots_,
        "n_observed_": est.n_observed_,
        "mean": est.accumulator_.mean.copy(),
        "weight": est.accumulator_.weight,
        "count": est.accumulator_.count,
        # Private, but the sharpest check that a refused call drew no k-means numbers.
        "rng": est._rng.bit_generator.state,
    }


def assert_unchanged(est, before):
    after = fitted_state(est)
    assert after.keys() == before.keys()
    for name, value in before.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(after[name], value, err_msg=name)
        else:
            assert after[name] == value, name


def assert_same_fit(a, b):
    np.testing.assert_array_equal(a.labels_, b.labels_)
    np.testing.assert_array_equal(a.eigenvalues_, b.eigenvalues_)
    np.testing.assert_array_equal(a.eigenfunctions_, b.eigenfunctions_)
    np.testing.assert_array_equal(a.cluster_centers_, b.cluster_centers_)
    assert a.n_snapshots_ == b.n_snapshots_


# ---------------------------------------------------------------- chunked = batch


@pytest.mark.parametrize("missing", [False, True], ids=["complete", "missing-rows"])
@pytest.mark.parametrize("operator", ["online", "offline"])
@pytest.mark.parametrize("solver", ["nystrom", "exact"])
def test_partial_fit_snapshot_by_snapshot_equals_fit(gyre, gyre_missing, solver, operator, missing):
    """Streaming the snapshots gives bit-identical results to fit on the whole trajectory."""
    trajectory = gyre_missing if missing else gyre
    params = dict(solver=solver, operator=operator, n_features=30)
    batch = make(**params).fit(trajectory)
    chunked = stream(make(**params), trajectory)
    assert_same_fit(batch, chunked)
    assert batch.n_snapshots_ == len(trajectory) - 1


def test_fit_starts_afresh(gyre):
    """fit forgets earlier partial_fit calls (and earlier fits)."""
    reference = make().fit(gyre)
    est = stream(make(), gyre[3:])  # a different reference and history
    est.fit(gyre)
    assert_same_fit(est, reference)
    est.fit(gyre)
    assert_same_fit(est, reference)


def test_partial_fit_after_fit_continues(gyre):
    """partial_fit after fit adds snapshots to the fitted mean."""
    est = make().fit(gyre[:4])
    est.partial_fit(gyre[4]).partial_fit(gyre[5])
    assert_same_fit(est, make().fit(gyre))


def test_decay_zero_is_the_offline_operator(gyre):
    online_forgetful = make(decay=0.0).fit(gyre)
    offline = make(operator="offline").fit(gyre)
    np.testing.assert_array_equal(online_forgetful.eigenvalues_, offline.eigenvalues_)
    np.testing.assert_array_equal(online_forgetful.labels_, offline.labels_)


# ---------------------------------------------------------------- running mean


@pytest.fixture(scope="module")
def terms():
    rng = np.random.default_rng(7)
    return [rng.normal(size=(4, 4)) for _ in range(7)]


def accumulate(terms, decay=1.0, start=None):
    acc = RunningMean() if start is None else start
    for term in terms:
        acc = acc.added(term, decay)
    return acc


def test_running_mean_is_the_mean(terms):
    acc = accumulate(terms)
    np.testing.assert_allclose(acc.mean, np.mean(terms, axis=0), rtol=1e-13)
    assert acc.count == len(terms) and acc.weight == len(terms)


@pytest.mark.parametrize("decay", [0.0, 0.3, 0.9], ids=lambda d: f"decay={d}")
def test_running_mean_with_decay_is_exponentially_weighted(terms, decay):
    """decay multiplies the weight of everything seen so far at each new term."""
    weights = decay ** np.arange(len(terms) - 1, -1, -1, dtype=float)
    expected = np.tensordot(weights, np.array(terms), axes=1) / weights.sum()
    np.testing.assert_allclose(accumulate(terms, decay).mean, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("split", [0, 1, 3, 7], ids=lambda s: f"split={s}")
def test_merged_partial_means_equal_one_mean(terms, split):
    """Partial accumulators built on different machines merge into the mean over all."""
    merged = accumulate(terms[:split]).merged(accumulate(terms[split:]))
    whole = accumulate(terms)
    np.testing.assert_allclose(merged.mean, whole.mean, rtol=1e-13)
    assert (merged.weight, merged.count) == (whole.weight, whole.count)


def test_running_mean_is_immutable(terms):
    """added returns a new accumulator: the old one (and the caller's term) are untouched."""
    first = accumulate(terms[:2])
    before = first.mean.copy()
    term = terms[2].copy()
    second = first.added(term)
    term[:] = 0.0
    np.testing.assert_array_equal(first.mean, before)
    np.testing.assert_allclose(second.mean, np.mean(terms[:3], axis=0), rtol=1e-13)


def test_running_mean_refuses_empty_mean_and_shape_mismatch():
    with pytest.raises(ValueError, match="empty"):
        _ = RunningMean().mean
    with pytest.raises(ValueError, match="term shape"):
        RunningMean().added(np.eye(2)).added(np.eye(3))


@pytest.mark.parametrize("solver", ["nystrom", "exact"])
def test_snapshot_terms_from_two_machines_add_up(gyre_missing, solver):
    """Terms of the first snapshots summed on one machine and of the rest on another,
    then merged, give the estimator's own mean and eigenvalues."""
    est = make(solver=solver, n_features=30).fit(gyre_missing)
    terms = [est.solver_.snapshot_term(y, ~np.isnan(y).any(axis=1)) for y in gyre_missing[1:]]
    merged = accumulate(terms[:2]).merged(accumulate(terms[2:]))
    np.testing.assert_allclose(merged.mean, est.accumulator_.mean, rtol=1e-12, atol=1e-14)
    pairs = est.solver_.solve(merged.mean, 3)
    np.testing.assert_allclose(pairs.eigenvalues, est.eigenvalues_, rtol=1e-10)


# ---------------------------------------------------------------- missing rows


@pytest.mark.parametrize("solver", ["nystrom", "exact"])
def test_snapshot_with_missing_rows_still_updates(gyre, solver):
    """A snapshot with NaN rows counts, changes the operator and leaves every label."""
    partial = gyre[3].copy()
    partial[:20] = np.nan
    base = stream(make(solver=solver, n_features=30), gyre[:3])
    skipped = fitted_state(base)
    base.partial_fit(partial)
    assert base.n_snapshots_ == skipped["n_snapshots_"] + 1
    assert base.n_observed_ == N - 20
    assert base.accumulator_.weight == base.n_snapshots_  # full weight in the average
    assert np.abs(base.eigenvalues_ - skipped["eigenvalues_"]).max() > 1e-6
    full = stream(make(solver=solver, n_features=30), gyre[:4])
    assert np.abs(base.eigenvalues_ - full.eigenvalues_).max() > 1e-6
    assert base.labels_.shape == (N,)
    assert set(np.unique(base.labels_)) <= {0, 1, 2}


def test_particle_never_seen_again_keeps_a_label(gyre):
    """A particle unobserved in every later snapshot still gets the set of its reference
    position."""
    trajectory = gyre.copy()
    trajectory[1:, 5] = np.nan
    est = make().fit(trajectory)
    assert est.labels_.shape == (N,)
    assert est.labels_[5] in (0, 1, 2)
    assert est.labels_[5] == est.predict(gyre[0, 5:6])[0]


@pytest.mark.parametrize("solver", ["nystrom", "exact"])
@pytest.mark.parametrize("axis", [0, 1], ids=["x-nan", "y-nan"])
def test_row_with_one_nan_coordinate_is_missing(gyre, solver, axis):
    """One NaN coordinate makes the whole row unobserved: same result as a NaN row."""
    one = gyre.copy()
    one[2, 7, axis] = np.nan
    row = gyre.copy()
    row[2, 7, :] = np.nan
    a = make(solver=solver, n_features=30).fit(one)
    b = make(solver=solver, n_features=30).fit(row)
    assert_same_fit(a, b)
    single = make(solver=solver, n_features=30).partial_fit(gyre[0]).partial_fit(one[2])
    assert single.n_observed_ == N - 1


# ---------------------------------------------------------------- bad input


BAD_PARAMS = {
    "unknown kernel": (dict(kernel="laplacian"), "unknown kernel 'laplacian'"),
    "unknown solver": (dict(solver="dense"), "unknown solver 'dense'"),
    "unknown operator": (dict(operator="batch"), "unknown operator 'batch'"),
    "sigma zero": (dict(sigma=0.0), "sigma must be a positive number"),
    "sigma negative": (dict(sigma=-0.75), "sigma must be a positive number"),
    "sigma nan": (dict(sigma=np.nan), "sigma must be a positive number"),
    "sigma inf": (dict(sigma=np.inf), "sigma must be a positive number"),
    "eps zero": (dict(eps=0.0), "eps must be a positive number"),
    "eps negative": (dict(eps=-1e-3), "eps must be a positive number"),
    "eps nan": (dict(eps=np.nan), "eps must be a positive number"),
    "eps inf": (dict(eps=np.inf), "eps must be a positive number"),
    "decay negative": (dict(decay=-0.1), r"decay must lie in \[0, 1\]"),
    "decay above one": (dict(decay=1.5), r"decay must lie in \[0, 1\]"),
    "decay nan": (dict(decay=np.nan), r"decay must lie in \[0, 1\]"),
    "period wrong length": (dict(period=(20.0,)), "period must give one entry per dimension"),
    "period zero": (dict(period=(0.0, None)), "each period must be None or a positive"),
    "period negative": (dict(period=(None, -1.0)), "each period must be None or a positive"),
    "period nan": (dict(period=(np.nan, None)), "each period must be None or a positive"),
    "period with polynomial": (
        dict(kernel="polynomial", period=(2.0, None)),
        "period is supported by the gaussian kernel only",
    ),
    "degree zero": (dict(kernel="polynomial", degree=0), "degree must be a positive integer"),
    "n_sets zero": (dict(n_sets=0), "n_sets must be a positive integer"),
    "n_sets fractional": (dict(n_sets=2.5), "n_sets must be a positive integer"),
    "n_eigenvectors zero": (dict(n_eigenvectors=0), "n_eigenvectors must be a positive"),
    "n_features zero": (dict(n_features=0), "n_features must be a positive integer"),
    "n_init zero": (dict(n_init=0), "n_init must be a positive integer"),
    "more sets than particles": (dict(n_sets=N + 1), f"{N} particles are fewer than n_sets"),
}


@pytest.mark.parametrize(("params", "message"), BAD_PARAMS.values(), ids=BAD_PARAMS)
def test_bad_parameters_are_refused_at_the_reference(gyre, params, message):
    est = make(**params)
    with pytest.raises(ValueError, match=message):
        est.partial_fit(gyre[0])
    assert not hasattr(est, "solver_")  # nothing was started
    with pytest.raises(ValueError, match=message):
        make(**params).fit(gyre)


@pytest.mark.parametrize(
    "params",
    [dict(sigma="wide"), dict(eps="small"), dict(decay="slow"), dict(period=20.0)],
    ids=["sigma-str", "eps-str", "decay-str", "period-scalar"],
)
def test_non_numeric_parameters_raise_value_error(gyre, params):
    name = next(iter(params))
    with pytest.raises(ValueError, match=name):
        make(**params).partial_fit(gyre[0])


def _bad_references():
    x0 = np.random.default_rng(0).uniform(size=(N, 2))
    nan, inf = x0.copy(), x0.copy()
    nan[3, 1] = np.nan
    inf[4, 0] = -np.inf
    return {
        "1-D": (x0[:, 0], "reference snapshot must be 2-D"),
        "3-D": (x0[None], "reference snapshot must be 2-D"),
        "NaN": (nan, r"reference snapshot has NaN or inf in 1 rows \(first: \[3\]\)"),
        "inf": (inf, r"reference snapshot has NaN or inf in 1 rows \(first: \[4\]\)"),
        "strings": ([["a", "b"]] * N, "reference snapshot must be a numeric array"),
        "ragged": ([[0.0, 1.0], [2.0]] * N, "reference snapshot must be a numeric array"),
        "fewer particles than sets": (x0[:2], "2 particles are fewer than n_sets=3"),
    }


BAD_REFERENCES = _bad_references()


@pytest.mark.parametrize(("reference", "message"), BAD_REFERENCES.values(), ids=BAD_REFERENCES)
def test_bad_reference_is_refused(gyre, reference, message):
    """A refused reference leaves the estimator unstarted; a valid one then starts it."""
    est = make()
    with pytest.raises(ValueError, match=message):
        est.partial_fit(reference)
    assert not hasattr(est, "solver_") and not hasattr(est, "reference_")
    stream(est, gyre)
    assert_same_fit(est, make().fit(gyre))


def _bad_snapshots():
    y = np.random.default_rng(1).uniform(size=(N, 2))
    inf, minus_inf = y.copy(), y.copy()
    inf[0, 0] = np.inf
    minus_inf[5, 1] = -np.inf
    inf_and_nan = inf.copy()
    inf_and_nan[1] = np.nan
    one_nan_per_row = y.copy()  # every row has a NaN, in x or in y
    one_nan_per_row[::2, 0] = np.nan
    one_nan_per_row[1::2, 1] = np.nan
    shape = "every snapshot must hold the same particles in the same order"
    return {
        "1-D": (y[:, 0], r"snapshot must be 2-D .* got shape \(80,\)"),
        "3-D": (y[None], r"snapshot must be 2-D .* got shape \(1, 80, 2\)"),
        "fewer rows": (y[:-1], rf"shape \(79, 2\), but the reference has 80 particles .*{shape}"),
        "more rows": (np.vstack([y, y[:1]]), rf"shape \(81, 2\).*{shape}"),
        "more dims": (np.hstack([y, y[:, :1]]), rf"shape \(80, 3\), .* in 2 dimensions.*{shape}"),
        "fewer dims": (y[:, :1], rf"shape \(80, 1\).*{shape}"),
        "inf": (inf, "snapshot holds inf; mark an unobserved particle with a NaN row"),
        "-inf": (minus_inf, "snapshot holds inf"),
        "inf and NaN": (inf_and_nan, "snapshot holds inf"),
        "all NaN": (np.full((N, 2), np.nan), r"snapshot observes no particle \(every row is NaN\)"),
        "one NaN per row": (one_nan_per_row, "snapshot observes no particle"),
        "strings": ([["a", "b"]] * N, "snapshot must be a numeric array"),
    }


BAD_SNAPSHOTS = _bad_snapshots()


@pytest.mark.parametrize("solver", ["nystrom", "exact"])
@pytest.mark.parametrize(("snapshot", "message"), BAD_SNAPSHOTS.values(), ids=BAD_SNAPSHOTS)
def test_refused_snapshot_changes_nothing(gyre, snapshot, message, solver):
    """A refused later snapshot raises a ValueError naming the problem, leaves every fitted
    attribute exactly as it was, and the next valid snapshot gives the same result as if the
    bad call had never happened."""
    est = stream(make(solver=solver, n_features=30), gyre[:3])
    before = fitted_state(est)
    with pytest.raises(ValueError, match=message):
        est.partial_fit(snapshot)
    assert_unchanged(est, before)
    est.partial_fit(gyre[3])
    assert_same_fit(est, stream(make(solver=solver, n_features=30), gyre[:4]))


def test_refused_fit_keeps_the_previous_fit(gyre):
    est = make().fit(gyre)
    before = fitted_state(est)
    broken = gyre.copy()
    broken[2, 0] = np.inf
    with pytest.raises(ValueError, match="snapshot holds inf"):
        est.fit(broken)
    assert_unchanged(est, before)


@pytest.mark.parametrize(
    ("trajectory", "message"),
    [
        (np.zeros((N, 2)), r"trajectory must be 3-D .* got shape \(80, 2\)"),
        (np.zeros((1, N, 2)), "needs the reference and at least one later snapshot, got 1"),
    ],
    ids=["2-D", "reference only"],
)
def test_bad_trajectory_is_refused(trajectory, message):
    with pytest.raises(ValueError, match=message):
        make().fit(trajectory)


# ---------------------------------------------------------------- determinism, sklearn API


@pytest.mark.parametrize("solver", ["nystrom", "exact"])
def test_same_seed_same_result(gyre_missing, solver):
    a = make(solver=solver, n_features=20, random_state=3).fit(gyre_missing)
    b = make(solver=solver, n_features=20, random_state=3).fit(gyre_missing)
    assert_same_fit(a, b)


def test_seed_picks_the_landmarks(gyre):
    """Different seeds draw different landmarks (so the seed is really used)."""
    a = make(n_features=20, random_state=1).fit(gyre)
    b = make(n_features=20, random_state=2).fit(gyre)
    assert not np.array_equal(a.solver_.landmark_order, b.solver_.landmark_order)
    assert not np.array_equal(a.eigenvalues_, b.eigenvalues_)


def test_numpy_generator_as_random_state(gyre):
    """A Generator works; two Generators with the same seed give the same result."""
    a = make(n_features=20, random_state=np.random.default_rng(11)).fit(gyre)
    b = make(n_features=20, random_state=np.random.default_rng(11)).fit(gyre)
    assert_same_fit(a, b)
    assert a.labels_.shape == (N,)


def test_clone_gives_an_unfitted_copy_with_the_same_params(gyre):
    est = make(kernel="gaussian", sigma=0.5, period=(2.0, None), n_features=25, decay=0.9)
    est.fit(gyre)
    copy = clone(est)
    assert copy.get_params() == est.get_params()
    assert not hasattr(copy, "labels_") and not hasattr(copy, "solver_")
    with pytest.raises(NotFittedError):
        copy.predict(gyre[0])
    assert_same_fit(copy.fit(gyre), est)


def test_get_and_set_params():
    est = make()
    params = est.get_params()
    assert {"n_sets", "kernel", "sigma", "eps", "solver", "n_features", "random_state"} <= set(
        params
    )
    assert params["sigma"] == 0.75 and params["solver"] == "nystrom"
    assert est.set_params(sigma=0.3, solver="exact") is est
    assert est.get_params()["sigma"] == 0.3 and est.solver == "exact"
    with pytest.raises(ValueError, match="bandwidth"):
        est.set_params(bandwidth=1.0)


@pytest.mark.parametrize("dims", [1, 2, 3])
def test_observed_rows_are_the_rows_without_a_nan(dims):
    rng = np.random.default_rng(dims)
    points = rng.normal(size=(200, dims))
    points[rng.random(points.shape) < 0.1] = np.nan
    points[3] = np.inf  # an infinite row is observed (the update refuses it by name)
    expected = np.array([not any(np.isnan(value) for value in row) for row in points])
    np.testing.assert_array_equal(observed_rows(points), expected)


# ---------------------------------------------------------------- predict, transform


@pytest.fixture(scope="module")
def fitted(gyre):
    return make().fit(gyre)


def test_predict_at_reference_positions_gives_the_labels(fitted, gyre):
    labels = fitted.predict(gyre[0])
    assert labels.shape == (N,)
    assert np.issubdtype(labels.dtype, np.integer)
    assert (labels == fitted.labels_).mean() >= 0.99


def test_transform_at_reference_positions_gives_the_eigenfunctions(fitted, gyre):
    np.testing.assert_allclose(fitted.transform(gyre[0]), fitted.eigenfunctions_, atol=1e-10)


def test_predict_anywhere(fitted):
    """Positions that are not particles get a label too (the sets are a map)."""
    points = uniform_particles(DoubleGyre(), 25, np.random.default_rng(9))
    labels = fitted.predict(points)
    assert labels.shape == (25,) and set(labels) <= {0, 1, 2}
    assert fitted.transform(points).shape == (25, 3)
    assert fitted.predict(points[:0]).shape == (0,)


def test_cluster_centers_are_the_set_means(fitted):
    for j in range(3):
        np.testing.assert_allclose(
            fitted.cluster_centers_[j], fitted.eigenfunctions_[fitted.labels_ == j].mean(axis=0)
        )


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.array([[0.5, np.nan]]), "points must be finite"),
        (np.array([[np.inf, 0.5]]), "points must be finite"),
        (np.array([0.5, 0.5]), "points must be 2-D"),
        ([["a", "b"]], "points must be a numeric array"),
    ],
    ids=["nan", "inf", "1-D", "strings"],
)
def test_predict_refuses_bad_points(fitted, points, message):
    with pytest.raises(ValueError, match=message):
        fitted.predict(points)


@pytest.mark.parametrize("period", [None, (2.0, None)], ids=["plain", "periodic"])
def test_predict_refuses_points_of_another_dimension(gyre, period):
    est = make(period=period).fit(gyre[:2])
    with pytest.raises(ValueError, match=r"points.*(dimension|column)"):
        est.predict(np.zeros((3, 3)))


def test_not_fitted_before_two_snapshots(gyre):
    est = make()
    for method in (est.predict, est.transform):
        with pytest.raises(NotFittedError):
            method(gyre[0])
    est.partial_fit(gyre[0])  # the reference alone gives no sets yet
    assert not hasattr(est, "labels_")
    for method in (est.predict, est.transform):
        with pytest.raises(NotFittedError):
            method(gyre[0])
    est.partial_fit(gyre[1])
    assert est.predict(gyre[0]).shape == (N,)
