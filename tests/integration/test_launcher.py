"""`swarm up`: supervision with stand-in processes, the evaluation, and deploy/small.toml.

Stand-ins are ``[[process]]`` entries running small Python snippets next to a real
router, so supervision (prefixed output, clean stops, exit codes, Ctrl-C, escalation to
SIGTERM) is tested without the swarm's services. The end-to-end test runs
deploy/small.toml with the real world, observers, glider and fusion on a free port.
Waits are on output lines and exits with timeouts, never fixed sleeps.
"""

import io
import json
import logging
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from support import DEFAULT_TIMEOUT, REPO_ROOT, RunningProcess, swarm_command, tcp_endpoint

from robots import flows
from swarm.app import evaluation
from swarm.app import scenario as sc
from swarm.app.launcher import Launcher
from swarm.wire import schemas

# A service: says it is ready, prints a line with braces, exits 0 on SIGINT/SIGTERM.
SERVICE = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *a: sys.exit(0))
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
print("stand-in ready", flush=True)
print("a {brace} stays", flush=True)
while True:
    time.sleep(1)
"""

# Ignores SIGINT: the launcher must escalate to SIGTERM (default action: exit -15).
STUBBORN = """
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
print("stubborn ready", flush=True)
while True:
    time.sleep(1)
"""

# A service that also creates the file argv[1] once its handlers are in place.
SERVICE_FLAG = SERVICE.replace(
    'print("stand-in ready", flush=True)',
    'open(sys.argv[1], "w").close()\nprint("stand-in ready", flush=True)',
)

# Gets ready, then dies with exit code 3 (as a crash in the middle of a run) once the
# file argv[1] exists (so the other stand-in is sure to handle its SIGINT by then).
FAILING = """
import os, sys, time
print("failing ready", flush=True)
deadline = time.monotonic() + 60
while not os.path.exists(sys.argv[1]) and time.monotonic() < deadline:
    time.sleep(0.02)
