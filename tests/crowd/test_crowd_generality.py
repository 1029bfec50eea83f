"""`swarm crowd` on data it was not built around: the hotel sequence converted to every
format, with frames dropped, ids renumbered, an irregular gap and time reversed, each
written to files and read back as a user's would be (swarm.wire.tracks.perturb)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator.crowd import CrowdSettings
from estimator.crowd.protocol import choose
from estimator.crowd.report import analyse, window_motion
from estimator.crowd.validation import mirrored_motion
from swarm.cli import main
from swarm.wire.tracks import (
    load_tracks,
    perturb,
    tracks_from_arrays,
    write_annotations,
    write_csv,
    write_obsmat,
    write_plain,
)

from .synthetic import queue_scene

PNG = b"\x89PNG\r\n\x1a\n"
WRITERS = {"biwi": (write_obsmat, "obsmat.txt"), "plain": (write_plain, "hotel.txt"),
           "csv": (write_csv, "hotel.csv")}  # fmt: skip


def crowd_json(folder, out, *extra: str) -> dict:
    code = main(["crowd", "--data", str(folder), "--out", str(out), "--no-online",
                 "--chance-draws", "200", *extra])  # fmt: skip
    assert code == 0
    return json.loads(out.read_text())


def written(tracks, fmt: str, folder):
    """``tracks`` as a user's folder: the main file in ``fmt`` and its annotations."""
    folder.mkdir()
    writer, name = WRITERS[fmt]
    writer(tracks, folder / name)
    write_annotations(tracks, folder)
    return folder


def labels_of(result: dict, rename=None) -> dict[int, int]:
    rename = rename or {}
    return {rename.get(m, m): s["label"] for s in result["sets"] for m in s["members"]}


def kinds_of(result: dict) -> list[str]:
    return sorted(s["kind"] for s in result["sets"])


def ari(a: dict[int, int], b: dict[int, int]) -> float:
    common = sorted(set(a) & set(b))
    assert len(common) >= 0.9 * max(len(a), len(b))
    return adjusted_rand_score([a[m] for m in common], [b[m] for m in common])


@pytest.fixture(scope="module")
def original(hotel_dir, tmp_path_factory):
    return crowd_json(hotel_dir, tmp_path_factory.mktemp("original") / "hotel.json")


def check_acceptance_fields(result: dict) -> None:
    assert set(result["timing"]) == {"dt", "fps", "frame_gap", "how"} and result["timing"]["how"]
    assert isinstance(result["warnings"], list)
    near = result["kinds_vs_destinations"]
    assert near is not None and near["destinations"] == 24
    for kind in ("exit", "waiting"):
        assert set(near[kind]) == {"members", "hits", "fraction", "chance", "p_value"}
        assert 0.0 < near[kind]["chance"] < 1.0
    assert 0.0 < result["groups_together_chance"] < 1.0
    assert {"entry", "exit"} & set(kinds_of(result))  # people cross this scene


def test_the_original_has_entries_and_every_acceptance_field(original):
    check_acceptance_fields(original)
    assert original["format"] == "biwi" and original["timing"]["dt"] == pytest.approx(0.4)
    assert original["protocol"]["name"] == "auto"
    assert set(original["protocol"]["derived"]) >= {"stride", "start", "wait_speed", "edge"}


@pytest.mark.parametrize("fmt", ["plain", "csv"])
def test_each_format_gives_the_same_sets(hotel, original, tmp_path, fmt):
    figure = tmp_path / "f.png"
    result = crowd_json(written(hotel, fmt, tmp_path / fmt), tmp_path / "f.json",
                        "--figure", str(figure))  # fmt: skip
    assert result["format"] == fmt and result["timing"]["dt"] == pytest.approx(0.4)
    check_acceptance_fields(result)
    assert labels_of(result) == labels_of(original) and kinds_of(result) == kinds_of(original)
    for key in ("start_s", "end_s", "bin_seconds", "pedestrians_seen"):
        assert result["window"][key] == pytest.approx(original["window"][key])
    assert figure.read_bytes().startswith(PNG)


