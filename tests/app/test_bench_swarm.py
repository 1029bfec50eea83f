"""`swarm bench swarm`: the helpers on made-up samples, and one real ``--quick`` run whose
JSON must be complete, finite and consistent (with itself and with the scenario)."""

from __future__ import annotations

import json
import math
import os
import subprocess

import pytest
from support import REPO_ROOT, swarm_command

from estimator.stages import STAGES
from swarm.app import bench_swarm as bm
from swarm.app import bench_swarm_analysis as analysis
from swarm.app import scenario as sc
from swarm.app.bench import TARGETS as BENCH_TARGETS

QUICK_TIMEOUT = 120.0  # generous: a loaded 2-core machine; the run takes ~12 s


# --------------------------------------------------------------------------------------
# Helpers, without zenoh


def test_registered_as_a_bench_target():
    assert BENCH_TARGETS["swarm"][0] == "swarm.app.bench_swarm"


def test_slope_per_min_of_a_line():
    slope = analysis.slope_per_min
    times = [0.0, 30.0, 60.0, 90.0]
    assert slope(times, [5.0 + 2.0 * t / 60.0 for t in times]) == pytest.approx(2.0)
    assert slope([1.0], [3.0]) is None
    assert slope([1.0, 1.0], [3.0, 4.0]) is None


@pytest.mark.parametrize(
    ("line", "kind", "expected"),
    [
        pytest.param(
            "2026 estimator.services.fusion INFO status: updates=7 snapshots=8 accepted=24 "
            "rejected=1 late=0 tracked=950 live=glider/g1,observer/se backlog=3",
            "fusion_status",
            {"updates": 7, "snapshots": 8, "backlog": 3, "rejected": 1, "tracked": 950},
            id="fusion-status",
        ),
        pytest.param(
            "robots.observer INFO observer sw stopped: 81 batches published, 80 truths "
            "received, rejected {'queue_full': 1}",
            "sensor_stopped",
            {"role": "observer", "id": "sw", "published": 81, "received": 80},
            id="observer-stopped",
        ),
        pytest.param(
            "robots.glider INFO glider g1 stopped: 81 fixes published, 81 truths received "
            "(2 superseded), rejected {}",
            "sensor_stopped",
            {"role": "glider", "id": "g1", "superseded": 2, "rejected": "{}"},
            id="glider-stopped",
        ),
        pytest.param(
            "robots.world INFO world stopped (id world): published 81 truths",
            "world_stopped",
            {"published": 81},
            id="world-stopped",
        ),
    ],
)
def test_parse_line(line, kind, expected):
    parsed = analysis.parse_line(line)
    assert parsed is not None and parsed[0] == kind
    assert expected.items() <= parsed[1].items()


def test_parse_line_ignores_other_lines():
    line = "fusion ready (id fusion, 3 sets, window 5, min observed 10)"
    assert analysis.parse_line(line) is None


def test_output_tap_keeps_parsed_lines_and_forwards_everything():
    import io

    forward = io.StringIO()
    tap = bm.OutputTap(forward)
    tap.write("world    | robots.world INFO world stopped (id world): published 5 truths\n")
    tap.write("router   | something else\n")
    assert forward.getvalue().count("\n") == 2
    [(_, name, kind, data)] = tap.snapshot()
    assert (name, kind, data) == ("world", "world_stopped", {"published": 5})


def test_key_classes_and_table_order_come_from_the_role_table():
    assert analysis.KEY_CLASSES == {
        "truth": "truth",
        "observer": "observations",
        "glider": "fixes",
        "drifter": "drifter fixes",
        "sets": "sets",
    }
    names = ["bench", "fusion", "glider/g1", "observer/sw", "world", "router", "observer/se"]
    assert sorted(names, key=analysis.process_order) == [
        "router",
        "world",
        "observer/se",
        "observer/sw",
        "glider/g1",
        "fusion",
        "bench",
    ]


def test_targets_follow_the_numbers():
    bounds = {name: bound for name, (bound, _) in analysis.TARGETS.items()}
    measured = {name: bound * 0.5 for name, bound in bounds.items()}
    measured["memory_slope_mb_per_min"] = 10.0
    measured["lag_slope_steps_per_min"] = None
    targets = analysis.evaluate_targets(measured)
    assert targets["latency_p95_beyond_update_ms"]["met"] is True
    assert targets["memory_slope_mb_per_min"]["met"] is False
    assert targets["lag_slope_steps_per_min"]["met"] is False  # not measured: not met
    assert all(t["judged"] for t in targets.values())


