"""`swarm bench soak`: the swarm at full scale for minutes, its processes killed at random.

::

    swarm bench soak --minutes 10 --out results/soak.json      # the figures of the README
    swarm bench soak --quick --out /tmp/soak.json              # 30 s, small: a smoke test

It runs the scenario of ``swarm bench swarm`` (``deploy/bench_swarm.toml``: the double gyre
with 20,000 particles, four observers, two gliders, the fusion, 10 world steps a second)
for ``--minutes`` of world time, and every ``--kill-every`` seconds on average (uniform in
0.5 to 1.5 times that; seeded by ``--seed``) kills one observer, glider or the fusion
service with SIGKILL, as a crash would, and restarts it with the same command line after
it stayed down 0.5 to 3 s. The fusion runs with ``--checkpoint`` (it resumes from its last
checkpoint and replays the sensors' history); a fusion without that flag is not killed,
and the JSON says so. No kill in the first ``--warmup`` seconds (the reference) nor in the
last 15 s of world time.

What it measures, from a zenoh client of its own (it keeps times, never messages) and from
/proc:

- **Kills**: for each, the victim, when, how long it was down, how long its restart took
  to print its ready line, and how long until its data flowed again (a batch or fix of
  that sensor for a world time after the kill; for the fusion, sets published after its
  restart); ``survived`` when its data flowed again within 60 s and no other process died.
- **Updates lost**: world steps after the first published sets for which this client
  never received a CoherentSets, whatever the cause (the fusion's estimator backlog, the
  fusion down, a set dropped on the way: sets are published with congestion control
  "drop"); a restarted fusion that replays the sensors' history publishes the missed
  ones late, and those count as received. In total, as gaps of world time, and per kill
  (the world-time window of ``--kill-every`` seconds after it); plus the sets that lacked
  one of the scenario's sensors (partial, not lost: a sensor was down).
- **Memory over time**: the resident set (VmRSS) of every process every ``--sample-every``
  seconds, per process name across restarts (each restart is a new pid): the series, its
  start, end, max and least-squares slope in MiB per minute.

Shared memory. On one host zenoh moves payloads of 3 KB and more through shared memory
by default. A process killed with SIGKILL leaves its segments mapped in every process that
received from it: each restart of an observer or of the fusion (the large publishers) then
adds about 20 MiB to the RSS of the router, the fusion and this client, for the rest of
the run (measured: steps of 19.5 MiB a few seconds after each such restart). That is
what a soak with the defaults measures; ``--no-shm`` runs every process without shared
memory (as between hosts), which shows the processes' own memory.

A progress bar (stderr, on a terminal) shows world time, kills and sets; a log line every
30 s says the same. The processes' output goes to ``--log`` (default: next to ``--out``).
The JSON goes to ``--out``, a markdown summary to stdout. Exit code 0 when the world ran to
its end and every kill was survived, 1 otherwise, 2 for bad arguments.

The schedule and the analysis are plain functions (:func:`kill_schedule`, :func:`analyse`)
of their inputs, testable without processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import queue
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgpack
import numpy as np

from swarm.app import REPO_ROOT
from swarm.app import bench_swarm as benchmark
from swarm.app import scenario as scenario_mod
from swarm.app.scenario import ProcessPlan, Scenario
from swarm.wire import keys

log = logging.getLogger(__name__)

VICTIM_ROLES = ("observer", "glider", "fusion")
DATA_TIMEOUT = 60.0  # seconds after a restart for the victim's data to flow again
READY_TIMEOUT = 90.0
TAIL_S = 15.0  # no kill in the last seconds of world time: the run's end is measured clean
MIB = 2**20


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


@dataclass(frozen=True)
class PlannedKill:
    at: float  # seconds after the world's start
    victim: str  # process name ("observer/sw", "fusion")
    down: float  # seconds before the restart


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


# --------------------------------------------------------------------------------------
# What the soak's own client hears (times only)


class Heard:
    """World times heard per source, and every CoherentSets' time and sources. Thread-safe.

    The zenoh callbacks only queue the bytes; one worker reads them (a slow callback would
    stall the session). It reads only the fields it needs (the schemas' validation is the
    services' job, and too slow to do here on every message)."""

    def __init__(self, session: Any):
        self._lock = threading.Lock()
        self.truth: list[tuple[float, float]] = []  # (monotonic, world t)
        self.data: dict[str, list[tuple[float, float]]] = defaultdict(list)  # source -> ...
        self.sets: list[tuple[float, float, tuple[str, ...]]] = []  # (monotonic, t, sources)
        self.rejected = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker = threading.Thread(target=self._work, name="soak monitor", daemon=True)
        self._worker.start()
        self._subscribers = [
            session.declare_subscriber(key, self._callback(kind))
            for kind, key in (
                ("truth", keys.WORLD_TRUTH_KEY),
                ("sets", keys.FUSION_SETS_KEY),
                ("observation", keys.ALL_OBSERVATIONS),
                ("glider", keys.ALL_GLIDER_FIXES),
            )
        ]

    def _callback(self, kind: str):
        put = self._queue.put

        def on_sample(sample: Any) -> None:
            try:
                put((kind, time.monotonic(), sample.payload.to_bytes()))
            except Exception:  # never raise into zenoh
                log.exception("soak monitor: cannot queue a sample")

        return on_sample

    def _work(self) -> None:
        # Only the fields the soak needs, straight from msgpack: validating every 480 KB
        # truth and every 20,000-label set would cost this process a good part of a core
        # on a 2-core machine, and a monitor that falls behind makes the router queue.
        while (item := self._queue.get()) is not None:
            kind, at, payload = item
            try:
                fields = msgpack.unpackb(payload, raw=False)
                t = float(fields["t"])
                if kind == "sets":
                    row: tuple[Any, ...] = (at, t, tuple(fields["source_stamps"]))
                elif kind == "observation":
                    source = f"observer/{fields['observer']}"
                elif kind == "glider":
                    source = f"glider/{fields['glider']}"
            except Exception:  # anything malformed: counted, never fatal
                with self._lock:
                    self.rejected += 1
                continue
            with self._lock:
                if kind == "truth":
                    self.truth.append((at, t))
                elif kind == "sets":
                    self.sets.append(row)
                else:
                    self.data[source].append((at, t))

    def world_t(self) -> float | None:
        with self._lock:
            return self.truth[-1][1] if self.truth else None

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return len(self.truth), len(self.sets)

    def data_after(self, source: str, since: float, world_t: float) -> float | None:
        """Monotonic time of the first message of ``source`` received after ``since`` for
        a world time after ``world_t`` (the fusion: any sets received after ``since``)."""
        with self._lock:
            if source == "fusion":
                rows = [(at, t) for at, t, _ in self.sets]
            else:
                rows = self.data.get(source, [])
            return next((at for at, t in rows if at > since and t > world_t), None)

    def close(self) -> None:
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except Exception as exc:
                log.debug("soak monitor undeclare: %s", exc)
        self._queue.put(None)
        self._worker.join(30.0)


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


@dataclass
class Kill:
    planned: PlannedKill
    killed_at: float | None = None  # monotonic
    world_t: float | None = None
    restarted_at: float | None = None
    ready_at: float | None = None
    data_at: float | None = None
    pid_killed: int | None = None
    pid_restarted: int | None = None

    def to_dict(self, t0: float) -> dict[str, Any]:
        def rel(value: float | None, base: float | None = t0) -> float | None:
            return None if value is None or base is None else round(value - base, 3)

        return {
            "victim": self.planned.victim,
            "at_s": rel(self.killed_at),
            "world_t": self.world_t,
            "down_s": rel(self.restarted_at, self.killed_at),
            "ready_s": rel(self.ready_at, self.restarted_at),
            "data_again_s": rel(self.data_at, self.restarted_at),
            "pids": [self.pid_killed, self.pid_restarted],
        }


def supports_checkpoint() -> bool:
    """Whether ``swarm fusion`` takes ``--checkpoint`` (it resumes after a kill)."""
    from estimator.services import fusion_cli

    parser = argparse.ArgumentParser()
    fusion_cli.add_arguments(parser)
    return "--checkpoint" in parser._option_string_actions


def with_checkpoint(plan: ProcessPlan, path: Path) -> ProcessPlan:
    return dataclasses.replace(
        plan, argv=(*plan.argv, "--checkpoint", str(path), "--checkpoint-every", "10")
    )


class Soak:
    """Runs one soak (see the module docstring); ``run()`` returns the JSON dict."""

    def __init__(self, base: Scenario, settings: SoakSettings, log_stream: IO[str]):
        self.settings = settings
        bench = benchmark.Settings(
            seconds=settings.seconds,
            warmup=min(settings.warmup, settings.seconds / 2),
            sample_every=settings.sample_every,
            particles=settings.particles,
            observers=settings.observers,
            gliders=settings.gliders,
        )
        self.scenario = benchmark.bench_scenario(base, bench, benchmark.free_endpoint())
        if settings.no_shm and "--no-shm" not in self.scenario.zenoh_args:
            self.scenario = dataclasses.replace(
                self.scenario, zenoh_args=(*self.scenario.zenoh_args, "--no-shm")
            )
        self._tmp = Path(tempfile.mkdtemp(prefix="swarm-soak-"))
        self.checkpoint = supports_checkpoint()
        plans = scenario_mod.plan(self.scenario, stats_file=self._tmp / "fusion.json")
        self.plans = {
            p.name: (
                with_checkpoint(p, self._tmp / "fusion.ckpt")
                if p.role == "fusion" and self.checkpoint
                else p
            )
            for p in plans
        }
        roles = VICTIM_ROLES if self.checkpoint else ("observer", "glider")
        if not self.checkpoint:
            log.warning("swarm fusion has no --checkpoint: only observers and gliders are killed")
        self.victims = [n for n, p in self.plans.items() if p.role in roles]
        self.schedule = kill_schedule(self.victims, settings, np.random.default_rng(settings.seed))
        self.tap = LogTap(log_stream)
        from swarm.app.launcher import LineSink

        self.sink = LineSink(self.tap, max(len(n) for n in self.plans))
        self.children: dict[str, Any] = {}
        self.unexpected: list[dict[str, Any]] = []
        self.kills: list[Kill] = []
        self.samples: list[tuple[float, dict[str, float]]] = []

    def _env(self, plan: ProcessPlan) -> dict[str, str]:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **plan.env}
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p
        )
        return env

    def _start(self, name: str) -> Any:
        from swarm.app.launcher import Child

        child = Child(self.plans[name], self.sink, self._env(self.plans[name]))
        self.children[name] = child
        return child

    def _wait_ready(self, names: Sequence[str], stop: Any) -> None:
        deadline = time.monotonic() + READY_TIMEOUT
        for name in names:
            child = self.children[name]
            while not child.ready.wait(0.1):
                if child.poll() is not None or stop.is_set() or time.monotonic() > deadline:
                    raise RuntimeError(f"{name} did not get ready (exit code {child.poll()})")

    def _wait_presence(self, session: Any, names: Sequence[str]) -> None:
        """Wait for the services' presence tokens: their subscriptions are in place."""
        from swarm.wire.presence import PresenceWatcher, Process

        want = {Process(*self.plans[n].presence) for n in names if self.plans[n].presence}
        with PresenceWatcher(session) as watcher:
            if not watcher.wait_until(lambda live: want <= live, READY_TIMEOUT):
                raise RuntimeError(f"no presence from {sorted(map(str, want - watcher.live))}")

    def run(self, stop: Any) -> dict[str, Any]:
        """Run until the world is done (``stop``: anything with is_set() and wait())."""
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
        try:
            for name in order:
                self._start(name)
            self._wait_ready(order, stop)
            context = open_session(monitor_config(self.scenario))
            session = context.__enter__()
            heard = Heard(session)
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
            clients = [c for c in self.children.values() if c.plan.role != "router"]
            self._stop_group(clients)
            if heard is not None:
                heard.close()
            if context is not None:
                context.__exit__(None, None, None)
            self._stop_group([c for c in self.children.values() if c.plan.role == "router"])
        stats = None
        try:
            stats = json.loads((self._tmp / "fusion.json").read_text())
        except (OSError, ValueError) as exc:
            log.warning("no fusion stats: %s", exc)
        shutil.rmtree(self._tmp, ignore_errors=True)
        return analyse(
            settings=self.settings,
            scenario=self.scenario,
            checkpoint=self.checkpoint,
            schedule=self.schedule,
            kills=self.kills,
            unexpected=self.unexpected,
            samples=self.samples,
            heard=heard,
            t0=t0,
            ended_by=ended_by,
            stats=stats,
            replays=len(self.tap.lines(r"history replayed")),
            resumes=len(self.tap.lines(r"resuming from checkpoint")),
            elapsed=time.monotonic() - began,
        )

    def _loop(self, t0: float, heard: Heard, world: str, stop: Any) -> str:
        from tqdm import tqdm

        s = self.settings
        pending = list(self.schedule)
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
        child.send(signal.SIGKILL)
        try:
            child.popen.wait(10.0)
        except Exception:
            log.error("%s survived SIGKILL", planned.victim)
        self.kills.append(kill)
        return kill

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

    def _stop_group(self, group: Sequence[Any]) -> None:
        """SIGINT, then SIGKILL after 20 s; every process exactly once."""
        for child in group:
            child.stop_requested = True
            child.send(signal.SIGINT)
        deadline = time.monotonic() + 20.0
        for child in group:
            try:
                child.popen.wait(max(deadline - time.monotonic(), 0.1))
            except Exception:
                log.warning("%s did not stop on SIGINT: SIGKILL", child.name)
                child.send(signal.SIGKILL)
                child.popen.wait(5.0)
        for child in group:
            child.join_output()


