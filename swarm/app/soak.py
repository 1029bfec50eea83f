"""`swarm bench soak`: the swarm at full scale for minutes, its processes killed at random.

::

    swarm bench soak --minutes 10 --out results/soak.json      # the figures of the README
    swarm bench soak --quick --out /tmp/soak.json              # 30 s, small: a smoke test

It runs the scenario of ``swarm bench swarm``, kills a sensor or the fusion with SIGKILL
every ``--kill-every`` seconds on average (seeded by ``--seed``), restarts it, and follows
it back with a zenoh client of its own that keeps only times; swarm.app.soak_analysis makes
the figures (JSON to ``--out``, markdown to stdout). docs/benchmarks.md describes the
protocol, the figures, shared memory (``--no-shm``) and the exit code.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import re
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from swarm.app import bench_swarm as benchmark
from swarm.app import scenario as scenario_mod
from swarm.app.attacks import ATTACKS, Target, parse_attacks
from swarm.app.bench_swarm_analysis import describe
from swarm.app.children import Child, LineSink, Stop, kill_all, stop_group, wait_ready
from swarm.app.run_summary import read_stats
from swarm.app.scenario import ProcessPlan, Scenario
from swarm.app.soak_analysis import (
    ATTACK_SETTLE_S,
    DATA_TIMEOUT,
    AttackRun,
    Kill,
    PlannedAttack,
    PlannedKill,
    analyse,
    markdown,
)
from swarm.app.soak_monitor import Heard
from swarm.wire import jsonio, roles

log = logging.getLogger(__name__)

VICTIM_ROLES = (*roles.source_roles(), "fusion")
READY_TIMEOUT = 90.0
STOP_GRACE = 20.0  # seconds between SIGINT and SIGTERM when the soak ends
TAIL_S = 15.0  # no kill in the last seconds of world time: the run's end is measured clean
RECOVERY_S = 10.0  # after a restart, no attack for this long: its window would hold the kill's


@dataclass(frozen=True)
class SoakSettings:
    minutes: float = 10.0
    seed: int = 0
    kill_every: float = 20.0  # mean seconds between kills
    down: tuple[float, float] = (0.5, 3.0)  # seconds a killed process stays down
    warmup: float = 15.0  # no kill before this many seconds of the run
    sample_every: float = 2.0
    particles: int | None = None
    observers: int | None = None
    gliders: int | None = None
    quick: bool = False
    no_shm: bool = False  # every process with --no-shm (payloads over TCP, as between hosts)
    attacks: tuple[str, ...] = ()  # swarm.app.attacks names, run in turn between the kills

    @classmethod
    def quick_run(cls, **overrides: Any) -> SoakSettings:
        values: dict[str, Any] = dict(
            minutes=0.5,
            kill_every=6.0,
            warmup=5.0,
            sample_every=0.5,
            particles=2000,
            observers=2,
            gliders=1,
            quick=True,
        )
        values.update(overrides)
        return cls(**values)

    def __post_init__(self) -> None:
        for name in ("minutes", "kill_every", "sample_every"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number")
        low, high = self.down
        if not (0 <= low <= high and math.isfinite(high)):
            raise ValueError(f"down must be 0 <= low <= high, got {self.down}")
        if not (math.isfinite(self.warmup) and self.warmup >= 0):
            raise ValueError(f"--warmup must be >= 0, got {self.warmup}")

    @property
    def seconds(self) -> float:
        return self.minutes * 60.0


def kill_schedule(
    victims: Sequence[str], settings: SoakSettings, rng: np.random.Generator
) -> list[PlannedKill]:
    """The kills of a run: every kill_every x U(0.5, 1.5) seconds (plus the last one's down
    time) from the warm-up until TAIL_S (at most a fifth of the run) before the world's
    end, each of a victim drawn uniformly, down for U(down) seconds."""
    if not victims:
        return []
    end = settings.seconds - min(TAIL_S, 0.2 * settings.seconds)
    out: list[PlannedKill] = []
    at = settings.warmup + settings.kill_every * rng.uniform(0.5, 1.5)
    while at < end:
        victim = str(victims[int(rng.integers(len(victims)))])
        down = float(rng.uniform(*settings.down))
        out.append(PlannedKill(round(float(at), 3), victim, round(down, 3)))
        at += down + settings.kill_every * rng.uniform(0.5, 1.5)
    return out


def attack_schedule(
    kills: Sequence[PlannedKill], attacks: Sequence[str], settings: SoakSettings
) -> list[PlannedAttack]:
    """The attacks of a run, in turn, in the time the kills leave free: each starts when
    the last kill's victim has had RECOVERY_S to recover and ends (with its settle time)
    before the next kill, and as much quiet time as its own window follows it, so the
    run's quiet latency is measured between them."""
    if not attacks:
        return []
    end = settings.seconds - min(TAIL_S, 0.2 * settings.seconds)
    busy = [(k.at, k.at + k.down + RECOVERY_S) for k in kills] + [(end, end)]
    out: list[PlannedAttack] = []
    at = settings.warmup
    for kill_at, free_again in busy:
        while True:
            name = attacks[len(out) % len(attacks)]
            window = ATTACKS[name].seconds + ATTACK_SETTLE_S
            if at + window > kill_at:
                break
            out.append(PlannedAttack(math.ceil(at * 1000.0) / 1000.0, name))  # never early
            at += 2 * window
        at = max(at, free_again)
    return out


