"""Checks of the analytic flows, the particle integrator and the initial layouts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from robots.flows import (
    BICKLEY_GRID_SHAPE,
    BickleyJet,
    DoubleGyre,
    Flow,
    MixedCells,
    SingleGyre,
    advect,
    grid_particles,
    paper_particles,
    step,
    uniform_particles,
)

FLOWS = {
    "double_gyre": DoubleGyre(),
    "bickley_jet": BickleyJet(),
    "single_gyre": SingleGyre(),
    "noisy_single_gyre": SingleGyre(relative_amplitude_error=0.1, centre_shift=(0.4, -0.3)),
    "mixed_cells": MixedCells(cells=3),
}
TIMES = (0.0, 0.13, 0.6, 7.3)


@pytest.fixture(params=sorted(FLOWS), ids=sorted(FLOWS))
def flow(request: pytest.FixtureRequest) -> Flow:
    return FLOWS[request.param]


def interior_points(flow: Flow, n: int = 200, seed: int = 0) -> np.ndarray:
    """Uniform points kept 5% away from the walls, where central differences stay inside."""
    (xmin, xmax), (ymin, ymax) = flow.bounds
    rng = np.random.default_rng(seed)
    dx, dy = 0.05 * (xmax - xmin), 0.05 * (ymax - ymin)
    return np.stack(
        (rng.uniform(xmin + dx, xmax - dx, n), rng.uniform(ymin + dy, ymax - dy, n)), axis=-1
    )


def speed_scale(flow: Flow, points: np.ndarray, t: float) -> float:
    return float(np.max(np.abs(flow.velocity(points, t))))


def rk4_reference(flow: Flow, x0: np.ndarray, t0: float, t1: float, n_steps: int) -> np.ndarray:
    """Fine fixed-step classical RK4 through the public velocity, unwrapped."""
    p = np.array(x0, dtype=float)
    dt = (t1 - t0) / n_steps
    for i in range(n_steps):
        t = t0 + i * dt
        k1 = flow.velocity(p, t)
        k2 = flow.velocity(p + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = flow.velocity(p + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = flow.velocity(p + dt * k3, t + dt)
        p = p + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return p


def periodic_difference(flow: Flow, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b with differences along periodic axes taken modulo the period."""
    d = np.asarray(a, dtype=float) - b
    for axis, period in enumerate(flow.period):
        if period is not None:
            d[..., axis] = (d[..., axis] + 0.5 * period) % period - 0.5 * period
    return d


# --- the velocity fields ------------------------------------------------------------------


@pytest.mark.parametrize("t", TIMES)
def test_velocity_is_divergence_free(flow: Flow, t: float) -> None:
    p = interior_points(flow)
    h = 1e-4 * max(hi - lo for lo, hi in flow.bounds)
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    du_dx = (flow.velocity(p + ex, t)[:, 0] - flow.velocity(p - ex, t)[:, 0]) / (2 * h)
    dv_dy = (flow.velocity(p + ey, t)[:, 1] - flow.velocity(p - ey, t)[:, 1]) / (2 * h)
    gradient_scale = np.max(np.abs(du_dx)) + np.max(np.abs(dv_dy))
    assert np.max(np.abs(du_dx + dv_dy)) < 1e-6 * gradient_scale


@pytest.mark.parametrize("t", TIMES)
def test_velocity_is_the_perpendicular_gradient_of_the_stream_function(
    flow: Flow, t: float
) -> None:
    p = interior_points(flow)
    h = 1e-5 * max(hi - lo for lo, hi in flow.bounds)
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    dpsi_dx = (flow.stream_function(p + ex, t) - flow.stream_function(p - ex, t)) / (2 * h)
    dpsi_dy = (flow.stream_function(p + ey, t) - flow.stream_function(p - ey, t)) / (2 * h)
    expected = np.stack((-dpsi_dy, dpsi_dx), axis=-1)
    np.testing.assert_allclose(
        flow.velocity(p, t), expected, atol=1e-6 * speed_scale(flow, p, t), rtol=0
    )


@pytest.mark.parametrize("t", TIMES)
def test_double_gyre_has_no_flow_through_its_walls(t: float) -> None:
    flow = DoubleGyre()
    s = np.linspace(0.0, 1.0, 51)
    left, right = np.stack((0 * s, s), -1), np.stack((0 * s + 2.0, s), -1)
    bottom, top = np.stack((2 * s, 0 * s), -1), np.stack((2 * s, 0 * s + 1.0), -1)
    for wall, normal_axis in ((left, 0), (right, 0), (bottom, 1), (top, 1)):
        assert np.max(np.abs(flow.velocity(wall, t)[:, normal_axis])) < 1e-14


