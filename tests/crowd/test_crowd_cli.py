"""`swarm crowd`: the JSON the acceptance checks read, the figure, any folder of the format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from swarm.cli import main

from .synthetic import obsmat_line, three_streams, write_sequence

PNG = b"\x89PNG\r\n\x1a\n"


def _crowd(*args: str) -> int:
    return main(["crowd", *args])


def test_hotel_json_has_the_acceptance_fields(hotel_dir, tmp_path):
    out, figure = tmp_path / "hotel.json", tmp_path / "hotel.png"
    code = _crowd(
        "--data", str(hotel_dir), "--out", str(out), "--figure", str(figure), "--no-online",
        "--chance-draws", "500",
    )  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    assert result["pedestrians"] == 118 and result["steps"] == 51
    assert len(result["sets"]) == 3
    members = []
    for s in result["sets"]:
        assert isinstance(s["label"], int) and s["kind"] in ("entry", "exit", "waiting", "other")
        assert all(isinstance(m, int) for m in s["members"])
        assert s["polygon"] and all(len(p) == 2 for p in s["polygon"])
        members += s["members"]
    assert len(members) == len(set(members)) == 118
    assert 0.0 <= result["groups_together"] <= 1.0
    assert 0.0 < result["groups_together_chance"] < 1.0
    assert result["groups"]["considered"] >= 10
    settings = result["settings"]
    for key in ("kernel", "degree", "n_sets", "n_eigenvectors", "stride", "window", "decay",
                "fill", "eps", "seed", "wait_speed", "edge", "chance_draws"):  # fmt: skip
        assert key in settings
    assert settings["kernel"] == "polynomial" and settings["degree"] == 2
    assert result["sequence"]["rows"] == 6544 and result["timing"]["dt"] == pytest.approx(0.4)
    assert figure.read_bytes().startswith(PNG)


def test_any_folder_of_the_format_with_gaps_and_standing_people(tmp_path, capsys):
    rows, streams = three_streams(per_stream=10)
    rows = [r for r in rows if not 151 <= r[0] <= 191]  # a hole in the frame numbers
    groups = [(1, 2), (101, 102), (201, 202)]
    folder = write_sequence(tmp_path / "street", rows, groups=groups)
    out, figure = tmp_path / "street.json", tmp_path / "street.png"
    code = _crowd(
        "--data", str(folder), "--out", str(out), "--figure", str(figure),
        "--steps", "40", "--stride", "2", "--window", "10", "--chance-draws", "200",
    )  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    assert result["pedestrians"] == 30
    kinds = {s["kind"] for s in result["sets"]}
    assert "waiting" in kinds  # the standing people
    still = next(s for s in result["sets"] if s["kind"] == "waiting")
    assert set(still["members"]) <= set(streams["C"])
    assert result["groups"]["considered"] == 3
    online = result["online"]
    assert online["estimates"] > 5 and online["window_bins"] == 10
    assert len(online["series"]) == online["estimates"]
    assert figure.read_bytes().startswith(PNG)
    printed = capsys.readouterr().out.splitlines()  # a few lines for people, no reprs
    assert printed[1].startswith(f"30 pedestrians over {result['steps']} steps of ")
    assert printed[-3].startswith(
        f"online: {online['estimates']} estimates, with each kind: entry "
    )
    assert printed[-2:] == [f"wrote {out}", f"wrote {figure}"]
    assert len(printed) <= 8 and not any("{" in line for line in printed)


def test_bad_folders_are_refused_with_a_clear_error(tmp_path, caplog):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "obsmat.txt").write_text(obsmat_line(1, 1, 0.0, 0.0) + "\n1 2 3\n")
    assert _crowd("--data", str(folder), "--out", str(tmp_path / "x.json")) == 1
    assert "obsmat.txt, line 2" in caplog.text and "expected 8 columns" in caplog.text
    assert not (tmp_path / "x.json").exists()
    assert _crowd("--data", str(tmp_path / "none"), "--out", str(tmp_path / "x.json")) == 1
    assert "none: no such file or folder" in caplog.text


def test_a_window_with_too_few_pedestrians_is_an_error(tmp_path, caplog):
    folder = write_sequence(tmp_path / "two", [(1, 1, 0.0, 0.0), (11, 2, 1.0, 1.0)])
    assert _crowd("--data", str(folder), "--out", str(tmp_path / "x.json")) == 1
    assert "fewer than the 3 sets" in caplog.text


def test_the_single_window_protocol_options_reach_the_output(hotel_dir, tmp_path):
    out = tmp_path / "o.json"
    code = _crowd(
        "--data", str(hotel_dir), "--out", str(out), "--no-online", "--fill", "missing",
        "--stride", "6", "--steps", "30", "--start", "600", "--chance-draws", "100",
    )  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    assert result["steps"] == 30 and result["settings"]["fill"] == "missing"
    assert result["window"]["start_s"] == pytest.approx(600 * 0.4)
    assert result["window"]["end_s"] == pytest.approx((600 + 180) * 0.4)
    assert np.isclose(result["window"]["bin_seconds"], 2.4)