# --------------------------------------------------------------------------------------
# The processes


class LogTap:
    """Where the processes' prefixed output goes: a file, plus the lines the soak uses."""

    _INTERESTING = re.compile(
        r"resuming from checkpoint|history replayed|Traceback|ERROR|world done"
    )

    def __init__(self, stream: IO[str]):
        self.stream = stream
        self.events: list[tuple[float, str]] = []
        self._lock = threading.Lock()

    def write(self, text: str) -> int:
        now = time.monotonic()
        for line in text.splitlines():
            if self._INTERESTING.search(line):
                with self._lock:
                    self.events.append((now, line[:500]))
        self.stream.write(text)
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def lines(self, pattern: str) -> list[tuple[float, str]]:
        regex = re.compile(pattern)
        with self._lock:
            return [(t, line) for t, line in self.events if regex.search(line)]


def with_checkpoint(plan: ProcessPlan, path: Path) -> ProcessPlan:
    """The fusion resumes after a kill from its checkpoint (and the sensors' history)."""
    return dataclasses.replace(
        plan, argv=(*plan.argv, "--checkpoint", str(path), "--checkpoint-every", "10")
    )


class Soak:
    """Runs one soak (docs/benchmarks.md); ``run()`` returns the JSON dict."""

    def __init__(self, base: Scenario, settings: SoakSettings, log_stream: IO[str]):
        self.settings = settings
        bench = benchmark.Settings(
            seconds=settings.seconds,
            warmup=min(settings.warmup, settings.seconds / 2),
            sample_every=settings.sample_every,
            particles=settings.particles,
            observers=settings.observers,
            gliders=settings.gliders,
            no_shm=settings.no_shm,
        )
        self.scenario = benchmark.bench_scenario(base, bench, benchmark.free_endpoint())
        self._tmp = Path(tempfile.mkdtemp(prefix="swarm-soak-"))
        self.stats_file = self._tmp / "fusion.json"
        plans = scenario_mod.plan(self.scenario, stats_file=self.stats_file)
        self.plans = {
            p.name: with_checkpoint(p, self._tmp / "fusion.ckpt") if p.role == "fusion" else p
            for p in plans
        }
        self.victims = [n for n, p in self.plans.items() if p.role in VICTIM_ROLES]
        # The sensors as the sets' source_stamps name them: <role>/<id>.
        self.sources = {
            "/".join(p.presence)
            for p in plans
            if p.role in roles.source_roles() and p.presence is not None
        }
        rng = np.random.default_rng(settings.seed)
        self.schedule = kill_schedule(self.victims, settings, rng)
        self.attack_plan = attack_schedule(self.schedule, settings.attacks, settings)
        self._attack_rng = rng.spawn(1)[0]
        self.attack_runs: list[AttackRun] = []
        self._attacking: threading.Thread | None = None
        self._attack_stop = threading.Event()
        self.tap = LogTap(log_stream)
        self.sink = LineSink(self.tap, max(len(n) for n in self.plans))
        self.children: dict[str, Child] = {}
        self.unexpected: list[dict[str, Any]] = []
        self.kills: list[Kill] = []
        self.samples: list[tuple[float, dict[str, float]]] = []

    def _start(self, name: str) -> Child:
        child = Child(self.plans[name], self.sink)
        self.children[name] = child
        return child

    def _wait_ready(self, names: Sequence[str], stop: Stop) -> None:
        group = [self.children[n] for n in names]

        def fail_if_exited() -> None:
            for child in group:
                if not child.ready.is_set() and child.poll() is not None:
                    raise _not_ready(child)

        waiting = wait_ready(group, READY_TIMEOUT, stop, check=fail_if_exited)
        fail_if_exited()
        if waiting:
            raise _not_ready(waiting[0])

    def _wait_presence(self, session: Any, names: Sequence[str]) -> None:
        """Wait for the services' presence tokens: their subscriptions are in place."""
        from swarm.wire.presence import PresenceWatcher, Process

        want = {Process(*self.plans[n].presence) for n in names if self.plans[n].presence}
        with PresenceWatcher(session) as watcher:
            if not watcher.wait_until(lambda live: want <= live, READY_TIMEOUT):
                raise RuntimeError(f"no presence from {sorted(map(str, want - watcher.live))}")

    def run(self, stop: Stop) -> dict[str, Any]:
        """Run until the world is done (or ``stop``), then analyse what happened."""
        from swarm.app.launcher import monitor_config
        from swarm.wire.session import open_session

        began = time.monotonic()
        order = [n for n, p in self.plans.items() if p.role == "router"]
        services = [n for n, p in self.plans.items() if p.stage == scenario_mod.STAGE_SERVICES]
        world = next(n for n, p in self.plans.items() if p.role == "world")
        ended_by = "?"
        t0 = None
        heard = None
        context = None
        attack_context = None
        try:
            for name in order:
                self._start(name)
            self._wait_ready(order, stop)
            context = open_session(monitor_config(self.scenario))
            session = context.__enter__()
            heard = Heard(session, self.sources)
            if self.attack_plan:  # the attacker is a client of its own
                attack_context = open_session(monitor_config(self.scenario))
                self._target = self._attack_target(attack_context.__enter__(), heard)
            for name in services:
                self._start(name)
            self._wait_ready(services, stop)
            self._wait_presence(session, services)
            t0 = time.monotonic()
            self._start(world)
            self._wait_ready([world], stop)
            ended_by = self._loop(t0, heard, world, stop)
        except RuntimeError as exc:
            ended_by = f"failed: {exc}"
            log.error("%s", ended_by)
        finally:
            self._attack_stop.set()
            if self._attacking is not None:
                self._attacking.join(30.0)
            if attack_context is not None:
                attack_context.__exit__(None, None, None)
            stop_group([c for c in self.children.values() if c.plan.role != "router"], STOP_GRACE)
            if heard is not None:
                heard.close()
            if context is not None:
                context.__exit__(None, None, None)
            stop_group([c for c in self.children.values() if c.plan.role == "router"], STOP_GRACE)
        stats = read_stats(self.stats_file)
        shutil.rmtree(self._tmp, ignore_errors=True)
        assert self.scenario.world is not None
        results: dict[str, Any] = {
            "benchmark": "soak",
            "quick": self.settings.quick,
            "settings": dataclasses.asdict(self.settings),
            "scenario": describe(self.scenario),
            "machine": benchmark.machine_info(),
            "ended_by": ended_by,
            "elapsed_s": round(time.monotonic() - began, 3),
            "fusion_killed": any(self.plans[v].role == "fusion" for v in self.victims),
            "fusion_checkpoint": True,
        }
        results.update(
            analyse(
                kill_every=self.settings.kill_every,
                warmup=self.settings.warmup,
                dt=self.scenario.world.dt,
                sources=self.sources,
                planned=len(self.schedule),
                kills=self.kills,
                unexpected=self.unexpected,
                samples=self.samples,
                truth=list(heard.truth) if heard is not None else [],
                sets=list(heard.sets) if heard is not None else [],
                monitor_rejected=heard.rejected if heard is not None else None,
                t0=t0,
                stats=stats,
                replays=len(self.tap.lines(r"history replayed")),
                resumes=len(self.tap.lines(r"resuming from checkpoint")),
                attacks=self.attack_runs,
            )
        )
        return results

    def _loop(self, t0: float, heard: Heard, world: str, stop: Stop) -> str:
        from tqdm import tqdm

        s = self.settings
        pending = list(self.schedule)
        attacks = list(self.attack_plan)
        down: dict[str, Kill] = {}  # killed, waiting for their restart
        restarting: list[Kill] = []  # restarted, waiting for ready / data
        deadline = t0 + s.seconds * 1.5 + 120.0
        next_sample = t0
        next_log = t0 + 30.0
        bar = tqdm(total=round(s.seconds), unit="s", desc="soak", disable=None, file=sys.stderr)
        try:
            while True:
                now = time.monotonic()
                if stop.is_set():
                    return "signal"
                if self.children[world].done.is_set():
                    return "done"
                if now > deadline:
                    return "deadline"
                self._check_alive(world, down, now)
                if pending and now - t0 >= pending[0].at:
                    planned = pending.pop(0)
                    if planned.victim not in down:
                        down[planned.victim] = self._kill(planned, heard, now)
                if attacks and now - t0 >= attacks[0].at and not self._attack_running():
                    self._attack(attacks.pop(0), heard)
                for name, kill in list(down.items()):
                    if now >= (kill.killed_at or now) + kill.planned.down:
                        del down[name]
                        child = self._start(name)
                        kill.restarted_at, kill.pid_restarted = time.monotonic(), child.pid
                        restarting.append(kill)
                for kill in list(restarting):
                    self._follow(kill, heard, now)
                    if kill.data_at is not None or now - (kill.restarted_at or now) > (
                        DATA_TIMEOUT
                    ):
                        restarting.remove(kill)
                if now >= next_sample:
                    self._sample(now - t0)
                    next_sample += s.sample_every
                world_t = heard.world_t() or 0.0
                bar.n = min(round(world_t), bar.total)
                truths, sets = heard.counts()
                bar.set_postfix(kills=len(self.kills), sets=sets, refresh=False)
                bar.refresh()
                if now >= next_log:
                    next_log += 30.0
                    log.info(
                        "soak: world t=%.0f s of %.0f, %d truths, %d sets, %d kills",
                        world_t, s.seconds, truths, sets, len(self.kills),
                    )  # fmt: skip
                stop.wait(0.05)
        finally:
            bar.close()
            for kill in restarting:  # the run ended first: give them their last chance
                self._follow(kill, heard, time.monotonic())

    def _kill(self, planned: PlannedKill, heard: Heard, now: float) -> Kill:
        child = self.children[planned.victim]
        kill = Kill(planned, killed_at=now, world_t=heard.world_t(), pid_killed=child.pid)
        log.info("soak: killing %s (pid %d) for %.1f s", planned.victim, child.pid, planned.down)
        child.stop_requested = True
        kill_all([child], wait=10.0)
        self.kills.append(kill)
        return kill

    def _attack_target(self, session: Any, heard: Heard) -> Target:
        fusion = next(n for n, p in self.plans.items() if p.role == "fusion")

        def fusion_pid() -> int | None:
            child = self.children.get(fusion)
            return child.pid if child is not None and child.poll() is None else None

        return Target(
            session=session,
            world_t=heard.world_t,
            observers={o.id: o.fov for o in self.scenario.observers},
            fusion_pid=fusion_pid,
            rng=self._attack_rng,
            zenoh_args=("-e", self.scenario.router_endpoint, *self.scenario.zenoh_args),
        )

    def _attack_running(self) -> bool:
        return self._attacking is not None and self._attacking.is_alive()

    def _attack(self, planned: PlannedAttack, heard: Heard) -> None:
        """Run one attack in a thread of its own (it lasts seconds; the loop goes on)."""
        kind = ATTACKS[planned.name]
        record = AttackRun(planned, kind.bar, time.monotonic(), heard.world_t())
        self.attack_runs.append(record)
        log.info("soak: attack %s (%s)", planned.name, kind.summary)

        def attack() -> None:
            try:
                record.result = kind.run(self._target, self._attack_stop)
            except Exception as exc:  # an attack that fails is a row of the results
                record.error = f"{type(exc).__name__}: {exc}"
                log.error("soak: attack %s failed: %s", planned.name, record.error)
            record.ended_at, record.world_end = time.monotonic(), heard.world_t()

        self._attacking = threading.Thread(target=attack, name=f"attack {planned.name}")
        self._attacking.start()

    def _follow(self, kill: Kill, heard: Heard, now: float) -> None:
        child = self.children[kill.planned.victim]
        if kill.ready_at is None and child.ready.is_set():
            kill.ready_at = child.ready_at
        if kill.data_at is None and kill.ready_at is not None:
            since = kill.restarted_at or now
            kill.data_at = heard.data_after(kill.planned.victim, since, kill.world_t or -1.0)

    def _check_alive(self, world: str, down: Mapping[str, Kill], now: float) -> None:
        """A process that exits on its own is a failure of the run: note it, restart it."""
        for name, child in list(self.children.items()):
            if name in down or child.stop_requested or child.poll() is None:
                continue
            if name == world:
                continue  # the world exits only when done, which ends the loop
            log.error("soak: %s exited by itself (code %s); restarting it", name, child.poll())
            self.unexpected.append({"process": name, "exit_code": child.poll(), "at": now})
            self._start(name)

    def _sample(self, at: float) -> None:
        rss = {}
        for name, child in self.children.items():
            if child.poll() is None and (value := benchmark.read_rss_mb(child.pid)) is not None:
                rss[name] = round(value, 2)
        rss["soak"] = round(benchmark.read_rss_mb(os.getpid()) or 0.0, 2)
        self.samples.append((round(at, 3), rss))


