"""`swarm bench soak`'s pure parts: the kill schedule and the analysis (no processes)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from swarm.app import bench, soak, soak_analysis
from swarm.app.attacks import ATTACKS, parse_attacks
from swarm.app.soak import SoakSettings, attack_schedule, kill_schedule
from swarm.app.soak_analysis import (
    ATTACK_SETTLE_S,
    AttackRun,
    PlannedAttack,
    analyse,
    memory_over_time,
    updates_lost,
)

VICTIMS = ["fusion", "observer/sw", "observer/se", "glider/g1"]


def test_the_schedule_is_seeded_spaced_and_clear_of_the_start_and_end():
    settings = SoakSettings(minutes=10, kill_every=20.0, warmup=15.0)
    a = kill_schedule(VICTIMS, settings, np.random.default_rng(4))
    assert a == kill_schedule(VICTIMS, settings, np.random.default_rng(4))
    assert a != kill_schedule(VICTIMS, settings, np.random.default_rng(5))
    times = [k.at for k in a]
    assert times == sorted(times) and times[0] >= 15.0 + 10.0
    assert times[-1] < 600.0 - soak.TAIL_S
    gaps = np.diff(times)
    assert (gaps >= 10.0 + 0.5).all() and 20 <= len(a) <= 40
    assert {k.victim for k in a} == set(VICTIMS)
    assert all(0.5 <= k.down <= 3.0 for k in a)
    assert kill_schedule([], settings, np.random.default_rng(0)) == []


def test_the_victims_are_the_sensor_roles_and_the_fusion():
    assert soak.VICTIM_ROLES == ("observer", "glider", "drifter", "fusion")


def test_updates_lost_are_the_steps_without_sets_grouped_in_gaps():
    truth = [k * 0.1 for k in range(20)]
    sets = [k * 0.1 for k in (2, 3, 4, 7, 8, 12, 13, 14, 15, 16, 17, 18, 19)]
    lost = updates_lost(truth, sets, 0.1)
    assert lost["steps"] == 18 and lost["lost"] == 5  # 5, 6, 9, 10, 11; before 2 not counted
    assert lost["gaps"] == [[0.5, 0.6], [0.9, 1.1]]
    assert lost["fraction"] == pytest.approx(5 / 18, abs=1e-6)
    assert updates_lost(truth, [], 0.1)["lost"] is None


def test_memory_is_followed_by_name_across_restarts():
    samples = [(float(t), {"fusion": 200.0 + t, "observer/sw": 140.0}) for t in range(0, 120, 2)]
    samples.append((120.0, {"observer/sw": 140.0}))  # the fusion is down for this sample
    out = memory_over_time(samples, warmup=10.0)
    assert list(out) == ["observer/sw", "fusion"]
    assert out["fusion"]["slope_mb_per_min"] == pytest.approx(60.0)
    assert out["observer/sw"]["slope_mb_per_min"] == pytest.approx(0.0, abs=1e-9)
    assert out["fusion"]["start"] == 210.0 and out["fusion"]["max"] == 318.0


def test_registered_as_a_bench_target_with_its_options():
    assert bench.TARGETS["soak"][0] == "swarm.app.soak"
    module, parser = bench.target_parser("soak")
    args = parser.parse_args(["--minutes", "10", "--out", "x.json", "--seed", "3"])
    settings = module.settings_from_args(args)
    assert settings.minutes == 10 and settings.seed == 3 and not settings.quick
    quick = module.settings_from_args(parser.parse_args(["--quick", "--out", "x.json"]))
    assert quick.quick and quick.particles == 2000
    with pytest.raises(ValueError):
        SoakSettings(minutes=0)
    assert isinstance(parser, argparse.ArgumentParser)


def test_attacks_fill_the_time_the_kills_leave_free_in_turn():
    settings = SoakSettings(minutes=10, kill_every=40.0, warmup=15.0, attacks=tuple(ATTACKS))
    kills = kill_schedule(VICTIMS, settings, np.random.default_rng(4))
    plan = attack_schedule(kills, settings.attacks, settings)
    assert [a.name for a in plan[: len(ATTACKS)]] == list(ATTACKS)  # each in turn
    assert plan[0].at == 15.0
    for attack in plan:
        window = ATTACKS[attack.name].seconds + ATTACK_SETTLE_S
        for kill in kills:  # clear of every kill and its recovery
            assert (
                attack.at + window <= kill.at or attack.at >= kill.at + kill.down + soak.RECOVERY_S
            )
        assert attack.at + window <= 600.0 - soak.TAIL_S
    assert attack_schedule(kills, (), settings) == []


def test_parse_attacks_names_the_unknown_one():
    assert parse_attacks("all") == tuple(ATTACKS)
    assert parse_attacks("none") == ()
    assert parse_attacks("stall_fusion, query_flood") == ("stall_fusion", "query_flood")
    with pytest.raises(ValueError, match="unknown attack nuke"):
        parse_attacks("stall_fusion,nuke")


def _runs(*rows):
    return [
        AttackRun(PlannedAttack(at, name), ATTACKS[name].bar, 100.0 + at, at, 100.0 + at, at)
        for at, name in rows
    ]


def test_attack_windows_are_judged_by_their_bar():
    dt = 0.1
    truth = [(100.0 + k * dt, k * dt) for k in range(600)]  # heard at 100 + t
    delay = {k: 0.05 for k in range(600)}
    delay.update({k: 0.5 for k in range(100, 150)})  # a flood at t=10 slows the sets 10x
    lost = set(range(305, 310))  # five steps lost after the stall at t=30
    sets = [(100.0 + k * dt + delay[k], k * dt, ()) for k in range(600) if k not in lost]
    runs = _runs((10.0, "garbage_flood"), (20.0, "future_times"), (30.0, "stall_fusion"))
    out = analyse(
        kill_every=20.0, warmup=0.0, dt=dt, sources=set(), planned=0, kills=[],
        unexpected=[], samples=[], truth=truth, sets=sets, monitor_rejected=0, t0=100.0,
        stats=None, replays=0, resumes=0, attacks=runs,
    )["attacks"]  # fmt: skip
    assert out["quiet_p95_latency_s"] == pytest.approx(0.05, abs=1e-6)
    flood, future, stall = out["list"]
    assert flood["steps"] == 51 and flood["lost"] == 0 and not flood["met"]  # 10x latency
    assert flood["p95_latency_s"] == pytest.approx(0.5, abs=1e-6)
    assert future["met"] and future["lost"] == 0
    assert stall["lost"] == 5 and not stall["met"]  # "none lost" is strict
    assert out["done"] == 3 and out["met"] == 1
    # The table shows every row and says which did not hold.
    text = "\n".join(soak_analysis._attack_lines(out))
    assert text.count("| NO") == 2 and "garbage_flood" in text and "0.050" in text


@pytest.mark.parametrize("no_shm", [False, True])
def test_no_shm_reaches_every_soaked_process(no_shm):
    import io
    import shutil

    from swarm.app import bench_swarm
    from swarm.app import scenario as scenario_mod

    base = scenario_mod.load(bench_swarm.DEFAULT_SCENARIO)
    run = soak.Soak(base, SoakSettings(minutes=1, no_shm=no_shm), io.StringIO())
    shutil.rmtree(run._tmp, ignore_errors=True)  # made for a run that never starts
    assert all(("--no-shm" in p.argv) == no_shm for p in run.plans.values())
