"""The Gaussian kernel block in single precision, compiled (numba): distances and exp fused.

A snapshot's n x m kernel block is most of an update's element-wise work. numpy makes it in
passes (a product for the exponents, an exp over the block; tools/update_pieces.py times
it beside this one); compiled, each block of rows is made while it is in the cache,
from distances summed directly (no |a|^2 - 2 a.b + |b|^2 cancellation, so an entry is never
above 1), with an exp the compiler vectorises.

The exp is the classic single-precision one (Cephes' expf: x = k ln 2 + r with ln 2 in two
parts, a degree-7 polynomial for e^r, 2^k put into the exponent bits): within 1e-7 of the
exact value relative (about one float32 rounding; tests/estimator/test_kernels.py), 0 below
e^-87 (the smallest normal float32 is 1.2e-38). fastmath allows only contraction into fused
multiply-adds, so a block repeats to the bit on one machine.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_LOG2E = np.float32(1.44269504088896341)
_LN2_HI = np.float32(0.693359375)  # ln 2 = _LN2_HI + _LN2_LO, the first exact in few bits
_LN2_LO = np.float32(-2.12194440e-4)
_ROUND = np.float32(12582912.0)  # 1.5 * 2^23: adding it rounds to an integer in the low bits
_ROUND_BITS = 0x4B400000  # _ROUND's bit pattern
_LOWEST = np.float32(-87.0)  # below: 2^k would not be a normal float32
_P = tuple(
    np.float32(c)
    for c in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2,
              1.6666665459e-1, 5.0000001201e-1)
)  # fmt: skip
_ONE = np.float32(1.0)
_ZERO = np.float32(0.0)
ROWS = 64
"""Rows of the block made at a time (64 x m exponents stay in the first-level cache)."""


@njit(cache=True, nogil=True, fastmath={"contract"})
def _exp_into(exponents, out):  # pragma: no cover - compiled
    """out = exp(exponents) (float32, 1-D), overwriting ``exponents``."""
    size = exponents.shape[0]
    scaled = np.empty(size, np.float32)
    scaled_bits = scaled.view(np.int32)
    p0, p1, p2, p3, p4, p5 = _P
    for q in range(size):
        x = exponents[q]
        v = max(x, _LOWEST)
        rounded = v * _LOG2E + _ROUND
        k = rounded - _ROUND
        r = (v - k * _LN2_HI) - k * _LN2_LO
        poly = ((((p0 * r + p1) * r + p2) * r + p3) * r + p4) * r + p5
        value = poly * (r * r) + r + _ONE
        exponents[q] = value if x >= _LOWEST else _ZERO
        scaled[q] = rounded
    for q in range(size):  # 2^k from the integer k in the low bits
        scaled_bits[q] = (scaled_bits[q] - _ROUND_BITS + 127) << 23
    for q in range(size):
        out[q] = exponents[q] * scaled[q]


@njit(cache=True, nogil=True, fastmath={"contract"})
def gaussian_block(points, landmarks_t, scale, out):  # pragma: no cover - compiled
    """out[i, j] = exp(scale |points_i - landmarks_j|^2): points (n, d), landmarks
    transposed (d, m), out (n, m), all float32; ``scale`` = -1 / (2 sigma^2)."""
    n, d = points.shape
    m = landmarks_t.shape[1]
    exponents = np.empty(ROWS * m, np.float32)
    flat = out.reshape(n * m)
    factor = np.float32(scale)
    for start in range(0, n, ROWS):
        stop = min(start + ROWS, n)
        size = (stop - start) * m
        exponents[:size] = 0.0
        for i in range(stop - start):
            row = exponents[i * m : (i + 1) * m]
            for a in range(d):
                coordinate = points[start + i, a]
                landmark = landmarks_t[a]
                for j in range(m):
                    gap = coordinate - landmark[j]
                    row[j] += gap * gap
        for q in range(size):
            exponents[q] *= factor
        _exp_into(exponents[:size], flat[start * m : stop * m])


def warm_up() -> None:
    """Compile (or load from the cache) the block for the types the kernel gives it."""
    points = np.zeros((1, 2), np.float32)
    gaussian_block(points, np.zeros((2, 1), np.float32), -0.5, np.empty((1, 1), np.float32))