def test_renumbered_ids_give_the_same_sets(hotel, original, tmp_path):
    mapping = perturb.renumbering(hotel, np.random.default_rng(4))
    copy = perturb.renumber(hotel, np.random.default_rng(4))
    result = crowd_json(written(copy, "csv", tmp_path / "renumbered"), tmp_path / "r.json")
    back = {new: old for old, new in mapping.items()}
    assert ari(labels_of(result, back), labels_of(original)) == pytest.approx(1.0)
    assert kinds_of(result) == kinds_of(original)
    assert result["groups"]["considered"] == original["groups"]["considered"]


def test_an_irregular_gap_keeps_the_clock_and_the_sets(hotel, original, tmp_path):
    copy = perturb.irregular_gap(hotel, after=360.0, shift=0.12)  # 3 frames off the beat
    result = crowd_json(written(copy, "plain", tmp_path / "irregular"), tmp_path / "i.json")
    timing = result["timing"]
    assert (timing["dt"], timing["fps"], timing["frame_gap"]) == (pytest.approx(0.4), 25.0, 10)
    assert "1 irregular" in timing["how"]
    assert ari(labels_of(result), labels_of(original)) > 0.95
    assert kinds_of(result) == kinds_of(original)


def test_dropped_frames_keep_the_clock_and_nearly_the_sets(hotel, original, tmp_path):
    copy = perturb.drop_instants(hotel, 0.02, np.random.default_rng(0))
    result = crowd_json(written(copy, "plain", tmp_path / "dropped"), tmp_path / "d.json")
    assert result["timing"]["dt"] == pytest.approx(0.4) and result["timing"]["frame_gap"] == 10
    # 2% of the frames gone moves a few pedestrians between sets, not the sets themselves.
    assert ari(labels_of(result), labels_of(original)) > 0.85
    assert kinds_of(result) == kinds_of(original)


def test_time_reversed_mirrors_the_window_and_each_pedestrians_entry_and_exit(
    hotel, original, tmp_path
):
    copy = perturb.reverse_time(hotel)
    result = crowd_json(written(copy, "csv", tmp_path / "reversed"), tmp_path / "v.json")
    duration = hotel.duration
    window, mirrored = original["window"], result["window"]
    assert mirrored["start_s"] == pytest.approx(duration - window["end_s"])
    assert "exit" in kinds_of(result)  # the original's entries now leave
    # The sets are the estimator's at the window's first bin, which is now the other end
    # (docs/crowd.md); what must mirror is each pedestrian's motion.
    motions = [window_motion(t, choose(t, CrowdSettings(), "auto"))
               for t in (hotel, load_tracks(tmp_path / "reversed"))]  # fmt: skip
    mirrored = mirrored_motion(*motions)
    assert mirrored["common"] > 100
    assert mirrored["entry_became_exit"] > 0.9 and mirrored["exit_became_entry"] > 0.9


def test_a_scene_built_to_mirror_gives_the_same_sets_with_kinds_swapped():
    rows, streams = queue_scene(np.random.default_rng(5))
    table = np.array(rows, dtype=float)
    forward = tracks_from_arrays(
        "queue", table[:, 0] / 25, table[:, 1].astype(np.int64), table[:, 2:4], dt=0.4
    )
    kinds = []
    for tracks in (forward, perturb.reverse_time(forward)):
        result = analyse(tracks, choose(tracks, CrowdSettings(), "auto"), online=False)
        kinds.append({s["kind"]: set(s["members"]) for s in result["sets"]})
    ahead, back = kinds
    assert ahead == {"entry": set(streams["E"]), "exit": set(streams["X"]),
                     "waiting": set(streams["W"])}  # fmt: skip
    assert back == {"entry": ahead["exit"], "exit": ahead["entry"], "waiting": ahead["waiting"]}
