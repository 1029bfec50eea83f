"""`swarm bench estimator --quick`: the JSON it writes is complete, its numbers are sane,
the Nystrom solver agrees with the exact one, and the target flags follow the numbers."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import math

import numpy as np
import pytest

from estimator import benchmark
from swarm import cli

pytestmark = pytest.mark.slow

HAS_DEEPTIME = importlib.util.find_spec("deeptime") is not None
QUICK_SIZES = (300, 600)

ROW_FIELDS = {
    "n",
    "solver",
    "operator",
    "timed_updates",
    "update_ms_median",
    "update_ms_max",
    "reference_ms",
    "peak_mb",
    "peak_abs_mb",
    "baseline_mb",
    "blas_threads",
    "eigenvalues",
    "reference",
    "ari_vs_exact",
    "eig_err_vs_exact",
    "eigvec_cos_min",
}
SCALE_FIELDS = {
    "n",
    "solver",
    "snapshots",
    "updates",
    "t_end",
    "update_ms_median",
    "update_ms_p95",
    "update_ms_max",
    "reference_ms",
    "total_s",
    "peak_mb",
    "peak_abs_mb",
    "baseline_mb",
    "peak_reset",
    "precision",
    "floor_ms_median",
    "floor_ratio",
    "today_update_ms_median",
    "ari_vs_today_min",
    "ari_vs_today_mean",
    "ari_vs_today_final",
    "ari_today_rounded_min",
    "ari_today_rounded_final",
    "ari_today_rounded_at_worst",
    "eig_err_vs_today",
}
TARGET_NAMES = set(benchmark.TARGETS)


def positive(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """The quick benchmark run once through the CLI entry: (results, stdout)."""
    out = tmp_path_factory.mktemp("bench") / "b.json"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = cli.main(["bench", "estimator", "--quick", "--out", str(out)])
    assert code == 0
    return json.loads(out.read_text()), stdout.getvalue()


def rows(results, solver):
    return {row["n"]: row for row in results["comparison"] if row["solver"] == solver}


def test_layout(quick):
    results, _ = quick
    assert {"machine", "deeptime", "comparison", "scale", "targets", "settings"} <= set(results)
    assert {"cpu_count", "python", "numpy", "threadpools"} <= set(results["machine"])
    assert results["machine"]["cpu_count"] >= 1
    for row in results["comparison"]:
        assert ROW_FIELDS <= set(row), ROW_FIELDS - set(row)
    assert SCALE_FIELDS <= set(results["scale"])
    assert SCALE_FIELDS <= set(results["large"]) and results["large"]["n"] > results["scale"]["n"]
    assert set(results["targets"]) == TARGET_NAMES
    solvers = {"nystrom", "exact"} | ({"exact-offline", "deeptime-kcca"} if HAS_DEEPTIME else set())
    for solver in solvers:
        assert set(rows(results, solver)) == set(QUICK_SIZES), solver
    assert {row["solver"] for row in results["comparison"]} == solvers


def test_numbers_are_finite_and_positive(quick):
    results, _ = quick
    for row in results["comparison"]:
        for key in ("update_ms_median", "update_ms_max", "peak_abs_mb", "baseline_mb"):
            assert positive(row[key]), (row["solver"], row["n"], key, row[key])
        assert row["update_ms_median"] <= row["update_ms_max"]
        # The peak over the baseline: a high-water mark is never below the baseline.
        assert math.isfinite(row["peak_mb"]) and row["peak_mb"] >= 0
        assert row["peak_abs_mb"] == pytest.approx(row["baseline_mb"] + row["peak_mb"])
        assert row["timed_updates"] >= 1
        eigenvalues = row["eigenvalues"]
        assert len(eigenvalues) == 3
        assert all(positive(v) and v <= 1 + 1e-9 for v in eigenvalues), eigenvalues
        assert eigenvalues == sorted(eigenvalues, reverse=True)
    scale = results["scale"]
    assert scale["n"] == 2000 and scale["snapshots"] == 21 and scale["updates"] == 20
    for key in ("update_ms_median", "update_ms_p95", "update_ms_max", "total_s", "peak_abs_mb"):
        assert positive(scale[key]), (key, scale[key])
    assert scale["update_ms_median"] <= scale["update_ms_p95"] <= scale["update_ms_max"]
    assert scale["total_s"] * 1e3 >= scale["updates"] * scale["update_ms_median"] / 2


def test_nystrom_agrees_with_exact(quick):
    results, _ = quick
    exact = rows(results, "exact")
    for n, row in rows(results, "nystrom").items():
        assert row["reference"] == "exact"
        assert row["ari_vs_exact"] >= 0.9, (n, row["ari_vs_exact"])
        assert 0 <= row["eig_err_vs_exact"] <= 1e-2, (n, row["eig_err_vs_exact"])
        measured = max(
            abs(a - b) for a, b in zip(row["eigenvalues"], exact[n]["eigenvalues"], strict=True)
        )
        assert row["eig_err_vs_exact"] == pytest.approx(measured, abs=1e-15)
        assert exact[n]["ari_vs_exact"] is None  # the reference itself


@pytest.mark.skipif(not HAS_DEEPTIME, reason="deeptime (optional, .[bench]) not installed")
def test_deeptime_matches_exact_offline(quick):
    """deeptime's KernelCCA and our exact solver run offline with centring and the same
    unscaled epsilon compute the same operator: same eigenvalues and eigenvectors."""
    results, _ = quick
    assert results["deeptime"] not in (None, "not installed")
    for n, row in rows(results, "deeptime-kcca").items():
        assert row["reference"] == "exact-offline"
        assert row["eig_err_vs_exact"] <= 1e-8, (n, row["eig_err_vs_exact"])
        assert row["eigvec_cos_min"] >= 1 - 1e-6, (n, row["eigvec_cos_min"])
        assert row["ari_vs_exact"] >= 0.99, (n, row["ari_vs_exact"])
        assert -1 <= row["ari_transform_vs_exact"] <= 1


def test_the_floor_times_the_gaussian_block_and_its_product():
    """The floor does the work it is named for, whatever its memory held before."""
    rng = np.random.default_rng(3)
    floor = benchmark.FloorBlock(50, 8)
    for snapshot in rng.uniform(0.0, 2.0, size=(2, 50, 2)):
        assert floor.seconds(snapshot, sigma=0.75) > 0.0
    gaps = snapshot[:, None, :] - snapshot[None, :8, :]
    block = np.exp(-(gaps**2).sum(axis=2) / (2 * 0.75**2))
    np.testing.assert_allclose(floor.product, block.T @ block, rtol=1e-12)


def test_targets_follow_the_measurements(quick):
    results, _ = quick
    targets = results["targets"]
    for name, target in targets.items():
        assert isinstance(target["met"], bool), name
        assert target["op"] in ("<=", ">=")
        assert math.isfinite(target["measured"]) and math.isfinite(target["target"])
        expected = (
            target["measured"] <= target["target"]
            if target["op"] == "<="
            else target["measured"] >= target["target"]
        )
        assert target["met"] == expected, name
    nystrom = rows(results, "nystrom").values()
    scale = results["scale"]
    assert targets["scale_update_ms_median"]["measured"] == scale["update_ms_median"]
    assert targets["scale_peak_mb"]["measured"] == scale["peak_abs_mb"]
    assert targets["nystrom_ari_vs_exact"]["measured"] == min(r["ari_vs_exact"] for r in nystrom)
    assert targets["nystrom_eig_err_vs_exact"]["measured"] == max(
        r["eig_err_vs_exact"] for r in nystrom
    )
    large = results["large"]
    assert targets["scale_floor_ratio"]["measured"] == scale["floor_ratio"]
    assert scale["floor_ratio"] == pytest.approx(
        scale["update_ms_median"] / scale["floor_ms_median"]
    )
    assert targets["large_update_ms_median"]["measured"] == large["update_ms_median"]
    assert targets["large_update_ms_median"]["n"] == large["n"]
    # The bars, at the paper's scale and five times it.
    assert targets["scale_update_ms_median"]["target"] == 20.0
    assert targets["scale_update_ms_p95"]["target"] == 30.0
    assert targets["scale_floor_ratio"]["target"] == 1.0
    assert targets["large_update_ms_median"]["target"] == 100.0
    assert targets["large_peak_mb"]["target"] == 2048
    assert targets["nystrom_ari_vs_exact"]["target"] == 0.98


def test_the_default_is_held_to_todays_solver(quick):
    """The quick run's labels against today's arithmetic and clustering: the same sets by
    the end (the quick run stops at t = 2, while the sets still form: single snapshots
    can differ more), and the comparison is not with itself (today's runs in double)."""
    results, _ = quick
    for run in (results["scale"], results["large"]):
        assert run["ari_vs_today_min"] <= run["ari_vs_today_mean"] <= 1.0
        assert run["ari_vs_today_mean"] >= 0.98 and run["ari_vs_today_final"] >= 0.99
        assert 0.0 < run["eig_err_vs_today"] < 1e-3
        # today's agreement with itself on its positions rounded to float32
        assert 0.0 < run["ari_today_rounded_min"] <= run["ari_today_rounded_at_worst"] <= 1.0
        assert run["ari_today_rounded_final"] >= 0.99


def test_prints_the_markdown_table(quick):
    _, stdout = quick
    assert "| n | solver |" in stdout
    assert "| target | bound | measured | met |" in stdout
    for name in TARGET_NAMES:
        assert name in stdout


def test_without_deeptime_records_not_installed(monkeypatch):
    """deeptime is optional: without it the benchmark still runs and says so."""
    monkeypatch.setattr(benchmark, "_deeptime_version", lambda: None)
    settings = benchmark.Settings(
        comparison_sizes=(120,), timing_updates=2, scale_n=200, scale_snapshots=3
    )
    results = benchmark.run_benchmark(settings)
    assert results["deeptime"] == "not installed"
    assert {row["solver"] for row in results["comparison"]} == {"nystrom", "exact"}
    assert set(results["targets"]) == TARGET_NAMES
    assert "not installed" in benchmark.markdown(results)
    json.dumps(results)  # serialisable as is
