"""`swarm bench confidence` at a small size: the table, the JSON and the figure of one
command, and a usage error for a bad temperature. A real process."""

from __future__ import annotations

import json
import subprocess

from support.processes import REPO_ROOT, swarm_command


def bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        swarm_command("bench", "confidence", *args),
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_one_command_prints_writes_and_draws_the_calibration(tmp_path):
    out, figure = tmp_path / "c.json", tmp_path / "c.png"
    result = bench(
        "--quick", "--case", "double_gyre", "--case", "tank", "--no-progress",
        "--out", str(out), "--figure", str(figure),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "| flow | truth | pooled | confidence | d1 |" in result.stdout
    assert "| double gyre | offline_final_lag | scored | boundary_softmax |" in result.stdout
    assert "| tank gyre | online_final | second_half | boundary_softmax |" in result.stdout
    assert "| tank gyre | offline_final_lag | scored | label_persistence |" in result.stdout
    report = json.loads(out.read_text())
    assert set(report) == {"double_gyre", "tank", "settings"}
    assert set(report["tank"]) == {"offline_final_lag", "online_final"}
    table = report["double_gyre"]["offline_final_lag"]["scored"]["boundary_softmax"]
    assert len(table["disagreement"]) == 10 and sum(table["count"]) > 10_000
    assert table["mean_confidence"] == sorted(table["mean_confidence"])
    assert report["settings"]["cases"]["double_gyre"]["confidence_ms_median"] > 0
    by_time = table["surest_decile_disagreements_by_time"]
    assert len(by_time["edges"]) == 5 and len(by_time["counts"]) == 4
    per_snapshot = report["tank"]["online_final"]["per_snapshot"]
    assert len(per_snapshot["t"]) == len(per_snapshot["disagreement"]) > 10
    assert per_snapshot["disagreement"][-1] == 0.0  # the last snapshot is its own end
    assert figure.stat().st_size > 10_000


def test_a_temperature_that_is_not_positive_is_a_usage_error(tmp_path):
    result = bench("--quick", "--temperature", "0", "--out", str(tmp_path / "c.json"))
    assert result.returncode == 2
    assert "--temperature must be positive" in result.stderr
