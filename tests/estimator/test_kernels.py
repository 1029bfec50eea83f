"""Kernels: the Gram formulas, the periodic embedding, and the parameter checks."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.kernels import (
    GaussianKernel,
    PolynomialKernel,
    embed_periodic,
    make_kernel,
    squared_distances,
)


@pytest.fixture(scope="module")
def points():
    """Two small point sets in 3-D, so that every axis enters the norm."""
    rng = np.random.default_rng(0)
    return rng.normal(size=(7, 3)), rng.normal(size=(5, 3))


def gaussian_formula(a, b, sigma):
    """exp(-|a_i - b_j|^2 / (2 sigma^2)) with explicit loops over the pairs."""
    out = np.empty((len(a), len(b)))
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i, j] = np.exp(-np.sum((x - y) ** 2) / (2 * sigma**2))
    return out


@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.5], ids=lambda s: f"sigma={s}")
def test_gaussian_gram_matches_formula(points, sigma):
    a, b = points
    np.testing.assert_allclose(GaussianKernel(sigma).gram(a, b), gaussian_formula(a, b, sigma))


def test_gaussian_uses_squared_norm():
    """At distance sigma the kernel is exp(-1/2); the paper's unsquared typo would differ."""
    sigma = 0.7
    value = GaussianKernel(sigma).gram(np.zeros((1, 2)), np.array([[sigma, 0.0]]))
    np.testing.assert_allclose(value, [[np.exp(-0.5)]], rtol=1e-14)


def test_gaussian_gram_symmetric_unit_diagonal(points):
    a, _ = points
    gram = GaussianKernel(1.3).gram(a, a)
    np.testing.assert_allclose(gram, gram.T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.diag(gram), 1.0, rtol=0, atol=1e-15)


@pytest.mark.parametrize("period", [None, (2.0, None)], ids=["plain", "x wraps"])
def test_gaussian_gram_in_single_precision_is_the_formula_rounded(period):
    """The compiled float32 block (kernel_passes) against the double formula: each entry's
    relative error within 5e-7 (1 + |exponent|) (float32 coordinates round the exponent,
    so the error grows with it) and 4e-7 absolute, 0 below e^-87, never above 1; far from
    the origin (coordinates of 1e5, as a projected map's) as accurate."""
    rng = np.random.default_rng(3)
    a, b = rng.uniform(-3.0, 3.0, size=(1000, 2)), rng.uniform(-3.0, 3.0, size=(37, 2))
    sigma = 0.4  # exponents from 0 to about -225: past e^-87 as well
    kernel = GaussianKernel(sigma, () if period is None else period)
    double = kernel.gram(a, b)
    kept = double > np.exp(-87.0)
    exponent = np.log(double[kept])
    for offset in (0.0, 1e5):
        single = kernel.gram(a + offset, b + offset, np.float32)
        assert single.dtype == np.float32 and single.shape == (1000, 37)
        assert single.max() <= 1.0
        relative = np.abs(single[kept] - double[kept]) / double[kept]
        assert (relative <= 5e-7 * (1.0 + np.abs(exponent))).all(), relative.max()
        assert (single[double < 1e-39] == 0.0).all()
        assert np.abs(single - double).max() < 4e-7


def test_squared_distances_never_negative():
    """Rounding in |a|^2 + |b|^2 - 2 a.b must not give negative squared distances."""
    a = np.random.default_rng(0).normal(size=(50, 2)) * 1e3  # unclamped minimum: -9e-10
    assert (squared_distances(a, a) >= 0).all()


PERIODS = {
    "x wraps": (20.0, None),
    "y wraps": (None, 6.0),
    "both wrap": (20.0, 6.0),
}


@pytest.mark.parametrize("period", PERIODS.values(), ids=PERIODS.keys())
@pytest.mark.parametrize("turns", [-2, 1, 3], ids=lambda k: f"shift={k}P")
def test_periodic_shift_by_period_gives_identical_rows(period, turns):
    """A point and its copy whole periods away are the same point to a periodic kernel."""
    rng = np.random.default_rng(1)
    a = rng.uniform([0, -3], [20, 3], size=(6, 2))
    b = rng.uniform([0, -3], [20, 3], size=(9, 2))
    shift = np.array([turns * p if p is not None else 0.0 for p in period])
    kernel = GaussianKernel(1.0, period)
    np.testing.assert_allclose(kernel.gram(a + shift, b), kernel.gram(a, b), rtol=0, atol=1e-12)


def test_periodic_close_across_seam():
    """x = 0.01 and x = P - 0.01 are 0.02 apart through the seam: kernel ~ 1, as for a
    plain Gaussian at distance 0.02, whereas the plain kernel sees them P apart."""
    period, sigma = 20.0, 1.0
    a = np.array([[0.01, 0.5]])
    b = np.array([[period - 0.01, 0.5]])
    wrapped = GaussianKernel(sigma, (period, None)).gram(a, b)[0, 0]
    assert wrapped > 0.9998
    np.testing.assert_allclose(wrapped, np.exp(-(0.02**2) / (2 * sigma**2)), rtol=1e-6)
    assert GaussianKernel(sigma).gram(a, b)[0, 0] < 1e-80


