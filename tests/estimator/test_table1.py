"""`swarm table1 --quick` end to end: the JSON the acceptance checks read, and the figure."""

import contextlib
import io
import json

import pytest

from estimator.table1 import FULL_CASES, METRICS, OPERATORS, PAPER, TRUTHS
from swarm.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(
            [
                "table1",
                "--quick",
                "--out",
                str(out / "t.json"),
                "--figure",
                str(out / "t.png"),
                "--no-progress",
            ]
        )
    (out / "stdout.txt").write_text(printed.getvalue())
    return code, out


def test_prints_the_readme_table_rounded(quick_run):
    lines = (quick_run[1] / "stdout.txt").read_text().splitlines()
    assert (
        lines[0] == "| flow | operator | ARI | homogeneity | V-measure | paper (ARI / hom. / V) |"
    )
    rows = [line.split(" | ") for line in lines[2:6]]
    assert [(r[0], r[1]) for r in rows] == [
        ("| double gyre", "offline"), ("| double gyre", "online"),
        ("| Bickley jet", "offline"), ("| Bickley jet", "online"),
    ]  # fmt: skip
    assert all(len(cell) == 5 for r in rows for cell in r[2:5])  # 0.xyz
    assert rows[0][5] == "0.981 / 0.965 / 0.964 |"
    assert lines[-2:] == [f"wrote {quick_run[1] / 't.json'}", f"wrote {quick_run[1] / 't.png'}"]


def test_writes_every_number_of_table1(quick_run):
    code, out = quick_run
    assert code == 0
    report = json.loads((out / "t.json").read_text())
    for case in FULL_CASES:
        for operator in OPERATORS:
            values = report[case][operator]
            assert set(values) == set(METRICS)
            assert all(-1.0 <= values[m] <= 1.0 for m in METRICS)
    assert report["paper"]["bickley_jet"]["online"]["ari"] == PAPER["bickley_jet"]["online"][0]


def test_settings_hold_every_parameter_eps_included(quick_run):
    report = json.loads((quick_run[1] / "t.json").read_text())
    for case in FULL_CASES:
        settings = report["settings"]["cases"][case]
        for key in ("eps", "scale_eps", "centre", "burn_in", "sigma", "n_sets", "particles"):
            assert key in settings
        assert settings["estimator"]["eps"] == settings["eps"]
        assert 0 < settings["snapshots_scored"] < settings["snapshots"]
    assert set(report["variants"]["every_snapshot_scored"]) == set(FULL_CASES)


def test_scores_against_every_truth_side_by_side(quick_run):
    report = json.loads((quick_run[1] / "t.json").read_text())
    assert set(report["truths"]) == set(TRUTHS)
    assert set(report["settings"]["truths"]) == set(TRUTHS)
    # The stream-function cells exist for the Bickley jet only.
    assert set(report["truths"]["stream_function_cells"]) == {"bickley_jet"}
    for case in FULL_CASES:
        for truth in set(TRUTHS) - {"stream_function_cells"}:
            for operator in OPERATORS:
                assert set(report["truths"][truth][case][operator]) == set(METRICS)
        # The main table is the default truth's entry.
        assert report["truths"]["offline_final_lag"][case] == {
            op: report[case][op] for op in OPERATORS
        }
        agreement = report["settings"]["cases"][case]["truth_agreement_ari"]
        assert all(agreement[t][t] == 1.0 for t in agreement)
        # The transfer-operator truths are not the kernel operator's own sets.
        assert agreement["offline_final_lag"]["transfer_final_lag"] < 0.99
        assert report["settings"]["cases"][case]["truth_box_side"] > 0


def test_truth_option_switches_the_main_table(tmp_path):
    out = tmp_path / "t.json"
    argv = ["table1", "--quick", "--case", "double_gyre", "--no-progress", "--out", str(out)]
    assert main([*argv, "--truth", "transfer_time_averaged"]) == 0
    report = json.loads(out.read_text())
    assert report["settings"]["cases"]["double_gyre"]["truth"] == "transfer_time_averaged"
    entry = report["truths"]["transfer_time_averaged"]["double_gyre"]
    assert report["double_gyre"] == entry
    assert report["double_gyre"] != report["truths"]["offline_final_lag"]["double_gyre"]


def test_stream_function_cells_are_for_the_bickley_jet_only(tmp_path, caplog):
    argv = ["table1", "--quick", "--case", "double_gyre", "--out", str(tmp_path / "t.json")]
    assert main([*argv, "--no-progress", "--truth", "stream_function_cells"]) == 2
    assert "Bickley jet only: add --case bickley_jet" in caplog.text
    assert not (tmp_path / "t.json").exists()


def test_double_gyre_sets_are_found_even_at_quick_size(quick_run):
    """The gyre cores are found by both operators (measured ~0.93-0.95 ARI at this size)."""
    report = json.loads((quick_run[1] / "t.json").read_text())
    assert report["double_gyre"]["online"]["ari"] > 0.8
    assert report["double_gyre"]["offline"]["ari"] > 0.8


def test_figure_is_a_png(quick_run):
    data = (quick_run[1] / "t.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