def test_shifted_single_gyre_keeps_impermeable_walls_and_moves_its_eye() -> None:
    flow = SingleGyre(centre_shift=(0.5, -0.4))
    s = np.linspace(0.0, 1.0, 51)
    lx, ly = flow.length_x, flow.length_y
    for wall, normal_axis in (
        (np.stack((0 * s, ly * s), -1), 0),
        (np.stack((0 * s + lx, ly * s), -1), 0),
        (np.stack((lx * s, 0 * s), -1), 1),
        (np.stack((lx * s, 0 * s + ly), -1), 1),
    ):
        assert np.max(np.abs(flow.velocity(wall, 0.0)[:, normal_axis])) < 1e-14
    assert flow.centre == pytest.approx((2.75, 1.1))
    assert np.max(np.abs(flow.velocity(np.array([flow.centre]), 0.0))) < 1e-14


@pytest.mark.parametrize("t", TIMES)
def test_mixed_cells_walls_are_streamlines_at_every_time(t: float) -> None:
    flow = MixedCells(cells=4)
    s = np.linspace(0.0, 1.0, 41)
    for wall in (0.0, 1.0, 2.0, 3.0, 4.0):  # the cell walls and the ends: no normal flow
        u = flow.velocity(np.stack((np.full_like(s, wall), s), axis=-1), t)[:, 0]
        assert np.abs(u).max() < 1e-12
    for wall in (0.0, 1.0):
        v = flow.velocity(np.stack((4.0 * s, np.full_like(s, wall)), axis=-1), t)[:, 1]
        assert np.abs(v).max() < 1e-12


def test_mixed_cells_keep_every_particle_in_its_cell_and_mix_inside_it() -> None:
    flow = MixedCells(cells=3)
    x0 = uniform_particles(flow, 6000, np.random.default_rng(1))
    end = advect(flow, x0, np.array([0.0, 20.0]))[-1]
    assert np.array_equal(np.floor(x0[:, 0]), np.floor(end[:, 0]))

    # Mixed inside: in a steady cell every ring |sin(pi x) sin(pi y)| = c is invariant; the
    # stirring breaks them, so where a particle ends up on that scale forgets where it began.
    def ring(p):
        return np.abs(np.sin(np.pi * p[:, 0]) * np.sin(np.pi * p[:, 1]))

    steady = advect(dataclasses.replace(flow, stirring=0.0), x0, np.array([0.0, 20.0]))[-1]
    assert np.corrcoef(ring(x0), ring(steady))[0, 1] > 0.99
    assert abs(np.corrcoef(ring(x0), ring(end))[0, 1]) < 0.2


def test_mixed_cells_refuse_a_bad_count() -> None:
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="cells must be a positive integer"):
            MixedCells(cells=bad)  # type: ignore[arg-type]
    assert MixedCells(cells=5).bounds == ((0.0, 5.0), (0.0, 1.0))


def test_single_gyre_peak_speed_is_a_pi_over_ly() -> None:
    flow = SingleGyre()
    expected = flow.amplitude * math.pi / flow.length_y
    assert expected == pytest.approx(0.2513, abs=1e-4)
    assert flow.peak_speed == pytest.approx(expected)
    xs, ys = np.meshgrid(np.linspace(0, flow.length_x, 181), np.linspace(0, flow.length_y, 121))
    speeds = np.linalg.norm(flow.velocity(np.stack((xs.ravel(), ys.ravel()), -1), 0.0), axis=1)
    assert speeds.max() == pytest.approx(expected, rel=1e-12)
    # Largest at the middle of the long walls, zero in the eye; clockwise for A > 0.
    bottom_middle = flow.velocity(np.array([[flow.length_x / 2, 0.0]]), 0.0)[0]
    assert bottom_middle == pytest.approx([-expected, 0.0])
    assert np.linalg.norm(flow.velocity(np.array([flow.centre]), 0.0)) < 1e-15


def test_single_gyre_is_steady_and_scales_with_the_amplitude_error() -> None:
    p = interior_points(SingleGyre())
    base = SingleGyre().velocity(p, 0.0)
    np.testing.assert_array_equal(SingleGyre().velocity(p, 123.0), base)
    np.testing.assert_allclose(
        SingleGyre(relative_amplitude_error=-0.2).velocity(p, 0.0), 0.8 * base, rtol=1e-12
    )