print("failing: giving up", flush=True)
sys.exit(3)
"""

# Does its job and exits 0: fine for a oneshot.
ONESHOT = """
print("oneshot did its job", flush=True)
"""


def toml_string(text: str) -> str:
    return json.dumps(text)  # a JSON string is a valid TOML basic string


def write_scenario(path: Path, port: int, processes, **scenario) -> Path:
    lines = ["[scenario]", 'name = "standins"', f'router = "{tcp_endpoint(port)}"']
    lines += [f"{key} = {json.dumps(value)}" for key, value in scenario.items()]
    for p in processes:
        lines += ["", "[[process]]"]
        for key, value in p.items():
            lines.append(f"{key} = {json.dumps(value)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def snippet(name: str, code: str, **extra) -> dict:
    return {"name": name, "exec": ["{python}", "-c", code], **extra}


def run_in_process(path: Path, duration: float | None = None):
    """Run a scenario with the Launcher in this process; (result, output text)."""
    out = io.StringIO()
    result = Launcher(sc.load(path), duration=duration, out=out).run()
    return result, out.getvalue()


def by_name(summary) -> dict:
    return {p["name"]: p for p in summary["processes"]}


def assert_all_gone(summary) -> None:
    for p in summary["processes"]:
        if p["pid"] is not None:
            with pytest.raises(ProcessLookupError):
                os.kill(p["pid"], 0)


# --------------------------------------------------------------------------------------
# Supervision (stand-ins)


@pytest.mark.integration
def test_ctrl_c_stops_every_process_cleanly(tmp_path, free_port):
    path = write_scenario(
        tmp_path / "s.toml",
        free_port,
        [
            snippet("stand-in", SERVICE, ready="stand-in ready"),
            {"name": "ps", "swarm": "ps", "oneshot": True},  # lists the router, exits 0
        ],
        duration=60.0,
    )
    summary_file = tmp_path / "summary.json"
    launcher = RunningProcess(
        swarm_command("up", str(path), "--out", str(summary_file)), name="swarm up"
    )
    # The oneshot lists the router, then exits 0 (before the Ctrl-C, which it would not
    # survive cleanly: `swarm ps` has no SIGINT handler).
    launcher.wait_for_line(r"ps finished \(exit code 0\)", timeout=3 * DEFAULT_TIMEOUT)
    assert re.search(r"^ps +\| router +router", launcher.output, re.MULTILINE)
    if "all 3 processes ready" not in launcher.output:
        launcher.wait_for_line(r"all 3 processes ready", timeout=3 * DEFAULT_TIMEOUT)
    started = time.monotonic()
    assert launcher.stop(signal.SIGINT, timeout=3 * DEFAULT_TIMEOUT) == 0
    assert time.monotonic() - started < DEFAULT_TIMEOUT
    output = launcher.output
    assert "received SIGINT, stopping" in output
    assert "stand-in | stand-in ready" in output
    assert "stand-in | a {brace} stays" in output
    assert "router   | " in output  # names padded to one width
    summary = json.loads(summary_file.read_text())
    assert summary["scenario"] == "standins"
    assert summary["ended_by"] == "signal SIGINT"
    assert summary["fusion"] is None
    processes = by_name(summary)
    assert list(processes) == ["router", "stand-in", "ps"]
    assert [p["exit_code"] for p in processes.values()] == [0, 0, 0]
    assert all(p["ok"] for p in processes.values())
    assert processes["stand-in"]["signals"] == ["SIGINT"]
    assert processes["ps"]["signals"] == []  # it had finished by itself
    assert summary["exit_code"] == 0
    assert_all_gone(summary)


@pytest.mark.integration
def test_duration_ends_the_run_and_a_stubborn_process_is_terminated(tmp_path, free_port):
    path = write_scenario(
        tmp_path / "s.toml",
        free_port,
        [
            snippet("service", SERVICE, ready="stand-in ready"),
            snippet("stubborn", STUBBORN, ready="stubborn ready"),
            snippet("oneshot", ONESHOT, oneshot=True, ready="did its job"),
        ],
        until="duration",
        stop_grace=0.5,
    )
    result, output = run_in_process(path, duration=0.5)
    summary = result.summary
    assert summary["ended_by"] == "duration 0.5 s"
    processes = by_name(summary)
    assert processes["router"]["exit_code"] == 0
    assert processes["service"]["exit_code"] == 0 and processes["service"]["ok"]
    assert processes["oneshot"]["exit_code"] == 0 and processes["oneshot"]["ok"]
    stubborn = processes["stubborn"]
    assert stubborn["exit_code"] == -signal.SIGTERM
    assert stubborn["signals"] == ["SIGINT", "SIGTERM"]
    assert not stubborn["ok"] and "after SIGINT, SIGTERM" in stubborn["failure"]
    assert result.exit_code == 1 == summary["exit_code"]
    assert "oneshot  | oneshot did its job" in output
    assert summary["run_s"] >= 0.5
    assert_all_gone(summary)


@pytest.mark.integration
def test_a_process_that_dies_fails_the_run_and_the_others_are_stopped(tmp_path, free_port):
    flag = tmp_path / "service-ready"
    path = write_scenario(
        tmp_path / "s.toml",
        free_port,
        [
            snippet("service", SERVICE_FLAG, ready="stand-in ready", args=[str(flag)]),
            snippet("failing", FAILING, ready="failing ready", args=[str(flag)]),
        ],
        duration=60.0,
    )
    started = time.monotonic()
    result, output = run_in_process(path)
    assert time.monotonic() - started < 3 * DEFAULT_TIMEOUT  # not the 60 s duration
    assert result.exit_code == 1
    processes = by_name(result.summary)
    assert processes["failing"]["exit_code"] == 3
    assert processes["failing"]["failure"].startswith("exited with code 3")
    assert processes["failing"]["signals"] == []
    assert processes["service"]["exit_code"] == 0 and processes["service"]["ok"]
    assert processes["router"]["exit_code"] == 0
    assert "failing | failing: giving up" in output
    assert_all_gone(result.summary)


@pytest.mark.integration
def test_a_process_that_never_gets_ready_fails_the_start(tmp_path, free_port):
    path = write_scenario(
        tmp_path / "s.toml",
        free_port,
        [snippet("mute", SERVICE, ready="a line that never comes")],
        ready_timeout=0.5,
    )
    result, _ = run_in_process(path)
    assert result.exit_code == 1
    summary = result.summary
    assert summary["ended_by"].startswith("startup failed: not ready within 0.5 s: mute")
    mute = by_name(summary)["mute"]
    assert mute["failure"].startswith("not ready within 0.5 s")
    assert mute["exit_code"] is not None  # stopped (its code depends on how far it got)
    assert by_name(summary)["router"]["exit_code"] == 0
    assert summary["run_s"] is None
    assert_all_gone(summary)


# Holds a presence token (as a process started by another host's launcher would).
HOLDER = """
import signal, sys, threading
import zenoh
from swarm.wire.config import make_config
from swarm.wire.presence import declare_presence
signal.signal(signal.SIGINT, lambda *a: sys.exit(0))
with zenoh.open(make_config("client", connect=[sys.argv[1]])) as session:
    token = declare_presence(session, "observer", "elsewhere")
    print("holding", flush=True)
    threading.Event().wait()