# --------------------------------------------------------------------------------------
# Analysis (plain functions)


def updates_lost(
    truth_times: Sequence[float], sets_times: Sequence[float], dt: float
) -> dict[str, Any]:
    """World steps from the first published sets to the last truth with no CoherentSets,
    and their contiguous gaps (in world time)."""
    if not sets_times or not truth_times:
        return {"steps": 0, "lost": None, "fraction": None, "gaps": []}
    first = min(sets_times)
    have = {round(t / dt) for t in sets_times}
    steps = sorted({round(t / dt) for t in truth_times if t >= first - 1e-9})
    lost = [k for k in steps if k not in have]
    gaps: list[list[float]] = []
    for k in lost:
        if gaps and round(gaps[-1][1] / dt) == k - 1:
            gaps[-1][1] = round(k * dt, 6)
        else:
            gaps.append([round(k * dt, 6), round(k * dt, 6)])
    return {
        "steps": len(steps),
        "lost": len(lost),
        "fraction": round(len(lost) / len(steps), 6) if steps else None,
        "gaps": gaps,
    }


def memory_over_time(
    samples: Sequence[tuple[float, Mapping[str, float]]], warmup: float
) -> dict[str, Any]:
    """Per process name: the RSS series, start, end, max, and slope after the warm-up."""
    names = sorted({n for _, rss in samples for n in rss}, key=benchmark._process_order)
    out: dict[str, Any] = {}
    for name in names:
        series = [(t, rss[name]) for t, rss in samples if name in rss]
        steady = [(t, v) for t, v in series if t >= warmup] or series
        out[name] = {
            "start": steady[0][1] if steady else None,
            "end": series[-1][1] if series else None,
            "max": max(v for _, v in series) if series else None,
            "slope_mb_per_min": benchmark.slope_per_min(
                [t for t, _ in steady], [v for _, v in steady]
            ),
            "series": [[t, v] for t, v in series],
        }
    return out


