"""The ETH/BIWI loader (swarm.wire.pedestrians): the real hotel file, timing, units, bad files."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.wire.pedestrians import (
    Homography,
    PedestrianFormatError,
    fps_from_info,
    load_sequence,
    parse_groups,
    parse_homography,
    parse_obsmat,
    resolve_folder,
)

from .synthetic import obsmat_line, write_sequence

# --------------------------------------------------------------------------------------
# The real file.


def test_hotel_rows_ids_and_frames_match_the_file(hotel, hotel_table):
    assert hotel.n_rows == hotel_table.shape[0] == 6544
    assert hotel.pedestrians.size == np.unique(hotel_table[:, 1]).size == 390
    assert hotel.pedestrians.min() == 1 and hotel.pedestrians.max() == 420
    assert hotel.annotated_steps.size == np.unique(hotel_table[:, 0]).size == 1168
    assert len(hotel.groups) == 41 and hotel.groups[0] == (14, 15)
    # Rows sorted by frame then id; every (frame, id) once.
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


def test_hotel_timing_comes_from_the_frame_numbers(hotel):
    assert hotel.fps == 25.0  # from info.txt ("shot at 25 fps")
    assert hotel.frame_step == 10
    assert hotel.dt == pytest.approx(0.4)
    np.testing.assert_allclose(hotel.times, (hotel.frames - 1) / 25.0)
    assert hotel.times[0] == 0.0 and hotel.times[-1] == pytest.approx(722.4)
    assert hotel.n_steps == 1807
    np.testing.assert_array_equal(hotel.step_index, (hotel.frames - 1) // 10)
    # The README's measurement, through our timing: no window of 51 consecutive steps
    # holds more than 38 distinct pedestrians.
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


def test_hotel_frame_rows_cover_every_row_once(hotel):
    frames = hotel.frame_rows()
    assert len(frames) == 1168
    rows = np.concatenate([r for _, r in frames])
    np.testing.assert_array_equal(rows, np.arange(hotel.n_rows))
    assert all(np.unique(hotel.step_index[r]).size == 1 for _, r in frames)


# --------------------------------------------------------------------------------------
# Other folders in the same format.


def test_gaps_in_the_frame_numbers_are_empty_steps(tmp_path):
    rows = [(780, 1, 0.0, 0.0), (786, 1, 0.5, 0.0), (798, 1, 1.5, 0.0), (798, 2, 3.0, 3.0)]
    seq = load_sequence(write_sequence(tmp_path / "eth", rows, info="shot at 15 fps"))
    assert seq.fps == 15.0 and seq.frame_step == 6
    assert seq.dt == pytest.approx(0.4)
    np.testing.assert_array_equal(seq.step_index, [0, 1, 3, 3])
    np.testing.assert_allclose(seq.times, [0.0, 0.4, 1.2, 1.2])
    assert seq.n_steps == 4 and seq.annotated_steps.tolist() == [0, 1, 3]
    assert seq.homography is None and seq.groups == ()


def test_rows_in_any_order_are_sorted_and_fps_can_be_given(tmp_path):
    rows = [(21, 2, 1.0, 1.0), (1, 5, 0.0, 0.0), (21, 1, 2.0, 2.0), (11, 5, 0.1, 0.0)]
    seq = load_sequence(write_sequence(tmp_path / "s", rows), fps=10.0)
    assert seq.frames.tolist() == [1, 11, 21, 21] and seq.ids.tolist() == [5, 5, 1, 2]
    assert seq.dt == pytest.approx(1.0)


def test_fps_from_info_text():
    assert fps_from_info("This sequence was shot at 25 fps. However ... 2.5 fps") == 25.0
    assert fps_from_info("recorded at 15fps") == 15.0
    assert fps_from_info("no rate here") is None


def test_a_relative_folder_is_also_looked_up_from_the_repository(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    found = resolve_folder("../shared/data/eth_biwi/hotel")
    assert (found / "obsmat.txt").is_file()
    assert resolve_folder("no/such/folder").as_posix() == "no/such/folder"


# --------------------------------------------------------------------------------------
# Bad files.


def _refused(text: str, path="obsmat.txt"):
    with pytest.raises(PedestrianFormatError) as info:
        parse_obsmat(text, path)
    return info.value


GOOD = obsmat_line(1, 1, 0.5, 0.5)


def test_wrong_column_count_is_refused_with_its_line():
    err = _refused(GOOD + "\n" + " 1.0 2.0 3.0 0.0 4.0 0.0 0.0\n", "seq/obsmat.txt")
    assert err.line == 2 and err.column is None
    assert "seq/obsmat.txt, line 2" in str(err) and "expected 8 columns" in str(err)
    assert "got 7" in str(err)
    assert isinstance(err, ValueError)


@pytest.mark.parametrize(
    ("bad", "column", "words"),
    [
        ("abc", 3, "'abc' is not a number"),
        ("nan", 5, "not a finite number"),
        ("inf", 6, "not a finite number"),
        ("1.5", 1, "not a non-negative whole number"),
        ("-2", 2, "not a non-negative whole number"),
    ],
    ids=["text", "nan", "inf", "fractional-frame", "negative-id"],
)
def test_a_bad_number_is_refused_with_its_line_and_column(bad, column, words):
    fields = GOOD.split()
    fields[column - 1] = bad
    err = _refused(GOOD + "\n\n" + " ".join(fields) + "\n")
    assert (err.line, err.column) == (3, column)  # the blank line counts
    assert f"line 3, column {column}" in str(err) and words in str(err)


@pytest.mark.parametrize("text", ["", "\n   \n\t\n"], ids=["empty", "blank"])
def test_an_empty_file_is_refused(text):
    err = _refused(text)
    assert "empty" in str(err)


def test_a_pedestrian_twice_in_one_frame_is_refused():
    err = _refused(GOOD + "\n" + obsmat_line(1, 1, 0.7, 0.5) + "\n")
    assert err.line == 2 and "appears twice in frame 1 (first on line 1)" in str(err)


def test_load_sequence_names_the_file(tmp_path):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "obsmat.txt").write_text(GOOD + "\n1 2 x 0 0 0 0 0\n")
    with pytest.raises(PedestrianFormatError, match=r"bad/obsmat.txt, line 2, column 3"):
        load_sequence(folder)
    with pytest.raises(PedestrianFormatError, match="missing"):
        load_sequence(tmp_path / "nowhere")
    (folder / "obsmat.txt").write_text("")
    with pytest.raises(PedestrianFormatError, match="empty"):
        load_sequence(folder)


def test_bad_homography_and_groups_files_are_refused():
    with pytest.raises(PedestrianFormatError, match="3 rows"):
        parse_homography("1 0 0\n0 1 0\n", "H.txt")
    with pytest.raises(PedestrianFormatError, match=r"line 2, column 2: 'x'"):
        parse_homography("1 0 0\n0 x 0\n0 0 1\n", "H.txt")
    with pytest.raises(PedestrianFormatError, match="singular"):
        parse_homography("1 0 0\n2 0 0\n0 0 1\n", "H.txt")
    with pytest.raises(PedestrianFormatError, match=r"line 2, column 1"):
        parse_groups("1 2\nfoo 3\n", "groups.txt")
    with pytest.raises(PedestrianFormatError, match="twice"):
        parse_groups("4 4\n", "groups.txt")
    assert parse_groups(" 14 15\n\n 52 53 54\n") == ((14, 15), (52, 53, 54))


def test_homography_round_trip_and_checks():
    h = Homography(np.array([[2.0, 0.1, 1.0], [0.0, 3.0, -2.0], [0.001, 0.0, 1.0]]))
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [-3.0, 7.0]])
    np.testing.assert_allclose(h.to_world(h.to_image(pts)), pts, atol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        h.to_image([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="3 x 3"):
        Homography(np.eye(2))
