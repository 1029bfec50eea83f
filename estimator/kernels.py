"""Kernels on particle positions: Gaussian (optionally periodic per axis) and polynomial.

A kernel is a small frozen object with one method, ``gram(a, b, dtype, out=None)``, giving
the matrix ``[k(a_i, b_j)]`` in that floating type (made in ``out`` when one is given). Both
solvers use only that, so adding a kernel means adding a class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .checks import number_in, positive_int, positive_number
from .kernel_passes import gaussian_block

KERNELS = ("gaussian", "polynomial")


def embed_periodic(points: np.ndarray, period: tuple[float | None, ...]) -> np.ndarray:
    """Replace each periodic coordinate by a point on a circle of that circumference.

    Euclidean distance in the embedding is the chord ``(P / pi) |sin(pi dx / P)|``: it equals
    |dx| for close points, wraps smoothly, and keeps the Gaussian kernel positive definite
    (a plain "minimum image" distance would not).
    """
    if not any(p is not None for p in period):
        return points
    columns = []
    for axis in range(points.shape[1]):
        p = period[axis]
        if p is None:
            columns.append(points[:, axis])
        else:
            angle = (2 * np.pi / p) * points[:, axis]
            radius = p / (2 * np.pi)
            columns += [radius * np.cos(angle), radius * np.sin(angle)]
    return np.stack(columns, axis=1)


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a_i - b_j|^2 through one matrix product (the fast form for many points, few dims)."""
    out = a @ (-2.0 * b.T)
    out += (a * a).sum(axis=1)[:, None]
    out += (b * b).sum(axis=1)[None, :]
    return np.maximum(out, 0.0, out=out)


@dataclass(frozen=True)
class GaussianKernel:
    """k(x, y) = exp(-|x - y|^2 / (2 sigma^2)), with the squared norm (see the science notes)."""

    sigma: float
    period: tuple[float | None, ...] = ()

    def gram(
        self, a: np.ndarray, b: np.ndarray, dtype: type = np.float64, out: np.ndarray | None = None
    ) -> np.ndarray:
        """[k(a_i, b_j)] in ``dtype`` (into ``out`` if given). In single precision the compiled
        block (estimator.kernel_passes: distances and exp fused), in double
        ``augmented_gaussian``."""
        a, b = embed_periodic(a, self.period), embed_periodic(b, self.period)
        # Distances do not change under a shift: centred on b's mean, the coordinates stay
        # small, so float32 keeps them to a few 1e-7 of the domain (and |a|^2 - 2 a.b + |b|^2
        # cancels away few digits).
        shift = b.mean(axis=0)
        a, b = a - shift, b - shift
        scale = -0.5 / self.sigma**2
        if np.dtype(dtype) == np.float32:
            if out is None:
                out = np.empty((a.shape[0], b.shape[0]), np.float32)
            gaussian_block(
                np.ascontiguousarray(a, np.float32),
                np.ascontiguousarray(b.T, np.float32),
                scale,
                out,
            )
            return out
        return augmented_gaussian(a, b, scale, dtype, out)


def augmented_gaussian(
    a: np.ndarray, b: np.ndarray, scale: float, dtype: type, out: np.ndarray | None = None
) -> np.ndarray:
    """[exp(scale |a_i - b_j|^2)] from one matrix product on augmented coordinates
    [a, |a|^2, 1] . [-2 scale b, scale, scale |b|^2] (every exponent), then one exp in place:
    the double-precision path (in single precision the compiled block is nearer the formula,
    its distances summed without this cancellation; tools/update_pieces.py times the two)."""
    d = a.shape[1]
    left = np.empty((a.shape[0], d + 2), dtype)
    left[:, :d], left[:, d], left[:, d + 1] = a, (a * a).sum(axis=1), 1.0
    right = np.empty((b.shape[0], d + 2), dtype)
    right[:, :d], right[:, d], right[:, d + 1] = (
        (-2.0 * scale) * b,
        scale,
        scale * (b * b).sum(axis=1),
    )
    exponent = np.matmul(left, right.T, out=out)  # scale |a_i - b_j|^2
    # Not clamped at 0: rounding can leave a coincident pair's exponent an ulp above it
    # (k = 1 + 2e-16), no worse than every other entry's rounding, and a clamp would cost
    # another pass over the block.
    return np.exp(exponent, out=exponent)


@dataclass(frozen=True)
class PolynomialKernel:
    """k(x, y) = (x . y + coef0)^degree."""

    degree: int = 2
    coef0: float = 1.0

    def gram(
        self, a: np.ndarray, b: np.ndarray, dtype: type = np.float64, out: np.ndarray | None = None
    ) -> np.ndarray:
        block: np.ndarray = np.matmul(
            a.astype(dtype, copy=False), b.astype(dtype, copy=False).T, out=out
        )
        block += self.coef0
        block **= self.degree
        return block


Kernel = GaussianKernel | PolynomialKernel
"""What the solvers need of a kernel: ``gram(a, b, dtype, out=None)``, the (len(a), len(b))
matrix."""


def make_kernel(
    name: str,
    *,
    sigma: float,
    degree: int,
    coef0: float,
    period: tuple[float | None, ...] | None,
    n_dims: int,
) -> Kernel:
    """Build a kernel from the estimator's parameters, checking each one by name."""
    if name == "gaussian":
        sigma = positive_number("sigma", sigma)
        if period is None:
            period = (None,) * n_dims
        elif not isinstance(period, tuple | list):
            raise ValueError(f"period must be a tuple with one entry per dimension, got {period!r}")
        period = tuple(period)
        if len(period) != n_dims:
            raise ValueError(
                f"period must give one entry per dimension ({n_dims}), "
                f"got {len(period)}: {period!r}"
            )
        for p in period:
            if p is not None and not (isinstance(p, int | float) and math.isfinite(p) and p > 0):
                raise ValueError(f"each period must be None or a positive number, got {p!r}")
        return GaussianKernel(sigma, tuple(None if p is None else float(p) for p in period))
    if name == "polynomial":
        degree = positive_int("degree", degree)
        # A negative offset makes the kernel indefinite: the regularised inverses then fail.
        coef0 = number_in("coef0", coef0, 0.0, math.inf)
        if period is not None and any(p is not None for p in period):
            raise ValueError("period is supported by the gaussian kernel only")
        return PolynomialKernel(degree, coef0)
    raise ValueError(f"unknown kernel {name!r}; expected one of {', '.join(KERNELS)}")