def analyse(
    *,
    settings: SoakSettings,
    scenario: Scenario,
    checkpoint: bool,
    schedule: Sequence[PlannedKill],
    kills: Sequence[Kill],
    unexpected: Sequence[Mapping[str, Any]],
    samples: Sequence[tuple[float, Mapping[str, float]]],
    heard: Heard | None,
    t0: float | None,
    ended_by: str,
    stats: Mapping[str, Any] | None,
    replays: int,
    resumes: int,
    elapsed: float,
) -> dict[str, Any]:
    assert scenario.world is not None
    dt = scenario.world.dt
    truth_times = [t for _, t in heard.truth] if heard is not None else []
    sets_rows = list(heard.sets) if heard is not None else []
    lost = updates_lost(truth_times, [t for _, t, _ in sets_rows], dt)
    base = t0 if t0 is not None else 0.0
    kill_rows = [k.to_dict(base) for k in kills]
    died = {u["process"] for u in unexpected}
    for row, kill in zip(kill_rows, kills, strict=True):
        row["survived"] = (
            kill.data_at is not None
            and kill.data_at - (kill.restarted_at or kill.data_at) <= DATA_TIMEOUT
            and not died
        )
        row["updates_lost_in_window"] = _lost_between(
            lost["gaps"], kill.world_t, settings.kill_every, dt
        )
    sources = {n for n in scenario_mod_names(scenario) if n != "fusion"}
    partial = sum(1 for _, _, src in sets_rows if not sources <= set(src))
    return {
        "benchmark": "soak",
        "quick": settings.quick,
        "settings": dataclasses.asdict(settings),
        "scenario": benchmark.describe(scenario),
        "machine": benchmark.machine_info(),
        "ended_by": ended_by,
        "elapsed_s": round(elapsed, 3),
        "fusion_killed": checkpoint,
        "fusion_checkpoint": checkpoint,
        "kills": {
            "planned": len(schedule),
            "done": len(kills),
            "survived": sum(1 for r in kill_rows if r["survived"]),
            "by_role": _by_role(kill_rows),
            "list": kill_rows,
        },
        "unexpected_exits": list(unexpected),
        "world_steps_heard": len(truth_times),
        "sets_received": len(sets_rows),
        "updates_lost": lost,
        "sets_missing_a_source": partial,
        "fusion_resumes": resumes,
        "history_replays": replays,
        "memory_mb": memory_over_time(samples, settings.warmup),
        "monitor_rejected": heard.rejected if heard is not None else None,
        "fusion_stats_at_exit": stats,
    }