def test_a_run_too_short_for_a_slope_does_not_judge_it():
    measured = {"latency_p95_beyond_update_ms": 10.0, "memory_slope_mb_per_min": 50.0}
    measured["lag_slope_steps_per_min"] = 0.0
    targets = analysis.evaluate_targets(measured, steady_s=6.0)
    assert targets["latency_p95_beyond_update_ms"]["met"] is True
    for name in ("memory_slope_mb_per_min", "lag_slope_steps_per_min"):
        assert targets[name]["met"] is None and not targets[name]["judged"]
        assert targets[name]["why"] == "6 s of steady run, 60 s needed"
        assert analysis.verdict(targets[name]) == "not judged (6 s of steady run, 60 s needed)"
    long_enough = analysis.evaluate_targets(measured, steady_s=120.0)
    assert long_enough["memory_slope_mb_per_min"]["met"] is False


def test_bench_scenario_quick_sizes():
    base = sc.load(bm.DEFAULT_SCENARIO)
    s = bm.bench_scenario(base, bm.Settings.quick_run(), "tcp/127.0.0.1:1234")
    assert s.world.particles == 2000 and s.world.steps == 80
    assert [o.id for o in s.observers] == [o.id for o in base.observers[:2]]
    assert len(s.gliders) == 1
    assert s.router_endpoint == "tcp/127.0.0.1:1234" and s.until == "done"
    full = bm.bench_scenario(base, bm.Settings(), "tcp/127.0.0.1:1234")
    assert full.world.particles == 20_000 and full.world.steps == 1300
    assert len(full.observers) == 4
    assert 0.5 < analysis.coverage(full) < 1.0  # overlapping, not covering everything


def test_the_monitor_times_the_sets_own_transit():
    import numpy as np

    from swarm.app.evaluation import Recorder
    from swarm.wire import schemas

    sets = schemas.CoherentSets(
        t=1.0, step=2, ids=np.arange(3), labels=np.array([0, 1, 0]),
        eigenvalues=np.array([1.0, 0.9]), n_sets=2, n_observed=3, stamp=100.0,
        source_stamps={"observer/a": 99.9, "glider/g": 99.95},
    )  # fmt: skip
    recorder = Recorder()
    recorder.add_sets(sets, received=100.01)
    assert recorder.latencies_ms() == pytest.approx([110.0, 60.0])
    assert recorder.sets_transit_ms() == pytest.approx([10.0])


def test_no_shm_reaches_every_process_and_the_table():
    base = sc.load(bm.DEFAULT_SCENARIO)
    plain = bm.bench_scenario(base, bm.Settings(), "tcp/127.0.0.1:1234")
    apart = bm.bench_scenario(base, bm.Settings(no_shm=True), "tcp/127.0.0.1:1234")
    assert "--no-shm" not in plain.zenoh_args and "--no-shm" in apart.zenoh_args
    assert analysis.describe(plain)["shared_memory"] is True
    assert analysis.describe(apart)["shared_memory"] is False
    plans = sc.plan(apart)
    assert plans and all("--no-shm" in p.argv for p in plans), plans
    assert not any("--no-shm" in p.argv for p in sc.plan(plain))


def test_settings_are_checked():
    with pytest.raises(ValueError, match="warmup"):
        bm.Settings(seconds=5.0, warmup=5.0)
    with pytest.raises(ValueError, match="sample_every"):
        bm.Settings(sample_every=0.0)


def test_read_proc_of_this_process_and_of_none():
    assert bm.read_rss_mb(os.getpid()) > 1.0
    assert bm.read_cpu_s(os.getpid()) > 0.0
    assert bm.read_rss_mb(2**22 + 12345) is None  # above the kernel's pid_max default