"""


@pytest.mark.integration
def test_wait_for_waits_for_a_process_started_elsewhere(tmp_path, free_port):
    holder = snippet("holder", HOLDER, ready="holding", args=["{router}"])
    path = write_scenario(
        tmp_path / "s.toml",
        free_port,
        [holder],
        wait_for=["observer/elsewhere"],
        until="duration",
    )
    result, _ = run_in_process(path, duration=0.2)
    assert result.exit_code == 0, result.summary
    assert result.summary["ended_by"] == "duration 0.2 s"

    path = write_scenario(
        tmp_path / "s.toml", free_port, [], wait_for=["observer/nowhere"], ready_timeout=0.5
    )
    result, _ = run_in_process(path)
    assert result.exit_code == 1
    assert result.summary["ended_by"] == (
        "startup failed: wait_for: not present within 0.5 s: observer/nowhere"
    )
    assert by_name(result.summary)["router"]["exit_code"] == 0


def test_an_invalid_scenario_exits_2_naming_the_field(tmp_path, caplog):
    from swarm.cli import main

    path = tmp_path / "bad.toml"
    path.write_text('[scenario]\nname = "x"\nrouter = "tcp/127.0.0.1:1"\n[world]\nflow = "sea"\n')
    with caplog.at_level(logging.ERROR):
        assert main(["up", str(path)]) == 2
    assert "world.flow: expected one of" in caplog.text
    assert main(["up", str(tmp_path / "missing.toml")]) == 2


def test_dry_run_prints_the_command_lines(capsys):
    from swarm.cli import main

    assert main(["up", str(REPO_ROOT / "deploy" / "small.toml"), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("router: ") and lines[-1].startswith("world: ")
    assert any(line.startswith("observer/") for line in lines)


# --------------------------------------------------------------------------------------
# The evaluation's computations (no zenoh)


def test_percentiles_ms():
    assert evaluation.percentiles_ms(np.array([])) == {"p50": None, "p95": None, "max": None}
    out = evaluation.percentiles_ms(np.arange(1, 101, dtype=float))
    assert out["p50"] == pytest.approx(50.5) and out["max"] == 100.0
    assert out["p95"] == pytest.approx(95.05)


def sets_message(t, ids, labels, stamps, n_sets=3):
    return schemas.CoherentSets(
        t=t,
        step=1,
        ids=np.asarray(ids),
        labels=np.asarray(labels),
        eigenvalues=np.ones(n_sets),
        n_sets=n_sets,
        n_observed=len(ids),
        stamp=100.0,
        source_stamps=stamps,
    )


def test_recorder_latency_is_receive_time_minus_each_source_stamp():
    recorder = evaluation.Recorder()
    recorder.add_sets(sets_message(0.1, [0, 1, 2], [0, 1, 2], {"observer/a": 9.9}), 10.0)
    recorder.add_sets(
        sets_message(0.2, [0, 1, 2], [0, 1, 2], {"observer/a": 10.0, "glider/g": 10.1}), 10.2
    )
    assert recorder.sets_count == 2 and recorder.last_sets.t == 0.2
    assert sorted(recorder.latencies_ms()) == pytest.approx([100.0, 100.0, 200.0])


def truth_steps(n=60, steps=12, seed=0):
    flow = flows.DoubleGyre()
    x = flows.uniform_particles(flow, n, np.random.default_rng(seed))
    out = []
    for k in range(steps + 1):
        out.append(schemas.WorldTruth(t=0.1 * k, step=k, ids=np.arange(n), positions=x))
        x = flows.step(flow, x, 0.1 * k, 0.1)
    return out


def observation(t, ids):
    return schemas.ObservationBatch(
        observer="o",
        seq=0,
        t=t,
        stamp=0.0,
        ids=np.asarray(ids),
        positions=np.zeros((len(ids), 2)),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    )


def test_snapshot_steps_keep_the_steps_the_fusion_could_fuse():
    recorder = evaluation.Recorder()
    for truth in truth_steps(n=20, steps=6):
        recorder.add_truth(truth)
    # Observed: steps 0, 2, 4 (20 particles) and step 3 (5 particles: below min_observed).
    for k in (0, 2, 4):
        recorder.add_observation(observation(0.1 * k, range(20)))
    recorder.add_observation(observation(0.3, range(5)))
    counts = recorder.observed_counts()
    assert counts[evaluation._t_key(0.3)] == 5
    steps = evaluation.snapshot_steps(recorder.truth(), 0.4, counts, min_observed=10)
    assert [s.step for s in steps] == [0, 2, 4]
    steps = evaluation.snapshot_steps(recorder.truth(), 0.25, counts, min_observed=5)
    assert [s.step for s in steps] == [0, 2]
    # Nothing observed recorded: every step up to the final time.
    steps = evaluation.snapshot_steps(recorder.truth(), 0.3, {}, min_observed=10)
    assert [s.step for s in steps] == [0, 1, 2, 3]


def test_truth_trajectory_follows_ids_in_any_order():
    a = evaluation.TruthStep(0.0, 0, np.array([5, 3, 9]), np.array([[5.0, 0], [3, 0], [9, 0]]))
    b = evaluation.TruthStep(0.1, 1, np.array([9, 5]), np.array([[9.5, 0], [5.5, 0]]))
    kept, trajectory = evaluation.truth_trajectory([a, b], np.array([3, 9, 7, 5]))
    assert kept.tolist() == [3, 9, 5]  # 7 is not a world particle at the reference
    assert trajectory[0, :, 0].tolist() == [3.0, 9.0, 5.0]
    assert np.isnan(trajectory[1, 0]).all()  # 3 missing at step 1
    assert trajectory[1, 1:, 0].tolist() == [9.5, 5.5]


def test_ari_is_one_for_the_offline_labels_and_ignores_gliders():
    params = sc.EstimatorSpec(n_sets=3, n_features=40).estimator_params()
    truths = truth_steps()
    recorder = evaluation.Recorder()
    for truth in truths:
        recorder.add_truth(truth)
    trajectory = np.stack([t.positions for t in truths])
    labels = evaluation.offline_truth_labels(trajectory, params)
    permuted = (labels + 1) % 3  # label names do not matter
    glider = 2**40 + 7
    ids = [*range(60), glider]
    recorder.add_sets(sets_message(truths[-1].t, ids, [*permuted, 0], {"observer/o": 0.0}), 0.0)
    summary = evaluation.fusion_summary(recorder, params, 10, stats={"updates_published": 7})
    assert summary["ari_vs_offline_truth"] == pytest.approx(1.0)
    assert summary["updates_published"] == 7 and summary["updates_received"] == 1
    assert summary["evaluation"]["particles"] == 60
    assert summary["evaluation"]["snapshots"] == len(truths)
    # Labels that disagree score lower.
    recorder.add_sets(sets_message(truths[-1].t, range(60), np.arange(60) % 3, {}), 0.0)
    assert evaluation.fusion_summary(recorder, params, 10, None)["ari_vs_offline_truth"] < 0.5


def test_ari_is_none_without_sets_or_truth():
    recorder = evaluation.Recorder()
    summary = evaluation.fusion_summary(recorder, {}, 10, None)
    assert summary["ari_vs_offline_truth"] is None
    assert summary["evaluation"]["why_no_ari"] == "no coherent sets received"
    assert summary["latency_ms"] == {"p50": None, "p95": None, "max": None}
    recorder.add_sets(sets_message(1.0, [0, 1, 2], [0, 1, 2], {}), 0.0)
    why = evaluation.fusion_summary(recorder, {}, 10, None)["evaluation"]["why_no_ari"]
    assert why == "no world truth recorded"


# --------------------------------------------------------------------------------------
# End to end: deploy/small.toml with the real processes.


@pytest.mark.integration
def test_small_scenario_end_to_end(tmp_path, free_port):
    summary_file = tmp_path / "small.json"
    launcher = RunningProcess(
        swarm_command(
            "up",
            str(REPO_ROOT / "deploy" / "small.toml"),
            "--router",
            tcp_endpoint(free_port),
            "--duration",
            "40",
            "--out",
            str(summary_file),
        ),
        name="swarm up small",
    )
    code = launcher.wait(timeout=90.0)
    output = launcher.output
    assert code == 0, output
    summary = json.loads(summary_file.read_text())
    assert summary["scenario"] == "small"
    assert summary["ended_by"] == "done", output  # steps done, not the 40 s cap
    assert summary["duration_s"] > 0
    processes = by_name(summary)
    assert set(processes) == {
        "router",
        "fusion",
        "observer/south",
        "observer/north",
        "observer/centre",
        "glider/g1",
        "world",
    }
    for p in processes.values():
        assert p["exit_code"] == 0 and p["ok"], p
        assert {"name", "role", "exit_code"} <= set(p)
    fusion = summary["fusion"]
    assert fusion["updates_published"] > 0
    assert fusion["updates_received"] > 0
    assert fusion["ari_vs_offline_truth"] > 0.7, fusion  # measured 0.93
    latency = fusion["latency_ms"]
    assert 0 < latency["p50"] <= latency["p95"] <= latency["max"] < 5000
    stats = fusion["stats"]
    wanted = ("updates_published", "snapshots_assembled", "accepted", "rejected")
    wanted += ("late_dropped", "tracked_particles", "update_ms")
    for key in wanted:
        assert key in stats, key
    assert set(stats["update_ms"]) >= {"p50", "p95", "max"}
    assert fusion["evaluation"]["truth_steps_recorded"] == 41
    # Every process's output came through, prefixed.
    for name in processes:
        assert re.search(rf"^{re.escape(name)} +\| ", output, re.MULTILINE), name
