"""The hotel sequence as swarm.wire.tracks reads it: rows, metres, timing, homography."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.wire.tracks import Homography, load_tracks

from .synthetic import write_sequence


def test_hotel_rows_ids_and_frames_match_the_file(hotel, hotel_table):
    assert hotel.format == "biwi" and hotel.warnings == ()
    assert hotel.n_rows == hotel_table.shape[0] == 6544
    assert hotel.pedestrians.size == np.unique(hotel_table[:, 1]).size == 390
    assert hotel.pedestrians.min() == 1 and hotel.pedestrians.max() == 420
    assert hotel.annotated_steps.size == np.unique(hotel_table[:, 0]).size == 1168
    assert len(hotel.groups) == 41 and hotel.groups[0] == (14, 15)
    assert hotel.destinations.shape == (24, 2)
    # Rows sorted by time then id; every (frame, id) once.
    key = hotel.frames * 1000 + hotel.ids
    assert (np.diff(key) > 0).all()


def test_hotel_positions_are_columns_3_and_5_in_metres(hotel, hotel_table):
    order = np.lexsort((hotel_table[:, 1], hotel_table[:, 0]))
    table = hotel_table[order]
    np.testing.assert_array_equal(hotel.positions, table[:, [2, 4]])
    np.testing.assert_array_equal(hotel.velocities, table[:, [5, 7]])
    assert (table[:, 3] == 0).all()  # pos_z, never used
    (xmin, xmax), (ymin, ymax) = hotel.bounds()
    assert (round(xmin, 2), round(xmax, 2), round(ymin, 2), round(ymax, 2)) == (
        -3.29,
        4.38,
        -10.25,
        4.32,
    )
    # A walker covers about 0.55 m per 0.4 s step: metres, not pixels or centimetres.
    t, xy = hotel.trajectory(1)
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)
    assert 1.0 < np.median(speed) < 2.5


def test_hotel_timing_is_what_info_txt_states_and_the_frames_agree(hotel):
    timing = hotel.timing
    assert (timing.fps, timing.frame_gap, timing.dt) == (25.0, 10, 0.4)
    assert "stated in info.txt" in timing.how and "typical gap 10 frames" in timing.how
    np.testing.assert_allclose(hotel.times, (hotel.frames - 1) / 25.0)
    assert hotel.times[0] == 0.0 and hotel.duration == pytest.approx(722.4)
    assert hotel.n_steps == 1807
    np.testing.assert_array_equal(hotel.step_index, (hotel.frames - 1) // 10)
    # The data's README: no window of 51 consecutive steps holds more than 38 pedestrians.
    steps, ids = hotel.step_index, hotel.ids
    best = max(np.unique(ids[(steps >= s) & (steps < s + 51)]).size for s in range(1807 - 50))
    assert best == 38


def test_hotel_homography_maps_positions_to_whole_pixels(hotel):
    pixels = hotel.homography.to_image(hotel.positions)
    assert np.abs(pixels - np.rint(pixels)).max() < 1e-4  # the annotators clicked pixels
    rows, cols = np.rint(pixels).T
    assert rows.min() >= 0 and rows.max() <= 576  # rows of the 720 x 576 video
    assert cols.min() >= 0 and cols.max() <= 720  # its columns
    np.testing.assert_allclose(hotel.homography.to_world(pixels), hotel.positions, atol=1e-9)


def test_hotel_instants_cover_every_row_once(hotel):
    instants = hotel.instants()
    assert len(instants) == 1168
    rows = np.concatenate([r for _, r in instants])
    np.testing.assert_array_equal(rows, np.arange(hotel.n_rows))
    assert all(np.unique(hotel.step_index[r]).size == 1 for _, r in instants)


def test_a_folder_with_gaps_in_its_frames_has_empty_steps(tmp_path):
    rows = [(780, 1, 0.0, 0.0), (786, 1, 0.5, 0.0), (798, 1, 1.5, 0.0), (798, 2, 3.0, 3.0)]
    seq = load_tracks(write_sequence(tmp_path / "eth", rows, info="shot at 15 fps"))
    assert seq.timing.fps == 15.0 and seq.timing.frame_gap == 6
    assert seq.dt == pytest.approx(0.4)
    np.testing.assert_array_equal(seq.step_index, [0, 1, 3, 3])
    np.testing.assert_allclose(seq.times, [0.0, 0.4, 1.2, 1.2])
    assert seq.n_steps == 4 and seq.annotated_steps.tolist() == [0, 1, 3]
    assert seq.homography is None and seq.groups == () and seq.destinations is None


def test_homography_round_trip_and_checks():
    h = Homography(np.array([[2.0, 0.1, 1.0], [0.0, 3.0, -2.0], [0.001, 0.0, 1.0]]))
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [-3.0, 7.0]])
    np.testing.assert_allclose(h.to_world(h.to_image(pts)), pts, atol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        h.to_image([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="3 x 3"):
        Homography(np.eye(2))
