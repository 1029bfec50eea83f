"""Regions of interest (estimator.crowd.regions): polygons, and the kind of each set."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from estimator.crowd import BinAccumulator, CrowdSettings
from estimator.crowd.regions import (
    KINDS,
    convex_polygon,
    distance_to_polygon,
    infer_regions,
    inside_polygon,
    member_motion,
)
from swarm.wire import schemas

SCENE = np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])


def test_kinds_are_those_of_the_schema():
    assert KINDS == schemas.CROWD_KINDS


def test_convex_polygon_is_the_counter_clockwise_hull():
    pts = [[0, 0], [2, 0], [2, 2], [0, 2], [1, 1], [1, 0]]
    poly = convex_polygon(pts)
    assert {tuple(p) for p in poly} == {(0, 0), (2, 0), (2, 2), (0, 2)}
    x, y = poly[:, 0], poly[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(4.0)  # ccw
    assert convex_polygon([[1, 1], [1, 1]]).tolist() == [[1, 1]]
    line = convex_polygon([[0, 0], [1, 1], [3, 3], [2, 2]])
    assert sorted(map(tuple, line.tolist())) == [(0, 0), (3, 3)]


def test_distance_and_inside():
    np.testing.assert_allclose(
        distance_to_polygon([[0, 0], [4.5, 0], [7, 0], [5, 5]], SCENE), [5.0, 0.5, 2.0, 0.0]
    )
    assert inside_polygon([[0, 0], [4.9, -4.9], [6, 0]], SCENE).tolist() == [True, True, False]
    np.testing.assert_allclose(distance_to_polygon([[3, 4]], [[0, 0]]), [5.0])
    np.testing.assert_allclose(distance_to_polygon([[1, 1]], [[0, 0], [2, 0]]), [1.0])


def _window_and_fit(tracks: dict[int, list[tuple[float, float, float]]], labels: dict[int, int]):
    """A window of 1 s bins over 0..10 s from tracks {id: [(t, x, y)]} and a fit-like object
    (reference = first positions) with the given labels."""
    acc = BinAccumulator(1.0, window=20)
    events = sorted((t, pid, x, y) for pid, obs in tracks.items() for t, x, y in obs)
    for t, pid, x, y in events:
        acc.add(t, [pid], [[x, y]])
    acc.add(10.0, [], np.empty((0, 2)))  # closes bin 9: the window is 0..10 s
    window = acc.current_window()
    ids = window.ids
    first = np.isfinite(window.positions[..., 0]).argmax(axis=0)
    reference = window.positions[first, np.arange(ids.size)]
    fit = SimpleNamespace(
        window=window,
        ids=ids,
        labels=np.array([labels[int(i)] for i in ids]),
        reference=reference,
    )
    return window, fit


def _walk(t0, t1, start, end, step=0.4):
    times = np.arange(t0, t1 + 1e-9, step)
    s = (times - t0) / max(t1 - t0, 1e-9)
    return [(float(t), start[0] + (end[0] - start[0]) * f, start[1] + (end[1] - start[1]) * f)
            for t, f in zip(times, s, strict=True)]  # fmt: skip


def test_each_kind_from_the_motion_of_its_members():
    tracks, labels = {}, {}
    for k in range(4):
        # Waiting: standing near the centre the whole time (a few cm of jitter).
        tracks[10 + k] = [(t, 0.3 * k + 0.01 * np.sin(t), 0.01 * np.cos(t)) for t in
                          np.arange(0.0, 10.0, 0.4)]  # fmt: skip
        labels[10 + k] = 0
        # Entry: appear at the left edge after the first bin, walk in, still there at the end.
        tracks[20 + k] = _walk(2.0 + 0.4 * k, 9.8, (-4.6, 2.0 + 0.3 * k), (0.0, 2.0))
        labels[20 + k] = 1
        # Exit: already inside when the window starts, walk out through the right edge.
        tracks[30 + k] = _walk(0.0, 6.0 + 0.4 * k, (1.0, -2.0 - 0.3 * k), (4.7, -2.0))
        labels[30 + k] = 2
    _, fit = _window_and_fit(tracks, labels)
    settings = CrowdSettings()
    regions = infer_regions(fit, SCENE, settings)
    kinds = {r.label: r.kind for r in regions}
    assert kinds == {0: "waiting", 1: "entry", 2: "exit"}
    by_label = {r.label: r for r in regions}
    assert by_label[0].still_fraction == 1.0 and by_label[0].median_speed < 0.05
    assert by_label[1].entry_fraction == 1.0 and by_label[1].exit_fraction == 0.0
    assert by_label[2].exit_fraction == 1.0 and by_label[2].entry_fraction == 0.0
    assert set(by_label[1].members) == {20, 21, 22, 23}
    # The polygon holds the members' first positions.
    poly = np.array(by_label[2].polygon)
    ref = fit.reference[fit.labels == 2]
    assert inside_polygon(ref, poly).all() or len(poly) < 3


def test_censored_appearances_do_not_count_and_short_tracks_do_not_vote():
    tracks = {
        1: _walk(0.0, 5.0, (-4.8, 0.0), (2.0, 0.0)),  # at the edge, but in the first bin
        2: _walk(3.0, 3.4, (-4.8, 1.0), (-3.5, 1.0)),  # seen 0.4 s: no speed
        3: _walk(3.0, 9.9, (0.0, 4.8), (0.0, 0.0)),  # enters from the top, still there at 10 s
    }
    window, _ = _window_and_fit(tracks, {1: 0, 2: 0, 3: 0})
    motion = member_motion(window, SCENE, CrowdSettings())
    assert motion.enters.tolist() == [False, True, True]
    assert motion.exits.tolist() == [False, False, False]  # 3 is in the last bin
    assert np.isnan(motion.speed[1]) and motion.speed[0] > 1.0


def test_regions_of_a_real_fit_cover_every_member_once(hotel):
    from estimator.crowd import fit_window, scene_hull, sequence_window

    settings = CrowdSettings()
    fit = fit_window(sequence_window(hotel, settings), settings)
    regions = infer_regions(fit, scene_hull(hotel.positions), settings)
    members = sorted(m for r in regions for m in r.members)
    assert members == sorted(fit.ids.tolist())
    for r in regions:
        assert r.kind in KINDS and len(r.polygon) >= 1
        assert 0.0 <= r.entry_fraction <= 1.0 and 0.0 <= r.exit_fraction <= 1.0
        message = schemas.CrowdRegion(r.label, r.kind, len(r.members), np.array(r.polygon))
        assert message.polygon.shape == (len(r.polygon), 2)