def test_analyse_made_up_samples():
    """A steady swarm: memory flat but for one process growing 3 MiB/min, lag constant."""
    base = sc.load(bm.DEFAULT_SCENARIO)
    settings = bm.Settings(seconds=20.0, warmup=4.0, sample_every=1.0)
    scenario = bm.bench_scenario(base, settings, "tcp/127.0.0.1:1234")
    samples = [
        analysis.Sample(
            t=float(t),
            rss_mb={"router": 100.0, "fusion": 200.0 + 3.0 * t / 60.0, "bench": 50.0 + t},
            cpu_s={"router": 0.1 * t, "fusion": 0.5 * t},
            traffic={"truth": {"messages": 10 * t, "bytes": 1000 * t}},
            world_t=0.1 * 10 * t,
            sets_t=0.1 * (10 * t - 2),
            latencies=10 * t,
        )
        for t in range(21)
    ]
    out = analysis.analyse(
        warmup=settings.warmup,
        scenario=scenario,
        samples=samples,
        events=[(100.5, "fusion", "fusion_status", {"backlog": 1})],
        started_at=100.0,
        world_done_at=120.0,
        latencies_ms=[5.0] * 40 + [20.0] * 170,
        final_traffic=None,
        summary={"fusion": {"stats": {"update_ms": {"p50": 4.0}}}},
    )
    assert out["latency_ms"]["steady"]["count"] == 170  # from the first sample at 4 s
    assert out["latency_ms"]["p95_beyond_update"] == pytest.approx(16.0)
    assert out["memory_mb"]["fusion"]["slope_mb_per_min"] == pytest.approx(3.0)
    assert out["memory_mb"]["router"]["slope_mb_per_min"] == pytest.approx(0.0, abs=1e-9)
    assert out["memory_worst_process"] == "fusion"  # the bench process is not judged
    assert out["targets"]["memory_slope_mb_per_min"]["measured"] == pytest.approx(3.0)
    assert out["traffic"]["truth"]["messages_per_s"] == pytest.approx(10.0)
    assert out["traffic"]["sets"]["messages"] == 0
    assert out["cpu_percent"]["fusion"] == pytest.approx(50.0)
    lag = out["backlog"]["lag_steps"]
    assert lag["mean"] == pytest.approx(2.0)
    assert lag["slope_steps_per_min"] == pytest.approx(0.0, abs=1e-9)
    lag_target = out["targets"]["lag_slope_steps_per_min"]
    assert lag_target["met"] is None  # the world ran 20 s: too short to judge a slope
    assert lag_target["why"] == f"{20 - settings.warmup:.0f} s of steady run, 60 s needed"
    assert out["targets"]["latency_p95_beyond_update_ms"]["met"] is True
    assert out["latency_ms"]["stages"] == {
        "sets_to_monitor": analysis.percentiles([]),
        "released_by": {},
    }


def test_stage_table_follows_the_fusion_stats():
    """The fusion's stages and the sets' transit, in the JSON and in their own table."""
    from estimator.stages import StageClock

    clock = StageClock()
    for key in range(20):
        base = float(key)
        clock.arrived(key, base, base + 0.002, base + 0.003)
        clock.arrived(key, base + 0.001, base + 0.020, base + 0.021)
        clock.released(key, base + 0.025, "complete")
        clock.finished(key, base + 0.026, base + 0.026 + 0.002 * key, base + 0.031 + 0.002 * key)
    stages = dict(sorted(clock.summary().items()))  # as the stats file has them
    out = analysis.stage_summary(stages, [4.0, 6.0, 8.0])
    assert list(out)[: len(STAGES)] == list(STAGES)
    assert out["wait_for_sources"]["p50"] == pytest.approx(18.0)
    assert out["update"]["max"] == pytest.approx(38.0)
    assert out["sets_to_monitor"] == {"p50": 6.0, "p95": pytest.approx(7.8), "max": 8.0, "count": 3}
    assert out["released_by"] == {"complete": 20}

    base = sc.load(bm.DEFAULT_SCENARIO)
    settings = bm.Settings(seconds=20.0, warmup=4.0, sample_every=1.0)
    scenario = bm.bench_scenario(base, settings, "tcp/127.0.0.1:1234")
    results = analysis.analyse(
        warmup=settings.warmup,
        scenario=scenario,
        samples=[],
        events=[],
        started_at=None,
        world_done_at=None,
        latencies_ms=[30.0] * 10,
        final_traffic=None,
        summary={"fusion": {"stats": {"update_ms": {"p50": 4.0}, "stages_ms": stages}}},
        sets_transit_ms=[4.0, 6.0, 8.0],
    )
    assert results["latency_ms"]["stages"] == out
    machine = {"cpus": 2, "loadavg_at_start": None}
    table = analysis.markdown(
        {**results, "scenario": analysis.describe(scenario), "machine": machine}
    )
    assert "where the time goes (ms, whole run; released: complete 20)" in table
    assert "| wait_for_sources | 18.0 | 18.0 | 18.0 |" in table
    assert "| sets_to_monitor | 6.0 | 7.8 | 8.0 |" in table


