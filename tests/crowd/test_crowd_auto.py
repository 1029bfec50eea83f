"""The automatic protocol (estimator.crowd.protocol) and the check of region kinds
against the dataset's destinations (estimator.crowd.validation)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator.crowd import CrowdSettings
from estimator.crowd.protocol import choose, track_motion
from estimator.crowd.regions import Region
from estimator.crowd.report import analyse
from estimator.crowd.validation import destination_distance, kinds_vs_destinations
from swarm.wire.tracks import tracks_from_arrays

PAPER = CrowdSettings()


def labels(tracks) -> tuple[dict[int, int], list[str], CrowdSettings]:
    choice = choose(tracks, PAPER, "auto")
    result = analyse(tracks, choice, online=False)
    by_id = {m: s["label"] for s in result["sets"] for m in s["members"]}
    return by_id, sorted(s["kind"] for s in result["sets"]), choice.settings


def test_auto_on_hotel_says_what_it_chose_and_why(hotel):
    choice = choose(hotel, PAPER, "auto")
    dwell, speed = track_motion(hotel)
    stride = round(0.5 * np.median(dwell) / 0.4)
    assert choice.settings.stride == stride == 7  # bins of 2.8 s
    assert choice.settings.steps == 51 and choice.settings.start % stride == 0
    assert choice.settings.wait_speed == pytest.approx(0.25 * np.percentile(speed, 75), abs=1e-4)
    (x0, x1), (y0, y1) = hotel.bounds()
    assert choice.settings.edge == pytest.approx(0.06 * np.hypot(x1 - x0, y1 - y0), abs=1e-4)
    assert set(choice.derived) == {"stride", "start", "wait_speed", "edge"}
    assert "half the median time in view" in choice.derived["stride"]["why"]
    assert "hold" in choice.derived["start"]["why"]
    assert choice.to_dict()["name"] == "auto"


def test_paper_is_the_papers_reading_and_options_given_are_kept(hotel):
    paper = choose(hotel, PAPER, "paper")
    assert paper.settings == PAPER and paper.derived == {}
    given = choose(hotel, CrowdSettings(stride=3, edge=2.5), "auto", frozenset({"stride", "edge"}))
    assert given.settings.stride == 3 and given.settings.edge == 2.5
    assert "stride" not in given.derived and "edge" not in given.derived
    with pytest.raises(ValueError, match="unknown protocol 'tuned'; known: auto, paper"):
        choose(hotel, PAPER, "tuned")


@pytest.mark.parametrize("scale", [0.5, 3.28084])  # half-metres; feet
def test_auto_scales_with_the_units_of_space(hotel, scale):
    base, base_kinds, base_settings = labels(hotel)
    scaled = tracks_from_arrays("scaled", hotel.times, hotel.ids, hotel.positions * scale, dt=0.4)
    got, kinds, settings = labels(scaled)
    assert settings.wait_speed == pytest.approx(scale * base_settings.wait_speed, rel=1e-3)
    assert settings.edge == pytest.approx(scale * base_settings.edge, rel=1e-3)
    assert adjusted_rand_score([base[m] for m in got], list(got.values())) == pytest.approx(1.0)
    assert kinds == base_kinds


def test_auto_scales_with_the_units_of_time(hotel):
    base, base_kinds, base_settings = labels(hotel)
    slow = tracks_from_arrays("slow", hotel.times * 2, hotel.ids, hotel.positions, dt=0.8)
    got, kinds, settings = labels(slow)
    assert settings.stride == base_settings.stride and settings.start == base_settings.start
    assert settings.wait_speed == pytest.approx(base_settings.wait_speed / 2, rel=1e-3)
    assert adjusted_rand_score([base[m] for m in got], list(got.values())) == pytest.approx(1.0)
    assert kinds == base_kinds


def test_a_short_recording_gets_shorter_bins_then_a_shorter_window():
    # 20 people in view for the whole 30 s: half their time in view would be 15 s bins.
    t = np.repeat(np.arange(76) * 0.4, 20)
    ids = np.tile(np.arange(20), 76)
    xy = np.c_[ids * 1.0, t * 0.5]
    choice = choose(tracks_from_arrays("short", t, ids, xy, dt=0.4), PAPER, "auto")
    assert choice.settings.stride == 1 and "so that 51 bins fit" in choice.derived["stride"]["why"]
    assert choice.settings.steps == 51 and choice.settings.window == PAPER.window
    fewer = choose(tracks_from_arrays("short", t[:600], ids[:600], xy[:600], dt=0.4), PAPER, "auto")
    assert fewer.settings.steps == fewer.settings.window == 30
    assert fewer.derived["steps"]["why"] == "the whole recording is shorter"


def test_the_busiest_window_is_the_middle_of_equally_busy_ones():
    # One person per 4 s bin, each for one bin: every 3-bin window holds 3 of them.
    t = np.arange(100) * 0.4
    ids = (t // 4).astype(np.int64)
    tracks = tracks_from_arrays("even", t, ids, np.c_[t, t], dt=0.4)
    choice = choose(tracks, CrowdSettings(steps=3, stride=10), "auto", frozenset({"stride"}))
    assert choice.settings.start == 30  # windows from bin 0 to 7: the middle is bin 3


# --------------------------------------------------------------------------------------
# Kinds against destinations

BOX = ((0.0, 10.0), (0.0, 4.0))


def test_destination_distance_near_points_and_far_directions():
    points = np.array([[9.0, 2.0], [1.0, 2.0], [5.0, 3.9]])
    door = [[10.5, 2.0]]  # just outside the box: its nearest point (10, 2)
    np.testing.assert_allclose(
        destination_distance(points, door, BOX), [1.0, 9.0, np.hypot(5.0, 1.9)]
    )
    street = [[5.0, 1e5]]  # far up: anywhere along the top side
    np.testing.assert_allclose(destination_distance(points, street, BOX), [2.0, 2.0, 0.1])
    both = destination_distance(points, [*door, *street], BOX)
    np.testing.assert_allclose(both, [1.0, 2.0, 0.1])


def region(label: int, kind: str, members) -> Region:
    return Region(label, kind, tuple(members), ((0.0, 0.0),), None, 0.0, 0.0, None)


def test_exit_members_near_and_waiting_members_away_beside_chance():
    ids = np.arange(10)
    last = np.array([[9.8, 2.0]] * 4 + [[5.0, 2.0]] * 6)  # 4 end at the door
    regions = [region(0, "exit", [0, 1, 2, 3]), region(1, "waiting", [4, 5, 6]),
               region(2, "other", [7, 8, 9])]  # fmt: skip
    check = kinds_vs_destinations(regions, ids, last, [[10.5, 2.0]], BOX, edge=0.5)
    assert check["near_m"] == 1.0 and check["tracked"] == 10 and check["ended_near"] == 4
    exit_, waiting = check["exit"], check["waiting"]
    assert (exit_["members"], exit_["hits"], exit_["fraction"]) == (4, 4, 1.0)
    assert exit_["chance"] == pytest.approx(0.4)
    assert exit_["p_value"] == pytest.approx(1 / 210)  # 1 of C(10, 4) draws
    assert (waiting["hits"], waiting["fraction"], waiting["chance"]) == (3, 1.0, 0.6)
    assert kinds_vs_destinations(regions, ids, last, None, BOX, edge=0.5) is None


def test_a_kind_with_no_region_has_no_fraction():
    ids = np.arange(3)
    check = kinds_vs_destinations([region(0, "other", [0, 1, 2])], ids, np.zeros((3, 2)),
                                  [[0.0, 0.0]], BOX, edge=1.0)  # fmt: skip
    assert check["exit"]["members"] == 0 and check["exit"]["fraction"] is None
    assert check["exit"]["p_value"] is None and check["exit"]["chance"] == 1.0