def test_single_gyre_damping_pulls_towards_the_eye() -> None:
    damped, plain = SingleGyre(damping=0.01), SingleGyre()
    p = interior_points(plain)
    extra = damped.velocity(p, 0.0) - plain.velocity(p, 0.0)
    np.testing.assert_allclose(extra, -0.01 * (p - np.array(plain.centre)), atol=1e-15)


def test_perturbed_single_gyre_is_reproducible_and_valid() -> None:
    flow = SingleGyre()
    a = flow.perturbed(np.random.default_rng(7), amplitude_sd=0.1, centre_sd=0.2)
    b = flow.perturbed(np.random.default_rng(7), amplitude_sd=0.1, centre_sd=0.2)
    assert a == b
    assert a != flow
    assert a.amplitude == flow.amplitude
    huge = flow.perturbed(np.random.default_rng(1), centre_sd=50.0)
    assert abs(huge.centre_shift[0]) < 0.21 * flow.length_x


def test_single_gyre_rejects_a_shift_that_would_fold_the_warp() -> None:
    with pytest.raises(ValueError, match="centre_shift in x"):
        SingleGyre(centre_shift=(1.0, 0.0))
    SingleGyre(centre_shift=(0.9, 0.6))


@pytest.mark.parametrize("t", TIMES)
def test_bickley_jet_is_periodic_in_x(t: float) -> None:
    flow = BickleyJet()
    period = flow.period[0]
    assert period == pytest.approx(math.pi * 6.371)
    p = interior_points(flow)
    shifted = p + np.array([period, 0.0])
    np.testing.assert_allclose(flow.velocity(shifted, t), flow.velocity(p, t), atol=1e-12)
    np.testing.assert_allclose(
        flow.stream_function(shifted, t), flow.stream_function(p, t), atol=1e-11
    )


def test_bickley_jet_defaults_are_the_papers() -> None:
    flow = BickleyJet()
    np.testing.assert_allclose(flow.wave_speeds, np.array([0.1446, 0.2053, 0.4561]) * 5.4138)
    assert flow.wave_amplitudes == (0.075, 0.4, 0.3)
    np.testing.assert_allclose(flow.wavenumbers, np.array([2, 4, 6]) / 6.371)
    # Every mode fits a whole number of wavelengths into the period.
    cycles = flow.period[0] * flow.wavenumbers / (2 * math.pi)
    np.testing.assert_allclose(cycles, np.round(cycles), atol=1e-12)
    assert flow.bounds[1] == (-3.0, 3.0)


def test_bickley_jet_matches_deeptime_with_deeptimes_parameters() -> None:
    deeptime_data = pytest.importorskip("deeptime.data")
    reference = deeptime_data.BickleyJet(h=1e-3, n_steps=1)
    flow = BickleyJet(
        wave_speed_ratios=tuple(np.asarray(reference.c) / reference.U0),
        wave_amplitudes=tuple(reference.eps),
    )
    p = interior_points(flow, n=20)
    for t in (0.0, 1.7):
        expected = np.array([reference._impl.rhs(t, q).ravel() for q in p])
        np.testing.assert_allclose(flow.velocity(p, t), expected, atol=1e-12)


def test_double_gyre_defaults_are_the_papers_and_standard() -> None:
    flow = DoubleGyre()
    assert (flow.amplitude, flow.epsilon, flow.omega, flow.damping) == (
        0.25,
        0.25,
        2 * math.pi,
        0.0,
    )
    assert flow.bounds == ((0.0, 2.0), (0.0, 1.0))
    assert flow.period == (None, None)
    # At t = 0 the forcing vanishes: two steady gyres, nothing crosses the separatrix x = 1.
    assert flow.velocity(np.array([[0.5, 0.0]]), 0.0)[0] == pytest.approx([-math.pi * 0.25, 0])
    separatrix = np.stack((np.ones(11), np.linspace(0, 1, 11)), axis=-1)
    assert np.max(np.abs(flow.velocity(separatrix, 0.0)[:, 0])) < 1e-15
    # A quarter period later it has moved: flow crosses x = 1.
    assert np.max(np.abs(flow.velocity(separatrix, 0.25)[:, 0])) > 0.1


def test_flows_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        DoubleGyre().amplitude = 1.0  # type: ignore[misc]


# --- wrapping ---------------------------------------------------------------------------------