# --------------------------------------------------------------------------------------
# One real run


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@pytest.mark.slow
@pytest.mark.integration
def test_quick_run_writes_consistent_results(tmp_path):
    out = tmp_path / "bench_swarm.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run(
        swarm_command("bench", "swarm", "--quick", "--out", str(out)),
        cwd=REPO_ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=QUICK_TIMEOUT,
    )
    assert done.returncode == 0, done.stderr[-5000:]
    r = json.loads(out.read_text())

    # The run itself
    assert r["benchmark"] == "swarm" and r["quick"] is True
    assert r["run"]["exit_code"] == 0 and r["run"]["ended_by"] == "done"
    assert all(p["ok"] for p in r["run"]["processes"])
    s = r["scenario"]
    assert (s["particles"], len(s["observers"]), len(s["gliders"])) == (2000, 2, 1)
    steps = s["steps"]

    # Latency
    lat = r["latency_ms"]
    for part in ("steady", "all"):
        row = lat[part]
        assert all(_finite(row[k]) for k in ("p50", "p95", "max")), row
        assert 0 < row["p50"] <= row["p95"] <= row["max"]
    assert 0 < lat["steady"]["count"] <= lat["all"]["count"]
    assert _finite(lat["update_ms"]["p50"]) and lat["update_ms"]["p50"] > 0
    assert lat["p95_beyond_update"] == pytest.approx(lat["steady"]["p95"] - lat["update_ms"]["p50"])
    stages = lat["stages"]
    for name in (*STAGES, "sets_to_monitor"):  # every stage measured, in pipeline order
        row = stages[name]
        assert row["count"] > 0 and all(_finite(row[k]) for k in ("p50", "p95", "max")), name
        assert row["p50"] <= row["p95"] <= row["max"], name
    assert sum(stages["released_by"].values()) == stages["update"]["count"]
    # the fusion's part of a source's latency is below the monitor's whole latency
    assert stages["in_fusion"]["p50"] <= lat["all"]["p50"]

    # Traffic
    assert set(r["traffic"]) == {"truth", "observations", "fixes", "sets"}  # no drifter here
    for name, row in r["traffic"].items():
        assert row["messages"] > 0 and row["bytes"] >= row["messages"], name
        assert _finite(row["messages_per_s"]) and row["messages_per_s"] > 0, name
        assert _finite(row["bytes_per_s"]) and row["bytes_per_s"] > 0, name
    rate = s["rate_hz"]
    assert r["traffic"]["truth"]["messages_per_s"] <= 2 * rate
    # a truth holds every particle; one observer's batch only what it sees
    assert r["traffic"]["truth"]["mean_bytes"] > r["traffic"]["observations"]["mean_bytes"]

    # Snapshots
    snap = r["snapshots"]
    assert snap["world_steps_planned"] == steps + 1
    assert snap["world_steps_published"] == steps + 1
    assert r["traffic"]["truth"]["messages"] == snap["truths_received_by_monitor"]
    assert snap["truths_received_by_monitor"] <= snap["world_steps_published"]
    assert 2 <= snap["snapshots_fused"] <= snap["world_steps_published"]
    assert snap["snapshots_dropped"] == snap["world_steps_published"] - snap["snapshots_fused"]
    assert snap["sets_received_by_monitor"] <= snap["updates_published"]
    assert snap["updates_published"] <= snap["snapshots_fused"]
    assert set(snap["sensors"]) == {"observer/sw", "observer/se", "glider/g1"}
    for row in snap["sensors"].values():
        assert row["received"] <= snap["world_steps_published"]
    assert isinstance(snap["rejected"], dict) and snap["late_dropped"] >= 0

    # Memory and CPU
    expected = {"router", "world", "observer/sw", "observer/se", "glider/g1", "fusion", "bench"}
    assert set(r["memory_mb"]) == expected
    for name, m in r["memory_mb"].items():
        assert all(_finite(m[k]) and m[k] > 0 for k in ("start", "end", "max")), name
        assert m["max"] >= max(m["start"], m["end"]), name
        assert _finite(m["slope_mb_per_min"]), name
    assert r["memory_worst_process"] in expected - {"bench"}
    assert all(v is None or (_finite(v) and v >= 0) for v in r["cpu_percent"].values())

    # Backlog
    lag = r["backlog"]["lag_steps"]
    assert lag["series"] and all(_finite(v) for _, v in lag["series"])
    assert _finite(lag["slope_steps_per_min"])
    assert r["backlog"]["unprocessed_at_exit"] >= 0

    # Targets: the flags follow the numbers
    assert set(r["targets"]) == set(analysis.TARGETS)
    for name, t in r["targets"].items():
        assert _finite(t["measured"]), name
        if name in analysis.MIN_STEADY_S:  # a quick run is too short to judge a slope
            assert t["met"] is None and "not judged" in analysis.verdict(t), name
        else:
            assert t["met"] == (t["measured"] <= t["target"]), name
    worst = r["memory_mb"][r["memory_worst_process"]]["slope_mb_per_min"]
    assert r["targets"]["memory_slope_mb_per_min"]["measured"] == pytest.approx(worst)

    # The markdown table on stdout (and nothing else there)
    assert done.stdout.lstrip().startswith("2,000 particles")
    for name in analysis.TARGETS:
        assert f"| {name} |" in done.stdout
    assert "| fusion |" in done.stdout and " | " not in done.stdout.splitlines()[0]