def _not_ready(child: Child) -> RuntimeError:
    return RuntimeError(f"{child.name} did not get ready (exit code {child.poll()})")


# --------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument(
        "--minutes", type=float, default=None, help="world time to run (default: 10; quick 0.5)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="2,000 particles, 2 observers, 1 glider, 30 s, a kill every ~6 s",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the kills (default: 0)")
    parser.add_argument(
        "--kill-every",
        type=float,
        default=None,
        metavar="SECONDS",
        help="mean seconds between kills (default: 20; quick 6)",
    )
    parser.add_argument(
        "--scenario",
        type=Path,
        default=benchmark.DEFAULT_SCENARIO,
        metavar="FILE.toml",
        help="the scenario (default: deploy/bench_swarm.toml)",
    )
    parser.add_argument(
        "--no-shm",
        action="store_true",
        help="every process with --no-shm: no shared-memory transport between them",
    )
    parser.add_argument(
        "--attacks",
        default="none",
        metavar="NAMES",
        help="attacks run in turn between the kills: all, none (default) or a comma-separated "
        f"list of {', '.join(ATTACKS)} (docs/benchmarks.md)",
    )
    parser.add_argument(
        "--log", type=Path, help="the processes' output (default: next to --out, .log)"
    )


def settings_from_args(args: argparse.Namespace) -> SoakSettings:
    overrides: dict[str, Any] = {
        "seed": args.seed,
        "no_shm": args.no_shm,
        "attacks": parse_attacks(args.attacks),
    }
    if args.minutes is not None:
        overrides["minutes"] = args.minutes
    if args.kill_every is not None:
        overrides["kill_every"] = args.kill_every
    return SoakSettings.quick_run(**overrides) if args.quick else SoakSettings(**overrides)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.session import StopSignal

    try:
        settings = settings_from_args(args)
        base = scenario_mod.load(args.scenario)
    except (ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    log_path = args.log or args.out.with_suffix(".log")
    with open(log_path, "w", encoding="utf-8") as log_stream, StopSignal() as stop:
        soak = Soak(base, settings, log_stream)
        log.info(
            "soak: %g min, %d kills planned (%s), %d attacks, processes' output in %s",
            settings.minutes,
            len(soak.schedule),
            ", ".join(sorted({k.victim.split("/")[0] for k in soak.schedule})) or "none",
            len(soak.attack_plan),
            log_path,
        )
        results = soak.run(stop)
    jsonio.write_json(args.out, results)
    sys.stdout.write(markdown(results) + "\n")
    sys.stdout.flush()
    k, a = results["kills"], results["attacks"]
    ok = results["ended_by"] == "done" and k["survived"] == k["done"] and a["met"] == a["done"]
    log.info(
        "wrote %s: %d of %d kills survived, %d of %d attacks held",
        args.out, k["survived"], k["done"], a["met"], a["done"],
    )  # fmt: skip
    return 0 if ok else 1
