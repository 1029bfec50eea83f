"""The drifter buoy's logic (robots.drifter.Drifter), without zenoh."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots import flows
from robots.drifter import Drifter
from robots.glider import advance_glider


def drifter(**options) -> Drifter:
    rng = options.pop("rng", np.random.default_rng(3))
    return Drifter("d1", flows.DoubleGyre(), (0.5, 0.5), rng, **options)


def test_it_drifts_with_the_flow_and_reports_only_its_position():
    d = drifter()
    first = d.step(0.0, 0, stamp=1.0)
    assert first is not None and first.position == (0.5, 0.5) and first.glider == "d1"
    assert all(math.isnan(v) for v in first.velocity)  # no flow sensor: "missing"
    second = d.step(0.1, 1, stamp=2.0)
    expected = advance_glider((0.5, 0.5), flows.DoubleGyre(), 0.0, 0.1, 0.1)
    assert np.allclose(second.position, expected) and second.seq == 1


def test_it_reports_every_kth_step_but_drifts_at_every_one():
    d = drifter(every=3)
    fixes = [d.step(0.1 * k, k) for k in range(7)]
    assert [f is not None for f in fixes] == [True, False, False, True, False, False, True]
    assert [f.seq for f in fixes if f is not None] == [0, 1, 2]
    reference = drifter()
    for k in range(7):
        last = reference.step(0.1 * k, k)
    assert np.allclose(fixes[6].position, last.position)  # the same path, fewer reports


def test_the_uplink_drops_fixes_at_its_rate_from_the_seeded_generator():
    d = drifter(dropout=0.3, rng=np.random.default_rng(11))
    sent = sum(d.step(0.01 * k, k) is not None for k in range(2000))
    assert d.dropped + sent == 2000 and 0.25 < d.dropped / 2000 < 0.35
    again = drifter(dropout=0.3, rng=np.random.default_rng(11))
    assert sum(again.step(0.01 * k, k) is not None for k in range(2000)) == sent


def test_noise_is_gaussian_around_the_true_position():
    d = drifter(noise=0.01, rng=np.random.default_rng(5))
    errors = []
    for k in range(500):
        fix = d.step(0.0, 0) if k == 0 else d.step(0.0 + 1e-9 * k, k)
        errors.append(np.subtract(fix.position, d.drift.position))
    assert 0.008 < np.std(errors) < 0.012


def test_stale_truths_give_nothing_and_a_restarted_world_starts_again():
    d = drifter()
    d.step(0.0, 0)
    d.step(0.5, 5)
    assert d.step(0.4, 4) is None  # stale
    back = d.step(0.0, 0)
    assert back is not None and back.position == (0.5, 0.5)


@pytest.mark.parametrize(
    ("options", "message"),
    [({"every": 0}, "every"), ({"dropout": 1.0}, "dropout"), ({"noise": -1.0}, "noise")],
)
def test_bad_settings_are_refused_by_name(options, message):
    with pytest.raises(ValueError, match=message):
        drifter(**options)
