"""`swarm bench coverage --quick`: the JSON, the table and the figure, from a real run."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from swarm.app import bench_coverage as bench


def run_quick(tmp_path, *extra: str) -> tuple[dict, str]:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out, fig = tmp_path / "coverage.json", tmp_path / "coverage.png"
    args = parser.parse_args(["--quick", "--out", str(out), "--figure", str(fig), *extra])
    assert bench.run(args) == 0
    assert fig.stat().st_size > 10_000
    return json.loads(out.read_text()), str(fig)


@pytest.mark.slow
def test_static_and_adaptive_rows_on_the_double_gyre(tmp_path, capsys):
    results, _ = run_quick(tmp_path, "--flows", "double_gyre", "--arms", "static", "adaptive")
    flow = results["flows"]["double_gyre"]
    assert set(flow["arms"]) == {"static", "adaptive"}
    assert flow["fov_area_fraction"] == pytest.approx(bench.COVERAGE)
    n_snapshots = len(flow["times"])
    for arm in flow["arms"].values():
        ari = np.asarray(arm["ari"])
        assert ari.shape == (n_snapshots,) and np.all((ari >= -1) & (ari <= 1))
        assert arm["final_ari"] == pytest.approx(ari[-1])
        assert 0 <= arm["never_seen"] <= flow["particles"]
        assert 0 < arm["mean_seen_fraction"] <= bench.COVERAGE + 1e-9
    # The static arm never moves; the adaptive one moves within its speed limit.
    static = np.asarray(flow["arms"]["static"]["path_first_seed"])
    assert np.all(static == static[0])
    path = np.asarray(flow["arms"]["adaptive"]["path_first_seed"])
    steps = np.hypot(*np.diff(path, axis=0).transpose(2, 0, 1))
    assert steps.max() > 0 and steps.max() <= flow["max_speed"] * flow["dt"] + 1e-9
    target = flow["targets"]["adaptive"]
    assert target["gain"] == pytest.approx(target["adaptive_final"] - target["static_final"])
    assert target["met"] == (target["gain"] >= 0.1 or target["reached_in_half_the_horizon"])
    printed = capsys.readouterr().out
    assert "| double gyre | static |" in printed and "double gyre, adaptive: target" in printed


@pytest.mark.slow
def test_the_held_out_tank_and_the_measured_trust(tmp_path):
    results, _ = run_quick(tmp_path, "--flows", "tank", "--arms", "static", "adaptive")
    flow = results["flows"]["tank"]
    assert flow["units"] == {"length": "m", "time": "s"} and flow["dt"] == pytest.approx(5.0)
    assert flow["fov_area_fraction"] == pytest.approx(bench.COVERAGE)
    assert flow["arms"]["static"]["catch_rate_by_age_in_stale_times"] == [None]
    (trust,) = flow["arms"]["adaptive"]["catch_rate_by_age_in_stale_times"]
    assert [float(age) for age in trust] == list(bench.TRUST_AGES)
    assert all(0.0 <= rate <= 1.0 for rate in trust.values())
    assert "tank gyre, adaptive: target" in bench.table(results)


def test_an_arm_must_say_where_it_puts_the_need():
    with pytest.raises(ValueError, match="where must be one of last_seen, reckoned"):
        bench.Arm(True, "a typo", where="fields")
    assert (
        bench.ARM_SETTINGS["adaptive"].where == "field" and bench.ARM_SETTINGS["adaptive"].trusted
    )
    assert bench.ARM_SETTINGS["first_policy"] == bench.Arm(
        True, bench.ARM_SETTINGS["first_policy"].why
    )


def test_the_verdict_says_by_how_much_it_missed():
    times = np.linspace(0.1, 10.0, 100)
    static = np.linspace(0.0, 0.5, 100)
    later = bench.verdict(times, static, np.where(times < 8.0, 0.0, 0.55))
    assert not later["met"] and later["adaptive_reaches_static_final_at"] == pytest.approx(8.0)
    assert later["gain_short_by"] == pytest.approx(0.05)
    assert later["time_over_half_horizon"] == pytest.approx(3.0)
    early = bench.verdict(times, static, np.where(times < 4.0, 0.0, 0.5))
    assert early["met"] and early["reached_in_half_the_horizon"]
    higher = bench.verdict(times, static, np.full(100, 0.7))
    assert higher["met"] and higher["gain_met"]


def test_an_early_transient_reaches_but_does_not_stay():
    times = np.arange(1.0, 11.0)
    static = np.full(10, 0.3)
    transient = np.array([0.5, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.4, 0.4, 0.35])
    early = bench.verdict(times, static, transient)
    assert early["adaptive_reaches_static_final_at"] == 1.0 and early["met"]
    assert early["adaptive_stays_above_static_final_from"] == 8.0
    assert bench.stays_from(times, np.full(10, 0.5), 0.3) == 1.0
    assert bench.stays_from(times, np.append(np.full(9, 0.5), 0.1), 0.3) is None


def test_repeated_seeds_are_refused(tmp_path):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path / "x.json"), "--seeds", "1", "1"])
    with pytest.raises(ValueError, match="--seeds must be distinct"):
        bench.run(args)
