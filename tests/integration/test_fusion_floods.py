"""The fusion under a hostile world: one client flooding garbage on its own key, many fake
presence tokens, large queries. Real processes over loopback (router, world, two
observers, the fusion, a flooder of tests/support/flood.py); each attack is bounded in
time and count. The fusion must keep at least 95% of its updates during the attack and
its p95 latency under twice the quiet p95 measured in the same run.
"""

from __future__ import annotations

import os
import sys
import threading
import time

import numpy as np
import pytest
from support import REPO_ROOT, swarm_command
from support.resilience import TIMEOUT

from swarm.wire import keys, schemas

pytestmark = pytest.mark.integration

RATE, DT = 20.0, 0.1
QUIET_STEPS = 80  # 4 s of quiet world (the first second is left out: start-up)
ATTACK_S = 6.0  # then this long under attack
TAIL_STEPS = 60  # then 3 s of quiet again
STEPS = QUIET_STEPS + int(ATTACK_S * RATE) + TAIL_STEPS
FLOODER = REPO_ROOT / "tests" / "support" / "flood.py"
# World time after the attack's end that still counts as the attack: what it leaves
# behind (1,000 tokens leaving as it ends) must not hide in the quiet window.
AFTERMATH = 2.0
# A latency floor: on an idle run p95 can be a few ms, and twice a few ms is noise.
LATENCY_FLOOR_S = 0.05


