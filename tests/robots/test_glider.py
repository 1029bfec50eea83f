"""The glider without zenoh: it drifts with the flow on the world's clock, reports noisy
fixes, and copes with missed, stale and restarted truths."""

from __future__ import annotations

import argparse
import logging
import math

import numpy as np
import pytest

from robots import flows
from robots.glider import Glider, add_arguments, advance_glider, glider_fix, run
from robots.sensors import sensor_rng
from swarm.wire import schemas

DT = 0.1


def test_advance_glider_is_one_rk4_step_of_the_flow():
    flow = flows.DoubleGyre()
    moved = advance_glider([0.3, 0.4], flow, 1.0, DT)
    assert moved.shape == (2,)
    np.testing.assert_array_equal(moved, flows.step(flow, [[0.3, 0.4]], 1.0, DT)[0])


def test_advance_glider_splits_a_long_step():
    flow = flows.DoubleGyre()
    two = advance_glider([0.3, 0.4], flow, 1.0, 2 * DT, max_step=DT)
    by_hand = flows.step(flow, flows.step(flow, [[0.3, 0.4]], 1.0, DT), 1.0 + DT, DT)[0]
    np.testing.assert_allclose(two, by_hand, rtol=0, atol=1e-15)
    # A gap that is 2 dt up to rounding is two steps, not three.
    almost = advance_glider([0.3, 0.4], flow, 1.0, 2 * DT * (1 + 1e-12), max_step=DT)
    np.testing.assert_allclose(almost, by_hand, atol=1e-12)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (([0.3, 0.4], math.nan, DT), "t and dt must be finite"),
        (([0.3, math.nan], 0.0, DT), "non-finite"),
        (([0.3, 0.4, 0.5], 0.0, DT), "cannot reshape"),
    ],
)
def test_advance_glider_refuses_bad_input(args, message):
    position, t, dt = args
    with pytest.raises(ValueError, match=message):
        advance_glider(position, flows.DoubleGyre(), t, dt)
    with pytest.raises(ValueError, match="max_step must be a positive"):
        advance_glider([0.3, 0.4], flows.DoubleGyre(), 0.0, DT, max_step=0.0)


@pytest.mark.parametrize(
    ("flow", "start"),
    [(flows.DoubleGyre(), (0.5, 0.5)), (flows.SingleGyre(), (1.0, 2.0))],
    ids=["double_gyre", "tank"],
)
def test_a_noise_free_glider_follows_the_flow_like_advect(flow, start):
    glider = Glider("g1", flow, start, np.random.default_rng(0))
    times = DT * np.arange(41)
    fixes = [glider.step(t, k, stamp=0.0) for k, t in enumerate(times)]
    path = flows.advect(flow, [start], times, rtol=1e-10, atol=1e-12)[:, 0]
    positions = np.array([f.position for f in fixes])
    assert np.abs(positions - path).max() < 1e-4
    velocities = np.array([f.velocity for f in fixes])
    expected = np.array([flow.velocity([p], t)[0] for p, t in zip(positions, times, strict=True)])
    np.testing.assert_allclose(velocities, expected, rtol=1e-12)
    assert [f.seq for f in fixes] == list(range(41))
    assert [f.t for f in fixes] == times.tolist()


def test_a_glider_in_the_bickley_jet_wraps_around_in_x():
    flow = flows.BickleyJet()
    glider = Glider("g1", flow, (19.9, 0.0), np.random.default_rng(0))  # in the jet's core
    for k in range(11):
        fix = glider.step(k * 0.05, k)
    assert 0.0 <= fix.position[0] < 5.0  # crossed the seam at x = pi r0 ~ 20.015
    unwrapped = flows.advect(flow, [[19.9, 0.0]], [0.0, 0.5])[-1, 0]
    np.testing.assert_allclose(fix.position, unwrapped, atol=1e-4)


def test_a_missed_truth_costs_no_accuracy():
    flow = flows.DoubleGyre()
    every = Glider("g1", flow, (0.5, 0.5), np.random.default_rng(0))
    gappy = Glider("g2", flow, (0.5, 0.5), np.random.default_rng(0))
    for k in range(21):
        every.step(k * DT, k)
        if k in (0, 1, 2) or k % 5 == 0:  # gappy misses most truths after step 2
            gappy.step(k * DT, k)
    assert gappy.t == every.t
    np.testing.assert_allclose(gappy.position, every.position, atol=1e-12)


def test_the_first_truth_sets_the_glider_clock():
    glider = Glider("g1", flows.DoubleGyre(), (0.5, 0.5), np.random.default_rng(0))
    assert glider.t is None
    fix = glider.step(7.0, 70)
    assert fix.position == (0.5, 0.5) and fix.t == 7.0 and fix.seq == 0
    assert glider.step(7.1, 71).position != (0.5, 0.5)


