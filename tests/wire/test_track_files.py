"""swarm.wire.tracks: every format told from its content, strict about the main file,
lenient about the files beside it, and a clock read from what the data says."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.wire.tracks import (
    TrackFormatError,
    load_tracks,
    main_file,
    tracks_from_arrays,
    write_csv,
    write_obsmat,
    write_plain,
)
from swarm.wire.tracks.timing import read_info, typical_gap

HOTEL_INFO = "This sequence was shot at 25 fps. However the annotation was done at 2.5 fps."


def walkers(frames=range(1, 101, 10)):
    """Two people walking, one row per (frame, id): ``[(frame, id, x, y)]``."""
    return [(f, pid, 0.1 * f + pid, 2.0 * pid) for f in frames for pid in (3, 7)]


def plain_text(rows, sep="\t") -> str:
    return "".join(sep.join(map(str, row)) + "\n" for row in rows)


def obsmat_text(rows) -> str:
    return "".join(f"{f} {i} {x} 0.0 {y} 0.0 0.0 0.0\n" for f, i, x, y in rows)


# --------------------------------------------------------------------------------------
# Formats: told from the content, a file or a folder


@pytest.mark.parametrize(
    ("name", "text", "fmt"),
    [
        ("obsmat.txt", obsmat_text(walkers()), "biwi"),
        ("crowd.txt", plain_text(walkers()), "plain"),
        ("crowd.txt", plain_text(walkers(), sep=" "), "plain"),
        ("crowd.csv", "t,id,x,y\n0,1,0.5,0.5\n0.4,1,0.6,0.5\n", "csv"),
    ],
)
def test_the_format_comes_from_the_content(tmp_path, name, text, fmt):
    path = tmp_path / name
    path.write_text(text)
    assert load_tracks(path).format == fmt
    assert load_tracks(tmp_path).format == fmt  # the folder that holds it


def test_plain_files_with_tabs_or_spaces_read_the_same(tmp_path):
    (tmp_path / "tabs.txt").write_text(plain_text(walkers()))
    (tmp_path / "spaces.txt").write_text(plain_text(walkers(), sep="   "))
    tabs, spaces = load_tracks(tmp_path / "tabs.txt"), load_tracks(tmp_path / "spaces.txt")
    np.testing.assert_array_equal(tabs.positions, spaces.positions)
    np.testing.assert_array_equal(tabs.ids, spaces.ids)
    assert tabs.ids.tolist()[:2] == [3, 7] and tabs.times[2] == pytest.approx(10 / 25)


def test_a_folder_holds_one_track_file_beside_its_annotations(tmp_path):
    (tmp_path / "crowd.txt").write_text(plain_text(walkers()))
    (tmp_path / "groups.txt").write_text("3 7\n")
    (tmp_path / "info.txt").write_text(HOTEL_INFO)
    assert main_file(tmp_path) == tmp_path / "crowd.txt"
    assert load_tracks(tmp_path).groups == ((3, 7),)
    (tmp_path / "other.csv").write_text("t,id,x,y\n0,1,0,0\n")
    with pytest.raises(TrackFormatError, match=r"several track files \(crowd.txt, other.csv\)"):
        main_file(tmp_path)
    with pytest.raises(TrackFormatError, match="no such file or folder"):
        load_tracks(tmp_path / "absent")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(TrackFormatError, match="no track file in the folder"):
        load_tracks(empty)


def test_csv_columns_in_any_order_with_other_columns_ignored(tmp_path):
    path = tmp_path / "drifters.csv"
    path.write_text(
        "Y,quality,Time,ID,X\n"
        "2.0,good,0.0,5,1.0\n"
        "2.5,bad,0.0,9,1.5\n"
        "2.1,good,30.0,5,1.1\n"
        "2.6,good,30.0,9,1.6\n"
    )
    tracks = load_tracks(path)
    assert tracks.format == "csv" and tracks.frames is None
    assert tracks.ids.tolist() == [5, 9, 5, 9] and tracks.times.tolist() == [0.0, 0.0, 30.0, 30.0]
    np.testing.assert_array_equal(tracks.positions[0], [1.0, 2.0])
    assert tracks.dt == pytest.approx(30.0) and "typical gap 30 s" in tracks.timing.how


def test_csv_ids_that_are_names_are_numbered_as_they_appear(tmp_path):
    path = tmp_path / "buoys.csv"
    path.write_text("t;id;x;y\n0;buoy-b;0;0\n0;buoy-a;1;1\n1;buoy-b;0;1\n")
    tracks = load_tracks(path)
    assert tracks.ids.tolist() == [0, 1, 0]
    assert any("ids are names: numbered 0 to 1" in w for w in tracks.warnings)


@pytest.mark.parametrize(
    ("name", "text", "where", "what"),
    [
        ("obsmat.txt", obsmat_text(walkers()[:1]) + "1 2 3\n", "line 2", "expected 8 columns"),
        ("obsmat.txt", "1.5 1 0 0 0 0 0 0\n", "line 1, column 1", "not a non-negative whole"),
        ("obsmat.txt", "-10 1 0 0 0 0 0 0\n", "line 1, column 1", "not a non-negative whole"),
        ("a.txt", "1 1 0.0 0.0\n1 1 0.5 0.5\n", "line 2", "id 1 appears twice at frame 1"),
        ("a.txt", "1 1 nan 0.0\n", "line 1, column 3", "'nan' is not a finite number"),
        ("a.txt", "1 1 0.0 0.0 7\n", "line 1", "cannot tell the format: the first row has 5"),
        ("a.txt", "\n\n", None, "no rows: the file is empty"),
        ("a.csv", "t,id,x\n0,1,0\n", "line 1", "the header has no column y"),
        ("a.csv", "t,id,x,y\n0,1,0,0\n0.4,1,east,0\n", "line 3, column 3", "'east' is not a"),
        ("a.csv", "t,id,x,y\n0,1,0\n", "line 2", "expected 4 columns as the header, got 3"),
        ("a.csv", "t,id,x,y\n", None, "no rows after the header"),
    ],
)
def test_the_main_file_is_strict_and_says_where(tmp_path, name, text, where, what):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(TrackFormatError) as caught:
        load_tracks(path)
    message = str(caught.value)
    assert message.startswith(str(path)) and what in message
    assert where is None or f"{name}, {where}:" in message


# --------------------------------------------------------------------------------------
# The clock


def test_info_txt_states_the_clock_in_the_words_the_datasets_use():
    assert read_info(HOTEL_INFO).fps == 25.0 and read_info(HOTEL_INFO).dt == pytest.approx(0.4)
    stated = read_info("shot at 30 fps, with a timestep of 0.5 seconds")
    assert (stated.fps, stated.dt) == (30.0, 0.5)
    assert read_info("a video of a street").fps is None


def test_a_few_odd_gaps_and_dropped_frames_keep_the_typical_gap():
    frames = np.r_[np.arange(0, 6000, 6), 6003, np.arange(6006, 9000, 6)]  # one odd gap
    frames = np.delete(frames, [50, 51, 300])  # and dropped frames (gaps of 12 and 18)
    gaps = typical_gap(frames)
    assert gaps is not None and gaps.typical == 6 and gaps.irregular == 2  # 6003 to either side
    assert int(np.gcd.reduce(np.diff(frames))) == 3  # what a gcd would have taken


def test_frame_timing_uses_info_txt_then_the_typical_gap(tmp_path):
    rows = walkers(frames=[*range(0, 600, 6), 603, *range(606, 900, 6)])
    (tmp_path / "seq.txt").write_text(plain_text(rows))
    (tmp_path / "info.txt").write_text("shot at 15 fps")
    tracks = load_tracks(tmp_path)
    assert tracks.timing.fps == 15.0 and tracks.dt == pytest.approx(6 / 15)
    assert tracks.timing.frame_gap == 6
    assert "stated in info.txt" in tracks.timing.how and "2 irregular" in tracks.timing.how
    assert tracks.times[-1] == pytest.approx(894 / 15)


def test_without_info_frames_are_25_fps_and_the_log_says_so(tmp_path):
    (tmp_path / "seq.txt").write_text(plain_text(walkers(frames=range(0, 100, 10))))
    tracks = load_tracks(tmp_path / "seq.txt")
    assert (tracks.timing.fps, tracks.dt) == (25.0, pytest.approx(0.4))
    assert "assumed: nothing states a frame rate" in tracks.timing.how


def test_fps_and_dt_given_win_over_what_the_data_says(tmp_path):
    (tmp_path / "seq.txt").write_text(plain_text(walkers(frames=range(0, 100, 10))))
    (tmp_path / "info.txt").write_text(HOTEL_INFO)
    # One given: the other follows from the typical gap of 10 frames, not from info.txt.
    by_dt = load_tracks(tmp_path, dt=1.0)
    assert by_dt.dt == 1.0 and by_dt.timing.fps == 10.0 and by_dt.times[2] == 1.0
    by_fps = load_tracks(tmp_path, fps=50.0)
    assert by_fps.dt == pytest.approx(0.2) and by_fps.times[2] == pytest.approx(0.2)
    assert by_fps.timing.how.startswith("dt 0.2 s (the typical gap / fps), 50 fps (given)")
    both = load_tracks(tmp_path, fps=25.0, dt=1.0)  # both given, and they disagree
    assert both.dt == 1.0 and "times follow the frame rate" in both.timing.how
    with pytest.raises(ValueError, match="--fps must be a positive number"):
        load_tracks(tmp_path, fps=-1.0)


def test_times_in_seconds_take_their_typical_gap_or_the_dt_given(tmp_path):
    times = [0.0, 0.1, 0.2, 0.4, 0.5, 0.6]  # one time dropped
    path = tmp_path / "t.csv"
    path.write_text("t,id,x,y\n" + "".join(f"{t},1,{t},0\n" for t in times))
    assert load_tracks(path).dt == pytest.approx(0.1)
    given = load_tracks(path, dt=0.05)
    assert given.dt == 0.05 and given.step_index.tolist() == [0, 2, 4, 8, 10, 12]
    assert any("--fps is for frame numbers" in w for w in load_tracks(path, fps=5).warnings)


# --------------------------------------------------------------------------------------
# The files beside: a flaw is a warning, never a refusal


def test_flawed_auxiliary_files_are_warnings_that_name_file_line_and_action(tmp_path):
    (tmp_path / "obsmat.txt").write_text(obsmat_text(walkers()))
    (tmp_path / "groups.txt").write_text("3 7\n\n238 12 238\nfive 6\n")
    (tmp_path / "destinations.txt").write_text("1.0 2.0\n3.0\n4.0 5.0\n")
    (tmp_path / "H.txt").write_text("1 0 0\n0 1 0\n")
    tracks = load_tracks(tmp_path)
    assert tracks.n_rows == 20  # the main job is untouched
    assert tracks.groups == ((3, 7), (238, 12))
    np.testing.assert_array_equal(tracks.destinations, [[1.0, 2.0], [4.0, 5.0]])
    assert tracks.homography is None
    warnings = "\n".join(tracks.warnings)
    assert f"{tmp_path / 'groups.txt'}, line 3: id 238 listed twice: kept once" in warnings
    assert "groups.txt, line 4: 'five' is not an id: line skipped" in warnings
    assert "destinations.txt, line 2: not two numbers (x y): line skipped" in warnings
    assert "H.txt: not 3 rows of 3 numbers: the homography is not used" in warnings


def test_a_singular_homography_is_not_used(tmp_path):
    (tmp_path / "obsmat.txt").write_text(obsmat_text(walkers()))
    (tmp_path / "H.txt").write_text("1 0 0\n1 0 0\n0 0 1\n")
    tracks = load_tracks(tmp_path)
    assert tracks.homography is None and "singular" in tracks.warnings[0]


# --------------------------------------------------------------------------------------
# Writing: each format reads back to the same rows


@pytest.mark.parametrize(
    ("writer", "name", "fmt"),
    [(write_obsmat, "obsmat.txt", "biwi"), (write_plain, "x.txt", "plain"),
     (write_csv, "x.csv", "csv")],
)  # fmt: skip
def test_every_format_written_reads_back_the_same_rows(tmp_path, writer, name, fmt):
    rng = np.random.default_rng(3)
    times = np.repeat(np.arange(12) * 0.4, 5)
    ids = np.tile([4, 8, 15, 16, 23], 12)
    original = tracks_from_arrays("r", times, ids, rng.normal(size=(60, 2)), dt=0.4)
    writer(original, tmp_path / name)
    back = load_tracks(tmp_path / name)
    assert back.format == fmt and back.dt == pytest.approx(0.4)
    np.testing.assert_array_equal(back.ids, original.ids)
    np.testing.assert_array_equal(back.positions, original.positions)  # exact repr
    np.testing.assert_allclose(back.times, original.times, atol=1e-12)