def test_wrap_maps_periodic_axes_into_the_domain_and_leaves_others() -> None:
    flow = BickleyJet()
    period = flow.period[0]
    p = np.array([[-1e-17, 5.0], [period, -4.0], [-0.5, 0.0], [3 * period + 1.0, 1.0]])
    wrapped = flow.wrap(p)
    np.testing.assert_allclose(wrapped[:, 0], [0.0, 0.0, period - 0.5, 1.0], atol=1e-12)
    assert np.all((wrapped[:, 0] >= 0) & (wrapped[:, 0] < period))
    np.testing.assert_array_equal(wrapped[:, 1], p[:, 1])
    gyre_points = np.array([[-0.1, 2.0], [5.0, 0.5]])
    np.testing.assert_array_equal(DoubleGyre().wrap(gyre_points), gyre_points)


# --- integration ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flow", "t_end"),
    [(DoubleGyre(), 3.0), (BickleyJet(), 4.0), (SingleGyre(centre_shift=(0.3, 0.2)), 20.0)],
    ids=["double_gyre", "bickley_jet", "single_gyre"],
)
def test_advect_agrees_with_a_fine_rk4_reference(flow: Flow, t_end: float) -> None:
    x0 = interior_points(flow, n=8, seed=3)
    times = np.linspace(0.0, t_end, 7)
    tight = advect(flow, x0, times, rtol=1e-10, atol=1e-12)
    default = advect(flow, x0, times)
    reference = rk4_reference(flow, x0, 0.0, t_end, n_steps=4000)
    scale = max(hi - lo for lo, hi in flow.bounds)
    assert np.max(np.abs(periodic_difference(flow, tight[-1], reference))) < 1e-7 * scale
    assert np.max(np.abs(periodic_difference(flow, default[-1], reference))) < 1e-4 * scale
    np.testing.assert_array_equal(tight[0], flow.wrap(x0))


def test_advect_output_shape_and_time_samples() -> None:
    flow = DoubleGyre()
    x0 = interior_points(flow, n=30)
    times = np.linspace(0.0, 2.0, 21)
    whole = advect(flow, x0, times)
    assert whole.shape == (21, 30, 2)
    # Sampling at fewer times does not change where the particles are.
    part = advect(flow, x0, times[::4])
    np.testing.assert_allclose(part, whole[::4], atol=1e-4)
    assert advect(flow, x0, [0.5]).shape == (1, 30, 2)
    assert advect(flow, np.empty((0, 2)), times).shape == (21, 0, 2)