def test_periodic_matches_plain_kernel_for_close_points():
    """For |dx| << P the chord equals |dx|: the periodic kernel is the plain one locally."""
    rng = np.random.default_rng(2)
    a = rng.uniform([5, -1], [6, 1], size=(20, 2))
    periodic = GaussianKernel(1.0, (20.0, None)).gram(a, a)
    plain = GaussianKernel(1.0).gram(a, a)
    np.testing.assert_allclose(periodic, plain, rtol=0, atol=1e-3)


def test_embed_periodic_is_chord_distance():
    """Distances in the embedding are (P / pi) |sin(pi dx / P)|."""
    period = 20.0
    x = np.array([[0.0, 0.0], [3.0, 0.0], [11.0, 0.0], [19.5, 0.0]])
    emb = embed_periodic(x, (period, None))
    assert emb.shape == (4, 3)  # x becomes (cos, sin), y stays
    dist = np.linalg.norm(emb[:, None] - emb[None], axis=2)
    dx = x[:, None, 0] - x[None, :, 0]
    np.testing.assert_allclose(
        dist, period / np.pi * np.abs(np.sin(np.pi * dx / period)), atol=1e-12
    )


def test_embed_periodic_without_period_is_identity():
    x = np.random.default_rng(3).normal(size=(5, 2))
    assert embed_periodic(x, (None, None)) is x


@pytest.mark.parametrize("sigma", [0.3, 0.5, 1.0, 3.0], ids=lambda s: f"sigma={s}")
def test_periodic_gram_positive_semidefinite(sigma):
    """The circle embedding keeps the Gram PSD even when sigma is comparable to the period
    (a 'minimum image' distance gives eigenvalues down to -1.8 on these very points)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 2.0, size=(150, 2))
    gram = GaussianKernel(sigma, (2.0, None)).gram(x, x)
    assert np.linalg.eigvalsh(gram).min() >= -1e-10


@pytest.mark.parametrize(
    ("degree", "coef0"),
    [(1, 0.0), (2, 1.0), (3, 2.5), (2, -0.5)],
    ids=["linear", "quadratic", "cubic", "negative-coef0"],
)
def test_polynomial_gram_matches_formula(points, degree, coef0):
    a, b = points
    expected = np.array([[(x @ y + coef0) ** degree for y in b] for x in a])
    np.testing.assert_allclose(PolynomialKernel(degree, coef0).gram(a, b), expected, rtol=1e-12)


def test_make_kernel_builds_what_was_asked():
    common = dict(sigma=0.75, degree=3, coef0=2.0, n_dims=2)
    gaussian = make_kernel("gaussian", period=None, **common)
    assert gaussian == GaussianKernel(0.75, (None, None))
    periodic = make_kernel("gaussian", period=[20.0, None], **common)
    assert periodic == GaussianKernel(0.75, (20.0, None))
    assert make_kernel("polynomial", period=None, **common) == PolynomialKernel(3, 2.0)


BAD_KERNEL_ARGS = {
    "unknown kernel": (dict(name="laplacian"), "unknown kernel 'laplacian'"),
    "sigma zero": (dict(sigma=0.0), "sigma must be a positive number"),
    "sigma negative": (dict(sigma=-1.0), "sigma must be a positive number"),
    "sigma nan": (dict(sigma=np.nan), "sigma must be a positive number"),
    "sigma inf": (dict(sigma=np.inf), "sigma must be a positive number"),
    "period too short": (dict(period=(20.0,)), r"one entry per dimension \(2\)"),
    "period too long": (dict(period=(20.0, None, None)), "one entry per dimension"),
    "period zero": (dict(period=(0.0, None)), "each period must be None or a positive"),
    "period negative": (dict(period=(None, -6.0)), "each period must be None or a positive"),
    "period inf": (dict(period=(np.inf, None)), "each period must be None or a positive"),
    "period nan": (dict(period=(np.nan, None)), "each period must be None or a positive"),
    "period with polynomial": (
        dict(name="polynomial", period=(20.0, None)),
        "period is supported by the gaussian kernel only",
    ),
    "degree zero": (dict(name="polynomial", degree=0), "degree must be a positive integer"),
    "degree fractional": (dict(name="polynomial", degree=1.5), "degree must be a positive integer"),
}


@pytest.mark.parametrize(("override", "message"), BAD_KERNEL_ARGS.values(), ids=BAD_KERNEL_ARGS)
def test_make_kernel_rejects_bad_parameters(override, message):
    args = dict(name="gaussian", sigma=1.0, degree=2, coef0=1.0, period=None, n_dims=2)
    args.update(override)
    name = args.pop("name")
    with pytest.raises(ValueError, match=message):
        make_kernel(name, **args)


@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=["double", "single"])
@pytest.mark.parametrize(
    "kernel",
    [GaussianKernel(0.8), GaussianKernel(0.8, period=(2.0, None, None)), PolynomialKernel(2, 1.0)],
    ids=["gaussian", "periodic-gaussian", "polynomial"],
)
def test_gram_into_a_given_array_is_the_gram_made_there(points, kernel, dtype):
    """``out``: the same matrix, bit for bit, made in the caller's memory (whatever it held)."""
    a, b = points
    out = np.full((len(a), len(b)), np.nan, dtype)
    made = kernel.gram(a, b, dtype, out)
    assert made is out
    np.testing.assert_array_equal(made, kernel.gram(a, b, dtype))