class Latencies:
    """Every CoherentSets received: world time -> (receive time - newest source stamp)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_t: dict[float, float] = {}

    def on_sample(self, sample) -> None:
        received = time.time()
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.by_t[round(sets.t, 6)] = received - max(sets.source_stamps.values())
            self.cond.notify_all()

    def wait_for_t(self, t: float, timeout: float = TIMEOUT) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: any(k >= t for k in self.by_t), timeout), (
                f"no sets at t >= {t} within {timeout} s; {len(self.by_t)} so far"
            )

    def window(self, after: float, until: float) -> list[float]:
        with self.cond:
            return [lat for t, lat in self.by_t.items() if after < t <= until]


class WorldClock:
    """The world's newest time, from its truth (the attack's window is in world time)."""

    def __init__(self) -> None:
        self.t = 0.0

    def on_sample(self, sample) -> None:
        self.t = max(self.t, schemas.WorldTruth.from_bytes(sample.payload.to_bytes()).t)


def world_times(after: float, until: float) -> int:
    """How many world times step * DT fall in (after, until]."""
    return sum(1 for step in range(STEPS + 1) if after < round(step * DT, 6) <= until)


def run_attack(router, start_process, open_client, tmp_path, attack: list[str], fusion_args=()):
    """A quiet phase, ``attack`` (flood.py's arguments after the endpoint), a quiet phase:
    the quiet and attacked windows as (expected updates, latencies), the fusion, and the
    attack's rate (items a second). Quiet
    is both phases, so that a load that other work puts on the machine for part of the run
    weighs on both sides alike."""
    connect = ("-e", router.endpoint, "--no-shm")
    latencies, clock = Latencies(), WorldClock()
    session = open_client(router.endpoint)
    session.declare_subscriber(keys.FUSION_SETS_KEY, latencies.on_sample)
    session.declare_subscriber(keys.WORLD_TRUTH_KEY, clock.on_sample)
    fusion = start_process(
        swarm_command("fusion", *connect, *fusion_args), ready="fusion ready", timeout=TIMEOUT,
        name="fusion",
    )  # fmt: skip
    for name, fov in (("o1", ("0", "1.2", "0", "1")), ("o2", ("0.8", "2", "0", "1"))):
        start_process(
            swarm_command("observer", *connect, "--id", name, "--fov", *fov),
            ready=f"observer {name} ready", timeout=TIMEOUT, name=name,
        )  # fmt: skip
    fusion.wait_for_lines(["observer o1 joined", "observer o2 joined"], TIMEOUT)
    world = start_process(
        swarm_command(
            "world", *connect, "--flow", "double_gyre", "--particles", "150", "--dt", str(DT),
            "--rate", str(RATE), "--steps", str(STEPS),
        ),
        ready="world ready", timeout=TIMEOUT, name="world",
    )  # fmt: skip
    latencies.wait_for_t(QUIET_STEPS * DT)
    flooder = start_process(
        [sys.executable, str(FLOODER), router.endpoint, *attack, "--seconds", str(ATTACK_S)],
        ready="flood ready", timeout=TIMEOUT, name="flooder",
    )  # fmt: skip
    attack_from = clock.t + 0.5  # the attack is on for every world time after this
    done = flooder.wait_for_line(r"flood done: (\d+) in ([\d.]+) s", TIMEOUT + ATTACK_S)
    attack_until = clock.t
    assert flooder.wait() == 0
    world.wait_for_line("world done", TIMEOUT)
    last = round(STEPS * DT - 0.5, 6)  # (the last sets may be lost on the way: "drop")
    latencies.wait_for_t(last)
    until = attack_until + AFTERMATH
    before, after = (1.0, attack_from - 0.5), (until, last)
    quiet = (
        world_times(*before) + world_times(*after),
        latencies.window(*before) + latencies.window(*after),
    )
    attacked = (world_times(attack_from, until), latencies.window(attack_from, until))
    print(f"attack {attack}: {done.group(0)}; t in ({attack_from:g}, {until:g}]")
    if os.environ.get("FLOOD_DEBUG"):  # the latencies by world time, and the guard's lines
        print(sorted((t, round(lat * 1e3)) for t, lat in latencies.by_t.items()))
        print([line for line in fusion.output.splitlines() if "swarm.wire.guard" in line])
    return quiet, attacked, fusion, int(done.group(1)) / float(done.group(2))


def check_held(quiet, attacked) -> None:
    (q_expected, q_lat), (a_expected, a_lat) = quiet, attacked
    assert a_expected >= 40, f"the attack covered only {a_expected} world times"
    q_p95, a_p95 = np.percentile(q_lat, 95), np.percentile(a_lat, 95)
    print(
        f"quiet: {len(q_lat)}/{q_expected} updates, p95 {q_p95 * 1e3:.0f} ms; "
        f"attacked: {len(a_lat)}/{a_expected} updates, p95 {a_p95 * 1e3:.0f} ms "
        f"(medians {np.median(q_lat) * 1e3:.0f} and {np.median(a_lat) * 1e3:.0f} ms)"
    )
    assert len(a_lat) >= 0.95 * a_expected, (len(a_lat), a_expected)
    assert a_p95 < 2 * max(q_p95, LATENCY_FLOOR_S), (q_p95, a_p95)


def test_a_garbage_flood_on_its_own_key_leaves_the_fusion_its_updates(
    router, start_process, open_client, tmp_path
):
    # The rate: more than a Python subscriber callback can take (100-150k/s here).
    # At the lowest priority: on this 2-core machine the flooder's own process would
    # otherwise take a core from everything else, which no defence of the fusion changes.
    attack = ["put", keys.observations_key("evil"), "--count", "2000000", "--rate", "140000"]
    attack += ["--nice", "19"]
    quiet, attacked, fusion, rate = run_attack(router, start_process, open_client, tmp_path, attack)
    assert rate >= 100_000, f"the flooder reached only {rate:.0f} puts a second"
    check_held(quiet, attacked)
    assert fusion.stop() == 0


def test_a_garbage_flood_after_a_presence_flood_leaves_the_fusion_its_updates(
    router, start_process, open_client, tmp_path
):
    # The soak's second garbage flood: 1,000 tokens that came and went made the fusion's
    # shut-out declare 1,000 subscribers, one thread each, and its session stalled.
    attack = ["put", keys.observations_key("evil"), "--count", "2000000", "--rate", "140000"]
    attack += ["--nice", "19", "--tokens-before", keys.presence_key("observer", "fake")]
    quiet, attacked, fusion, _ = run_attack(router, start_process, open_client, tmp_path, attack)
    check_held(quiet, attacked)
    assert fusion.stop() == 0
    assert "shut out" in fusion.output, "the flood never reached the guard: a test of nothing"


def test_large_queries_do_not_hold_the_estimator_up(router, start_process, open_client, tmp_path):
    attack = ["queries", keys.FUSION_QUERY_KEY, "--count", "100000", "--at-once", "4"]
    quiet, attacked, fusion, _ = run_attack(router, start_process, open_client, tmp_path, attack)
    check_held(quiet, attacked)
    assert fusion.stop() == 0


def test_a_thousand_fake_presence_tokens_neither_slow_the_fusion_nor_flood_its_log(
    router, start_process, open_client, tmp_path
):
    attack = ["tokens", keys.presence_key("observer", "fake"), "--count", "1000"]
    quiet, attacked, fusion, _ = run_attack(router, start_process, open_client, tmp_path, attack)
    check_held(quiet, attacked)
    assert fusion.stop() == 0
    lines = fusion.output.splitlines()
    fake = [line for line in lines if "fake" in line]
    # Ten joins and ten leaves a cause and interval, and a line saying how many more.
    assert len(fake) <= 30, f"{len(fake)} lines about fake tokens, such as {fake[:3]}"