def scenario_mod_names(scenario: Scenario) -> list[str]:
    return [f"observer/{o.id}" for o in scenario.observers] + [
        f"glider/{g.id}" for g in scenario.gliders
    ]


def _by_role(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for row in rows:
        role = row["victim"].split("/", 1)[0]
        entry = out.setdefault(role, {"killed": 0, "survived": 0})
        entry["killed"] += 1
        entry["survived"] += bool(row["survived"])
    return out


def _lost_between(
    gaps: Sequence[Sequence[float]], start: float | None, span: float, dt: float
) -> int:
    """Lost steps in the world-time window [start, start + span) of one kill."""
    if start is None:
        return 0
    total = 0
    for low, high in gaps:
        a, b = max(low, start), min(high, start + span)
        if b >= a:
            total += round((b - a) / dt) + 1
    return total


# --------------------------------------------------------------------------------------
# Output and CLI


def markdown(results: Mapping[str, Any]) -> str:
    s = results["scenario"]
    k = results["kills"]
    lost = results["updates_lost"]
    lines = [
        f"{s['particles']:,} particles ({s['flow']}), {len(s['observers'])} observers, "
        f"{len(s['gliders'])} gliders, {s['steps']} steps at {s['rate_hz']:g} Hz; "
        f"ended by {results['ended_by']} after {results['elapsed_s']:.0f} s; "
        f"{results['machine']['cpus']} CPUs, load {results['machine']['loadavg_at_start']}",
        "",
        "| kills | count |",
        "|---|---:|",
        f"| planned / done | {k['planned']} / {k['done']} |",
        f"| survived (back, data flowing again, nothing else died) | {k['survived']} |",
    ]
    for role, entry in k["by_role"].items():
        lines.append(f"| {role}: killed / survived | {entry['killed']} / {entry['survived']} |")
    ready = [r["ready_s"] for r in k["list"] if r["ready_s"] is not None]
    again = [r["data_again_s"] for r in k["list"] if r["data_again_s"] is not None]
    lines += [
        f"| restart to ready, s: median / max | {_med(ready)} / {_max(ready)} |",
        f"| restart to data again, s: median / max | {_med(again)} / {_max(again)} |",
        f"| unexpected exits | {len(results['unexpected_exits'])} |",
        f"| fusion resumes from checkpoint / history replays | {results['fusion_resumes']} / "
        f"{results['history_replays']} |",
        "",
        "| updates | count |",
        "|---|---:|",
        f"| world steps heard | {results['world_steps_heard']} |",
        f"| sets received | {results['sets_received']} |",
        f"| steps after the first sets | {lost['steps']} |",
        f"| updates lost (no sets for that step) | {lost['lost']} ({_pct(lost['fraction'])}) |",
        f"| sets missing a source (partial) | {results['sets_missing_a_source']} |",
        "",
        "| process | RSS start (MiB) | end | max | slope (MiB/min) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, m in results["memory_mb"].items():
        lines.append(
            f"| {name} | {_f(m['start'])} | {_f(m['end'])} | {_f(m['max'])} "
            f"| {_f(m['slope_mb_per_min'], '.2f')} |"
        )
    return "\n".join(lines)


def _f(value: Any, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


def _med(values: Sequence[float]) -> str:
    return "-" if not values else f"{float(np.median(values)):.1f}"


def _max(values: Sequence[float]) -> str:
    return "-" if not values else f"{max(values):.1f}"


def _pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100 * fraction:.2f}%"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument(
        "--minutes", type=float, default=None, help="world time to run (default 10; quick 0.5)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="2,000 particles, 2 observers, 1 glider, 30 s, a kill every ~6 s",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the kills (default 0)")
    parser.add_argument(
        "--kill-every",
        type=float,
        default=None,
        metavar="S",
        help="mean seconds between kills (default 20; quick 6)",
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
        "--log", type=Path, help="the processes' output (default: next to --out, .log)"
    )


def settings_from_args(args: argparse.Namespace) -> SoakSettings:
    overrides: dict[str, Any] = {"seed": args.seed, "no_shm": args.no_shm}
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
            "soak: %g min, %d kills planned (%s), processes' output in %s",
            settings.minutes,
            len(soak.schedule),
            ", ".join(sorted({k.victim.split("/")[0] for k in soak.schedule})) or "none",
            log_path,
        )
        results = soak.run(stop)
    args.out.write_text(json.dumps(results, indent=2, default=benchmark._json_default) + "\n")
    sys.stdout.write(markdown(results) + "\n")
    sys.stdout.flush()
    k = results["kills"]
    ok = results["ended_by"] == "done" and k["survived"] == k["done"]
    log.info("wrote %s: %d of %d kills survived", args.out, k["survived"], k["done"])
    return 0 if ok else 1


__all__ = [
    "Heard",
    "PlannedKill",
    "Soak",
    "SoakSettings",
    "add_arguments",
    "analyse",
    "kill_schedule",
    "memory_over_time",
    "run",
    "updates_lost",
]
