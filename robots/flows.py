"""Analytic 2-D flow models, particle advection and the paper's initial particle layouts.

The flows are the three cases of Salam, Edwards & Hsieh (IEEE RA-L 2022): the time-dependent
double gyre, the Bickley jet and a steady single gyre standing in for their tank. Every model is
a frozen dataclass whose defaults are the paper's values, derives its velocity from a stream
function with the incompressible convention u = -dpsi/dy, v = dpsi/dx, and works on whole
(n, 2) arrays at once so that tens of thousands of particles can be advected together.
Over 600 lines: the flows, their registry and the layouts are one table that scenarios,
benchmarks and tests read; split per flow, the registry would import them all anyway.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp
from threadpoolctl import threadpool_limits

__all__ = [
    "BICKLEY_GRID_SHAPE",
    "DOUBLE_GYRE_PARTICLES",
    "FLOWS",
    "FLOW_NAMES",
    "TANK_PARTICLES",
    "BickleyJet",
    "Bounds",
    "DoubleGyre",
    "Flow",
    "FlowModel",
    "MixedCells",
    "Periods",
    "SingleGyre",
    "advect",
    "as_points",
    "grid_particles",
    "make_flow",
    "model_of",
    "paper_count",
    "paper_particles",
    "step",
    "uniform_particles",
]

Bounds = tuple[tuple[float, float], tuple[float, float]]
"""((xmin, xmax), (ymin, ymax)) of a flow's domain."""

Periods = tuple[float | None, float | None]
"""(period in x or None, period in y or None): which axes wrap around."""

FloatArray = NDArray[np.float64]

DOUBLE_GYRE_PARTICLES: Final = 20_000
"""Particles of the paper's double-gyre case, drawn uniformly over the domain."""

BICKLEY_GRID_SHAPE: Final = (180, 55)
"""(nx, ny) of the Bickley-jet grid: 9,900 particles as the paper, with near-square cells
(0.111 x 0.109 Mm on [0, pi r0] x [-3, 3]); the paper does not give its grid."""

TANK_PARTICLES: Final = 3_591
"""Simulated particles of the paper's tank case, drawn uniformly over the tank."""


def as_points(points: ArrayLike, name: str = "points") -> FloatArray:
    """Return `points` as a float (n, 2) array, or raise ValueError saying what is wrong.

    Every public entry point funnels its positions through here so that a transposed array or
    a NaN is reported where it enters instead of surfacing as a silent broadcast or a stalled
    integrator.
    """
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contain non-finite values (NaN or inf)")
    return array


def _finite_time(t: float, name: str = "t") -> float:
    value = float(t)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {t!r}")
    return value