def test_stale_truths_give_no_fix_and_a_restart_goes_back_to_the_start():
    glider = Glider("g1", flows.DoubleGyre(), (0.5, 0.5), np.random.default_rng(0))
    for k in range(4):
        glider.step(k * DT, k)
    moved = glider.position.copy()
    assert glider.skip_reason(0.3, 3) == "stale"  # a duplicate
    assert glider.step(0.2, 2) is None  # an older truth
    np.testing.assert_array_equal(glider.position, moved)
    fix = glider.step(0.0, 0)  # step 0 again: a new run of the world
    assert fix.position == (0.5, 0.5) and fix.seq == 4 and glider.t == 0.0
    assert glider.step(DT, 1).position == pytest.approx(
        tuple(advance_glider((0.5, 0.5), glider.flow, 0.0, DT))
    )


def test_glider_fix_noise_has_zero_mean_and_the_given_std():
    flow = flows.DoubleGyre()
    rng = np.random.default_rng(3)
    position, t = np.array([0.7, 0.2]), 0.4
    true_velocity = flow.velocity([position], t)[0]
    n, sigma, sigma_v = 5000, 0.02, 0.1
    fixes = [glider_fix("g1", i, t, position, flow, rng, sigma, sigma_v, 0.0) for i in range(n)]
    position_errors = np.array([f.position for f in fixes]) - position
    velocity_errors = np.array([f.velocity for f in fixes]) - true_velocity
    for errors, std in ((position_errors, sigma), (velocity_errors, sigma_v)):
        assert np.abs(errors.mean(axis=0)).max() < 4 * std / math.sqrt(n)
        np.testing.assert_allclose(errors.std(axis=0), std, rtol=0.05)


def test_glider_fix_velocity_noise_defaults_to_the_position_noise():
    flow = flows.DoubleGyre()
    a = glider_fix("g1", 0, 0.0, (0.7, 0.2), flow, np.random.default_rng(4), 0.05, None, 1.0)
    b = glider_fix("g1", 0, 0.0, (0.7, 0.2), flow, np.random.default_rng(4), 0.05, 0.05, 1.0)
    assert a == b
    assert isinstance(a, schemas.GliderFix) and a.stamp == 1.0
    assert schemas.GliderFix.from_bytes(a.to_bytes()) == a
    with pytest.raises(ValueError, match="velocity_noise must be"):
        glider_fix("g1", 0, 0.0, (0.7, 0.2), flow, np.random.default_rng(4), 0.0, -1.0)


def test_gliders_are_reproducible_with_a_seed():
    def path(seed):
        glider = Glider("g1", flows.DoubleGyre(), (0.5, 0.5), sensor_rng("g1", seed), 0.01)
        return [glider.step(k * DT, k, stamp=0.0) for k in range(5)]

    assert path(1) == path(1)
    assert path(1) != path(2)


def test_glider_refuses_bad_settings():
    with pytest.raises(ValueError, match="noise must be"):
        Glider("g1", flows.DoubleGyre(), (0.5, 0.5), np.random.default_rng(0), noise=-1.0)
    with pytest.raises(ValueError, match="forbidden"):
        Glider("g/1", flows.DoubleGyre(), (0.5, 0.5), np.random.default_rng(0))
    with pytest.raises(ValueError, match="non-finite"):
        Glider("g1", flows.DoubleGyre(), (math.inf, 0.5), np.random.default_rng(0))


def test_outside_domain_looks_only_at_non_periodic_axes():
    rng = np.random.default_rng(0)
    assert Glider("g", flows.DoubleGyre(), (2.5, 0.5), rng).outside_domain()
    assert not Glider("g", flows.DoubleGyre(), (1.0, 0.5), rng).outside_domain()
    jet = Glider("g", flows.BickleyJet(), (25.0, 0.0), rng)  # x wraps: inside
    assert not jet.outside_domain() and 0 <= jet.start[0] < flows.BickleyJet().x_period
    assert Glider("g", flows.BickleyJet(), (1.0, 3.5), rng).outside_domain()


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_run_refuses_bad_settings_with_exit_2_before_any_session(caplog):
    args = parse("--id", "g1", "--flow", "tank", "--start", "1", "1", "--noise", "-0.5")
    with caplog.at_level(logging.ERROR):
        assert run(args) == 2
    assert "noise must be a non-negative number" in caplog.text
    defaults = parse("--id", "g1", "--flow", "tank", "--start", "1", "1")
    assert (defaults.noise, defaults.velocity_noise, defaults.seed) == (0.0, None, None)