def test_advect_backward_returns_to_the_start() -> None:
    flow = DoubleGyre()
    x0 = interior_points(flow, n=20)
    forward = advect(flow, x0, [0.0, 1.5], rtol=1e-10, atol=1e-12)
    back = advect(flow, forward[-1], [1.5, 0.0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(back[-1], x0, atol=1e-7)


def test_advect_wraps_the_bickley_jet_and_keeps_the_gyre_in_its_box() -> None:
    jet = BickleyJet()
    period = jet.period[0]
    core = np.stack((np.linspace(0.5, 19.5, 12), np.zeros(12)), axis=-1)
    times = np.linspace(0.0, 10.0, 11)
    out = advect(jet, core, times)
    assert np.all((out[..., 0] >= 0.0) & (out[..., 0] < period))
    # The jet core moves at up to U0 = 5.4 Mm/day: in 10 days each has crossed the seam.
    unwrapped = rk4_reference(jet, core, 0.0, 10.0, n_steps=2000)
    assert np.all(unwrapped[:, 0] - core[:, 0] > period)
    assert np.max(np.abs(periodic_difference(jet, out[-1], unwrapped))) < 1e-3
    # Starting a period to the right changes nothing (but rounding in the wrap).
    shifted = advect(jet, core + np.array([period, 0.0]), times)
    np.testing.assert_allclose(periodic_difference(jet, shifted, out), 0.0, atol=1e-9)

    gyre = DoubleGyre()
    inside = advect(gyre, uniform_particles(gyre, 500, np.random.default_rng(2)), times)
    assert np.all((inside[..., 0] >= -1e-9) & (inside[..., 0] <= 2 + 1e-9))
    assert np.all((inside[..., 1] >= -1e-9) & (inside[..., 1] <= 1 + 1e-9))


def test_step_is_one_rk4_step_and_wraps() -> None:
    jet = BickleyJet()
    x0 = np.array([[jet.period[0] - 0.01, 0.0], [3.0, 1.0]])
    moved = step(jet, x0, 0.2, 0.01)
    expected = jet.wrap(rk4_reference(jet, x0, 0.2, 0.21, n_steps=1))
    np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-13)
    assert moved[0, 0] < 1.0  # crossed the seam and came back in at the left

    gyre = DoubleGyre()
    p = interior_points(gyre, n=10)
    walked = p
    for i in range(200):
        walked = step(gyre, walked, i * 0.005, 0.005)
    np.testing.assert_allclose(walked, advect(gyre, p, [0.0, 1.0], rtol=1e-10)[-1], atol=1e-8)


# --- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad", [np.zeros(2), np.zeros((4, 3)), np.zeros((2, 5)), np.zeros((1, 1, 2))]
)
def test_points_of_the_wrong_shape_are_rejected(bad: np.ndarray) -> None:
    flow = DoubleGyre()
    with pytest.raises(ValueError, match=r"must have shape \(n, 2\)"):
        flow.velocity(bad, 0.0)
    with pytest.raises(ValueError, match=r"must have shape \(n, 2\)"):
        flow.stream_function(bad, 0.0)
    with pytest.raises(ValueError, match=r"x0 must have shape \(n, 2\)"):
        advect(flow, bad, [0.0, 1.0])
    with pytest.raises(ValueError, match=r"must have shape \(n, 2\)"):
        step(flow, bad, 0.0, 0.1)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_input_is_rejected(value: float) -> None:
    flow = BickleyJet()
    points = np.array([[1.0, 0.0], [value, 0.5]])
    with pytest.raises(ValueError, match="non-finite"):
        flow.velocity(points, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        flow.wrap(points)
    with pytest.raises(ValueError, match="non-finite"):
        advect(flow, points, [0.0, 1.0])
    with pytest.raises(ValueError, match="t must be finite"):
        flow.velocity(points[:1], value)
    with pytest.raises(ValueError, match="times contain non-finite"):
        advect(flow, points[:1], [0.0, value])
    with pytest.raises(ValueError, match="dt must be finite"):
        step(flow, points[:1], 0.0, value)


def test_bad_times_and_parameters_are_rejected() -> None:
    flow = DoubleGyre()
    x0 = np.array([[0.5, 0.5]])
    with pytest.raises(ValueError, match="strictly increasing or strictly decreasing"):
        advect(flow, x0, [0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="non-empty 1-D"):
        advect(flow, x0, [])
    with pytest.raises(ValueError, match="rtol and atol"):
        advect(flow, x0, [0.0, 1.0], rtol=0.0)
    with pytest.raises(ValueError, match="amplitude must be finite"):
        DoubleGyre(amplitude=math.nan)
    with pytest.raises(ValueError, match="same length"):
        BickleyJet(wave_amplitudes=(0.1, 0.2))


# --- initial layouts --------------------------------------------------------------------------


def test_uniform_particles_fill_the_domain_reproducibly() -> None:
    flow = BickleyJet()
    a = uniform_particles(flow, 1000, np.random.default_rng(5))
    b = uniform_particles(flow, 1000, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (1000, 2)
    (xmin, xmax), (ymin, ymax) = flow.bounds
    assert np.all((a[:, 0] >= xmin) & (a[:, 0] < xmax) & (a[:, 1] >= ymin) & (a[:, 1] < ymax))
    with pytest.raises(TypeError, match="Generator"):
        uniform_particles(flow, 10, 42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="non-negative integer"):
        uniform_particles(flow, -1, np.random.default_rng(0))


def test_grid_particles_are_cell_centres() -> None:
    flow = DoubleGyre()
    grid = grid_particles(flow, 4, 2)
    np.testing.assert_allclose(grid[:4, 0], [0.25, 0.75, 1.25, 1.75])
    np.testing.assert_allclose(grid[:4, 1], 0.25)
    np.testing.assert_allclose(grid[4:, 1], 0.75)
    with pytest.raises(ValueError, match="nx must be"):
        grid_particles(flow, 2.5, 3)  # type: ignore[arg-type]


def test_paper_layouts_have_the_papers_particle_counts() -> None:
    rng = np.random.default_rng(0)
    assert paper_particles(DoubleGyre(), rng).shape == (20_000, 2)
    assert paper_particles(SingleGyre(), rng).shape == (3_591, 2)
    jet = BickleyJet()
    grid = paper_particles(jet, rng)
    assert grid.shape == (9_900, 2) == (math.prod(BICKLEY_GRID_SHAPE), 2)
    # Off the seam: no two grid columns coincide after wrapping.
    assert grid[:, 0].min() > 0 and grid[:, 0].max() < jet.period[0]