class Flow(ABC):
    """A 2-D velocity field on a rectangular domain, possibly periodic along some axes.

    Subclasses implement `_velocity_xy` and `_stream_xy` on separate coordinate arrays (the
    form the integrator uses, without copies or checks); the public methods add validation.
    """

    @property
    @abstractmethod
    def bounds(self) -> Bounds:
        """((xmin, xmax), (ymin, ymax)) of the domain."""

    @property
    def period(self) -> Periods:
        """(period_x, period_y); None marks an axis that does not wrap."""
        return (None, None)

    @abstractmethod
    def _velocity_xy(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        """Velocity components (u, v) at coordinates x, y (same shape) and time t."""

    @abstractmethod
    def _stream_xy(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        """Stream function psi at coordinates x, y and time t."""

    def velocity(self, points: ArrayLike, t: float) -> FloatArray:
        """Velocities (n, 2) at `points` (n, 2) and time `t`."""
        xy = as_points(points)
        u, v = self._velocity_xy(xy[:, 0], xy[:, 1], _finite_time(t))
        return np.stack((u, v), axis=-1)

    def stream_function(self, points: ArrayLike, t: float) -> FloatArray:
        """Stream function (n,) at `points` (n, 2) and time `t`, for plots and checks."""
        xy = as_points(points)
        return self._stream_xy(xy[:, 0], xy[:, 1], _finite_time(t))

    def wrap(self, points: ArrayLike) -> FloatArray:
        """Points with periodic coordinates mapped into [min, min + period); others unchanged."""
        return self._wrap_in_place(as_points(points).copy())

    def _wrap_in_place(self, positions: FloatArray) -> FloatArray:
        """Wrap the periodic coordinates of a (..., 2) array in place and return it."""
        for axis, period in enumerate(self.period):
            if period is not None:
                low = self.bounds[axis][0]
                offset = np.mod(positions[..., axis] - low, period)
                # np.mod of a tiny negative number can round to exactly `period`.
                offset[offset >= period] = 0.0
                positions[..., axis] = low + offset
        return positions


@dataclass(frozen=True)
class DoubleGyre(Flow):
    """The time-dependent double gyre of Shadden et al. (2005) on [0, 2] x [0, 1].

    psi = A sin(pi f(x, t)) sin(pi y), f = a(t) x^2 + (1 - 2 a(t)) x, a(t) = eps sin(omega t).
    The separatrix between the two counter-rotating gyres sways about x = 1 with period
    2 pi / omega; the walls of the box are streamlines, so no particle leaves it.

    The paper also lists "alpha 0.25" without defining it, and no public code found gives it
    a meaning. The Hsieh lab's own (steady) double-gyre code has a dissipation term -mu (x, y);
    it is offered here as `damping` and defaults to 0, the standard area-preserving model. It
    is not the paper's alpha: a damping of 0.25 contracts 20,000 uniform particles onto ~3% of
    the box by t = 20 (measured), while the paper's figures show the box evenly filled.
    """

    amplitude: float = 0.25
    epsilon: float = 0.25
    omega: float = 2.0 * math.pi
    damping: float = 0.0

    def __post_init__(self) -> None:
        _require_finite(self, ("amplitude", "epsilon", "omega", "damping"))

    @property
    def bounds(self) -> Bounds:
        return ((0.0, 2.0), (0.0, 1.0))

    def _forcing(self, t: float) -> float:
        return self.epsilon * math.sin(self.omega * t)

    def _stream_xy(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        a = self._forcing(t)
        f = a * x * x + (1.0 - 2.0 * a) * x
        return self.amplitude * np.sin(np.pi * f) * np.sin(np.pi * y)

    def _velocity_xy(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        a = self._forcing(t)
        b = 1.0 - 2.0 * a
        pi_f = np.pi * ((a * x + b) * x)
        pi_y = np.pi * y
        scale = np.pi * self.amplitude
        u = -scale * np.sin(pi_f) * np.cos(pi_y)
        v = scale * np.cos(pi_f) * np.sin(pi_y) * (2.0 * a * x + b)
        if self.damping:
            u = u - self.damping * x
            v = v - self.damping * y
        return u, v


@dataclass(frozen=True)
class BickleyJet(Flow):
    """The Bickley jet of Rypina et al. (2007): a meandering zonal jet between vortex rows.

    psi = -U0 L0 tanh(y / L0) + U0 L0 sech^2(y / L0) sum_n eps_n cos(k_n (x - c_n t)),
    k_n = 2 n / r0, lengths in Mm and time in days (U0 in Mm/day). The paper prints the
    velocity as (dpsi/dx, dpsi/dy), which is not divergence-free; this uses the standard
    (-dpsi/dy, dpsi/dx). Wave amplitudes and speeds are the paper's (deeptime's simulator
    uses eps_2 = 0.15 and slightly different c_2, c_3). x is periodic with period pi r0, a
    whole number of wavelengths of every mode; y is open (the jet does not confine particles to
    [-3, 3], it only makes crossing slow), so `bounds` in y is just the seeding band.
    """

    u0: float = 5.4138
    l0: float = 1.77
    r0: float = 6.371
    wave_speed_ratios: tuple[float, float, float] = (0.1446, 0.2053, 0.4561)
    wave_amplitudes: tuple[float, float, float] = (0.075, 0.4, 0.3)
    y_half_width: float = 3.0

    def __post_init__(self) -> None:
        _require_finite(self, ("u0", "l0", "r0", "y_half_width"))
        if self.l0 <= 0 or self.r0 <= 0 or self.y_half_width <= 0:
            raise ValueError("l0, r0 and y_half_width must be positive")
        if len(self.wave_speed_ratios) != len(self.wave_amplitudes):
            raise ValueError(
                "wave_speed_ratios and wave_amplitudes must have the same length, got "
                f"{len(self.wave_speed_ratios)} and {len(self.wave_amplitudes)}"
            )
        if not all(map(math.isfinite, (*self.wave_speed_ratios, *self.wave_amplitudes))):
            raise ValueError("wave_speed_ratios and wave_amplitudes must be finite")

    @property
    def x_period(self) -> float:
        """pi r0 (~20.015 Mm): the x-length after which every wave mode repeats."""
        return math.pi * self.r0

    @property
    def bounds(self) -> Bounds:
        return ((0.0, self.x_period), (-self.y_half_width, self.y_half_width))

    @property
    def period(self) -> Periods:
        return (self.x_period, None)

    @property
    def wavenumbers(self) -> FloatArray:
        """k_n = 2 n / r0 for n = 1, 2, ..."""
        return 2.0 * np.arange(1, len(self.wave_amplitudes) + 1) / self.r0

    @property
    def wave_speeds(self) -> FloatArray:
        """c_n in Mm/day (the ratios times U0)."""
        return np.asarray(self.wave_speed_ratios) * self.u0

    def _phases(self, x: FloatArray, t: float) -> FloatArray:
        """k_n (x - c_n t), shape (modes, *x.shape)."""
        k = self.wavenumbers.reshape((-1,) + (1,) * x.ndim)
        ct = (self.wave_speeds * t).reshape(k.shape)
        return k * (x[np.newaxis] - ct)

    def _stream_xy(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        eta = y / self.l0
        sech2 = 1.0 / np.cosh(eta) ** 2
        eps = np.asarray(self.wave_amplitudes).reshape((-1,) + (1,) * x.ndim)
        waves = np.sum(eps * np.cos(self._phases(x, t)), axis=0)
        return self.u0 * self.l0 * (-np.tanh(eta) + sech2 * waves)

    def _velocity_xy(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        eta = y / self.l0
        tanh = np.tanh(eta)
        sech2 = 1.0 - tanh * tanh
        cos_sum, k_sin_sum = self._wave_sums(x, t)
        u = self.u0 * sech2 * (1.0 + 2.0 * tanh * cos_sum)
        v = -self.u0 * self.l0 * sech2 * k_sin_sum
        return u, v

    def _wave_sums(self, x: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        """sum_n eps_n cos(k_n (x - c_n t)) and sum_n eps_n k_n sin(k_n (x - c_n t)).

        k_n = n k_1, so the harmonics of k_1 x follow from one sine and one cosine by the
        angle-addition recurrence; this makes the jet about 2x cheaper to evaluate than one
        sine and cosine per mode.
        """
        base = (2.0 / self.r0) * x
        cos_base, sin_base = np.cos(base), np.sin(base)
        cos_n, sin_n = cos_base, sin_base
        cos_sum = np.zeros_like(x)
        k_sin_sum = np.zeros_like(x)
        for mode, (eps, k, c) in enumerate(
            zip(self.wave_amplitudes, self.wavenumbers, self.wave_speeds, strict=True)
        ):
            if mode > 0:
                cos_n, sin_n = (
                    cos_n * cos_base - sin_n * sin_base,
                    sin_n * cos_base + cos_n * sin_base,
                )
            lag = k * c * t
            cos_lag, sin_lag = math.cos(lag), math.sin(lag)
            cos_sum += eps * (cos_n * cos_lag + sin_n * sin_lag)
            k_sin_sum += (eps * k) * (sin_n * cos_lag - cos_n * sin_lag)
        return cos_sum, k_sin_sum


@dataclass(frozen=True)
class SingleGyre(Flow):
    """A steady single gyre filling a rectangular tank, the model of the paper's testbed.

    psi = A sin(pi X / Lx) sin(pi Y / Ly) on [0, Lx] x [0, Ly] (metres, m/s); it circulates
    clockwise for A > 0 with speed zero at the centre and A pi / Ly at the middle of the long
    walls (0.25 m/s for the defaults, above the boat's 0.2 m/s, so a flow-unaware boat is
    pushed off course). The walls are streamlines.

    A "noisy model" of the tank (what the simulated particles see) differs from the true one by
    `relative_amplitude_error` (A becomes A (1 + error)) and `centre_shift` (metres). The shift
    warps each coordinate by a monotone quadratic X = x + beta x (Lx - x) / Lx that keeps the
    walls fixed; any psi(X(x), Y(y)) is still an exact stream function, so the warped flow stays
    incompressible with no flow through the walls. Shifts must stay under ~20% of the side
    ((sqrt 2 - 1) / 2) for the warp to remain monotone.

    `damping` > 0 adds a weak linear drag toward the gyre centre, -damping (p - centre), in
    the spirit of the dissipation term -mu (x, y) of the Hsieh lab's gyre code (centred on the
    eye here, so the walls stay inflow-only): particles slowly spiral inward, and the flow is
    then no longer divergence-free (the stream function describes only the rest).
    """

    amplitude: float = 0.24
    length_x: float = 4.5
    length_y: float = 3.0
    relative_amplitude_error: float = 0.0
    centre_shift: tuple[float, float] = (0.0, 0.0)
    damping: float = 0.0

    def __post_init__(self) -> None:
        _require_finite(
            self, ("amplitude", "length_x", "length_y", "relative_amplitude_error", "damping")
        )
        if self.length_x <= 0 or self.length_y <= 0:
            raise ValueError("length_x and length_y must be positive")
        if len(self.centre_shift) != 2 or not all(map(math.isfinite, self.centre_shift)):
            raise ValueError(f"centre_shift must be two finite numbers, got {self.centre_shift}")
        for shift, length, axis in zip(
            self.centre_shift, (self.length_x, self.length_y), "xy", strict=True
        ):
            if abs(_warp_coefficient(shift, length)) >= 1.0:
                raise ValueError(
                    f"centre_shift in {axis} ({shift} m) is too large for a side of {length} m;"
                    f" keep it under {_MAX_SHIFT_FRACTION * length:.3f} m"
                )

    @property
    def bounds(self) -> Bounds:
        return ((0.0, self.length_x), (0.0, self.length_y))

    @property
    def centre(self) -> tuple[float, float]:
        """Where the gyre's eye is (the tank centre plus `centre_shift`)."""
        return (
            0.5 * self.length_x + self.centre_shift[0],
            0.5 * self.length_y + self.centre_shift[1],
        )

    @property
    def effective_amplitude(self) -> float:
        return self.amplitude * (1.0 + self.relative_amplitude_error)

    @property
    def peak_speed(self) -> float:
        """A pi / min(Lx, Ly), A including the amplitude error: the largest speed (at the
        middle of the long walls), exact without centre shift or damping."""
        return self.effective_amplitude * math.pi / min(self.length_x, self.length_y)

    def perturbed(
        self,
        rng: np.random.Generator,
        *,
        amplitude_sd: float = 0.1,
        centre_sd: float = 0.1,
    ) -> SingleGyre:
        """A noisy model of this gyre: relative amplitude error ~ N(0, amplitude_sd) and a centre
        shift ~ N(0, centre_sd) metres per axis, clipped to what the warp allows."""
        shift = rng.normal(0.0, centre_sd, size=2)
        limits = 0.99 * _MAX_SHIFT_FRACTION * np.array([self.length_x, self.length_y])
        shift = np.clip(np.asarray(self.centre_shift) + shift, -limits, limits)
        return dataclasses.replace(
            self,
            relative_amplitude_error=float(rng.normal(0.0, amplitude_sd)),
            centre_shift=(float(shift[0]), float(shift[1])),
        )

    def _warp(
        self, values: FloatArray, shift: float, length: float
    ) -> tuple[FloatArray, FloatArray]:
        """Warped coordinate and its derivative."""
        beta = _warp_coefficient(shift, length)
        if beta == 0.0:
            return values, np.ones_like(values)
        warped = values + beta * values * (length - values) / length
        slope = 1.0 + beta * (length - 2.0 * values) / length
        return warped, slope

    def _stream_xy(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        wx, _ = self._warp(x, self.centre_shift[0], self.length_x)
        wy, _ = self._warp(y, self.centre_shift[1], self.length_y)
        return (
            self.effective_amplitude
            * np.sin(np.pi * wx / self.length_x)
            * np.sin(np.pi * wy / self.length_y)
        )

    def _velocity_xy(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        wx, slope_x = self._warp(x, self.centre_shift[0], self.length_x)
        wy, slope_y = self._warp(y, self.centre_shift[1], self.length_y)
        phase_x = np.pi * wx / self.length_x
        phase_y = np.pi * wy / self.length_y
        amplitude = self.effective_amplitude
        u = -amplitude * np.pi / self.length_y * np.sin(phase_x) * np.cos(phase_y) * slope_y
        v = amplitude * np.pi / self.length_x * np.cos(phase_x) * np.sin(phase_y) * slope_x
        if self.damping:
            centre_x, centre_y = self.centre
            u = u - self.damping * (x - centre_x)
            v = v - self.damping * (y - centre_y)
        return u, v


_MAX_SHIFT_FRACTION: Final = (math.sqrt(2.0) - 1.0) / 2.0


@dataclass(frozen=True)
class MixedCells(Flow):
    """``cells`` sealed cells in a row, each stirred inside: a flow whose number of coherent
    sets is known by construction (``cells``), for testing how a set count is chosen.

    psi = sin(pi x) sin(pi y) [A + B (sin(omega t) sin(2 pi x) + cos(omega t) sin(2 pi y))]
    on [0, cells] x [0, 1]. psi vanishes wherever x or y is an integer, at every time, so the
    cell walls x = 1, ..., cells - 1 are streamlines: no particle ever crosses one, and each
    cell is exactly invariant (a perfectly coherent set). Inside a cell the stirring term
    pushes the vortex's eye round the cell once per period 2 pi / omega, which breaks the
    closed streamlines of the steady cell (each of whose rings would be an invariant set of
    its own: the reason a steady cellular flow has no one right count) and mixes the cell's
    interior: over t = 0..20 the correlation of a particle's ring |sin(pi x) sin(pi y)| at the
    start and the end falls to 0.14 (above 0.99 with B = 0; tests/robots/test_flows.py), so
    no part of a cell stays apart from the rest of it. ``cells`` is then the one count at
    which every set is coherent and none could be split into coherent parts.

    Unlike the double gyre no separatrix moves, so no mixing background lies between the
    cells: the answer is ``cells``, not ``cells + 1``. Not in the registry (FLOWS): it is a
    test flow, not a world a scenario simulates.
    """

    cells: int = 4
    amplitude: float = 0.25
    stirring: float = 0.25
    omega: float = math.pi

    def __post_init__(self) -> None:
        _require_finite(self, ("amplitude", "stirring", "omega"))
        if isinstance(self.cells, bool) or not isinstance(self.cells, int) or self.cells < 1:
            raise ValueError(f"cells must be a positive integer, got {self.cells!r}")

    @property
    def bounds(self) -> Bounds:
        return ((0.0, float(self.cells)), (0.0, 1.0))

    def _stream_xy(self, x: FloatArray, y: FloatArray, t: float) -> FloatArray:
        base = np.sin(np.pi * x) * np.sin(np.pi * y)
        stir = math.sin(self.omega * t) * np.sin(2.0 * np.pi * x) + math.cos(
            self.omega * t
        ) * np.sin(2.0 * np.pi * y)
        return base * (self.amplitude + self.stirring * stir)

    def _velocity_xy(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        sx, cx = np.sin(np.pi * x), np.cos(np.pi * x)
        sy, cy = np.sin(np.pi * y), np.cos(np.pi * y)
        s, c = math.sin(self.omega * t), math.cos(self.omega * t)
        # psi = sx sy (A + B s sin 2 pi x + B c sin 2 pi y), sin 2 pi z = 2 sin pi z cos pi z
        amp, stir = self.amplitude, self.stirring
        inner = amp + stir * (2.0 * s * sx * cx + 2.0 * c * sy * cy)
        d_inner_dx = stir * s * 2.0 * np.pi * np.cos(2.0 * np.pi * x)
        d_inner_dy = stir * c * 2.0 * np.pi * np.cos(2.0 * np.pi * y)
        base = sx * sy
        dpsi_dx = np.pi * cx * sy * inner + base * d_inner_dx
        dpsi_dy = np.pi * sx * cy * inner + base * d_inner_dy
        return -dpsi_dy, dpsi_dx


def _warp_coefficient(shift: float, length: float) -> float:
    """beta such that X(L/2 + shift) = L/2 for X = x + beta x (L - x) / L."""
    if shift == 0.0:
        return 0.0
    half = 0.5 * length
    denominator = half * half - shift * shift
    if denominator <= 0.0:
        return math.inf
    return -shift * length / denominator


def _require_finite(instance: object, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(instance, name)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")


def advect(
    flow: Flow,
    x0: ArrayLike,
    times: ArrayLike,
    *,
    rtol: float = 1e-6,
    atol: float = 1e-8,
) -> FloatArray:
    """Positions (len(times), n, 2) of particles starting at `x0` (n, 2) at `times[0]`.

    All particles form one ODE system integrated by scipy's RK45 (the paper's integrator)
    with dense output at `times` (strictly monotonic, so backward advection works too).
    BLAS runs single-threaded here: RK45's stage sums are tiny matrix products whose BLAS
    threads thrash on 2 cores when another process is busy.
    Periodic axes are integrated unwrapped, so a particle crossing the seam follows a
    smooth path, and only the output is wrapped.
    """
    # Wrapping the start is harmless (the velocity is periodic) and makes the result exactly
    # independent of which copy of the domain a particle starts in.
    start = flow.wrap(as_points(x0, "x0"))
    t_eval = np.asarray(times, dtype=np.float64)
    if t_eval.ndim != 1 or t_eval.size == 0:
        raise ValueError(f"times must be a non-empty 1-D array, got shape {t_eval.shape}")
    if not np.all(np.isfinite(t_eval)):
        raise ValueError("times contain non-finite values (NaN or inf)")
    increments = np.diff(t_eval)
    if increments.size and not (np.all(increments > 0) or np.all(increments < 0)):
        raise ValueError("times must be strictly increasing or strictly decreasing")
    if not (rtol > 0 and atol > 0):
        raise ValueError(f"rtol and atol must be positive, got rtol={rtol}, atol={atol}")
    n = start.shape[0]
    if t_eval.size == 1 or n == 0:
        return np.broadcast_to(start, (t_eval.size, n, 2)).copy()

    def rhs(t: float, state: FloatArray) -> FloatArray:
        x, y = state[:n], state[n:]
        u, v = flow._velocity_xy(x, y, t)
        return np.concatenate([u, v])

    with threadpool_limits(1, user_api="blas"):
        solution = solve_ivp(
            rhs,
            (t_eval[0], t_eval[-1]),
            np.concatenate([start[:, 0], start[:, 1]]),
            method="RK45",
            t_eval=t_eval,
            rtol=rtol,
            atol=atol,
        )
    if not solution.success:
        raise RuntimeError(f"particle integration failed: {solution.message}")
    out = np.stack([solution.y[:n].T, solution.y[n:].T], axis=2)
    return flow._wrap_in_place(out)


def step(flow: Flow, points: ArrayLike, t: float, dt: float) -> FloatArray:
    """One classical RK4 step of size `dt` from time `t`, wrapped: cheap real-time advection.

    Meant for a simulated world that moves particles (or drifting boats) tick by tick; its
    error per unit time is O(dt^4), so keep dt well below the flow's time scale.
    """
    xy = as_points(points)
    t = _finite_time(t)
    dt = _finite_time(dt, "dt")
    x, y = xy[:, 0], xy[:, 1]
    half = 0.5 * dt
    u1, v1 = flow._velocity_xy(x, y, t)
    u2, v2 = flow._velocity_xy(x + half * u1, y + half * v1, t + half)
    u3, v3 = flow._velocity_xy(x + half * u2, y + half * v2, t + half)
    u4, v4 = flow._velocity_xy(x + dt * u3, y + dt * v3, t + dt)
    sixth = dt / 6.0
    moved = np.stack(
        (
            x + sixth * (u1 + 2.0 * (u2 + u3) + u4),
            y + sixth * (v1 + 2.0 * (v2 + v3) + v4),
        ),
        axis=-1,
    )
    return flow._wrap_in_place(moved)


def uniform_particles(flow: Flow, n: int, rng: np.random.Generator) -> FloatArray:
    """`n` positions (n, 2) drawn uniformly over the flow's domain with the caller's `rng`."""
    count = _count(n, "n")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    (xmin, xmax), (ymin, ymax) = flow.bounds
    return np.stack(
        (rng.uniform(xmin, xmax, size=count), rng.uniform(ymin, ymax, size=count)), axis=-1
    )


def grid_particles(flow: Flow, nx: int, ny: int) -> FloatArray:
    """Cell centres (nx * ny, 2) of a regular nx x ny grid over the domain, x varying fastest.

    Cell centres (not nodes) keep particles off the walls and off the seam of a periodic axis,
    where the two ends would otherwise coincide.
    """
    nx = _count(nx, "nx")
    ny = _count(ny, "ny")
    (xmin, xmax), (ymin, ymax) = flow.bounds
    xs = xmin + (np.arange(nx) + 0.5) * ((xmax - xmin) / nx)
    ys = ymin + (np.arange(ny) + 0.5) * ((ymax - ymin) / ny)
    grid_x, grid_y = np.meshgrid(xs, ys)
    return np.stack((grid_x.ravel(), grid_y.ravel()), axis=-1)


def paper_particles(flow: Flow, rng: np.random.Generator) -> FloatArray:
    """The paper's initial layout for this kind of flow: 20,000 uniform (double gyre), a
    9,900-point grid (Bickley jet, `BICKLEY_GRID_SHAPE`) or 3,591 uniform (tank gyre)."""
    model = model_of(flow)
    if model.paper_grid is not None:
        return grid_particles(flow, *model.paper_grid)
    return uniform_particles(flow, model.paper_particles, rng)


# --------------------------------------------------------------------------------------
# The registry: every name a command line, a scenario or a benchmark may give a flow.


@dataclass(frozen=True)
class FlowModel:
    """A named flow model: how to make it, and the paper's particle layout for it."""

    name: str
    make: type[Flow]
    summary: str
    paper_particles: int
    paper_grid: tuple[int, int] | None = None  # the layout is this grid, not uniform


FLOWS: dict[str, FlowModel] = {
    model.name: model
    for model in (
        FlowModel("double_gyre", DoubleGyre, "the paper's time-dependent double gyre",
                  DOUBLE_GYRE_PARTICLES),
        FlowModel("bickley_jet", BickleyJet, "the paper's Bickley jet (x wraps)",
                  BICKLEY_GRID_SHAPE[0] * BICKLEY_GRID_SHAPE[1], BICKLEY_GRID_SHAPE),
        FlowModel("tank", SingleGyre, "a steady single gyre standing in for the paper's tank",
                  TANK_PARTICLES),
    )
}  # fmt: skip
FLOW_NAMES = tuple(FLOWS)


def make_flow(name: str) -> Flow:
    """The flow model called ``name`` (one of FLOW_NAMES), with its default parameters."""
    if name not in FLOWS:
        raise ValueError(f"unknown flow {name!r}; known: {', '.join(FLOW_NAMES)}")
    return FLOWS[name].make()


def model_of(flow: Flow) -> FlowModel:
    """The registry entry of a flow instance (a noisy tank model is still the tank)."""
    for model in FLOWS.values():
        if isinstance(flow, model.make):
            return model
    raise TypeError(f"no registered flow model for {type(flow).__name__}")


def paper_count(flow: Flow) -> int:
    """How many particles the paper's layout of this flow has."""
    return model_of(flow).paper_particles


def _count(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)
