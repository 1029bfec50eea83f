"""`swarm bench swarm`: the whole swarm as real processes, measured while it runs.

It runs a scenario (default: ``deploy/bench_swarm.toml``) with the launcher of ``swarm up``
on a free port for ``--seconds`` of world time, samples every process's memory and CPU
(/proc) and the launcher's monitor while it runs, and writes the figures of
swarm.app.bench_swarm_analysis (latency, traffic, dropped snapshots, memory, backlog and
their targets) as JSON to ``--out`` and as markdown tables to stdout. ``--quick`` is a
few-second run for the tests. docs/benchmarks.md says what is measured, how and why.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import logging
import math
import os
import platform
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from swarm.app import DEPLOY, REPO_ROOT
from swarm.app import scenario as scenario_mod
from swarm.app.bench_swarm_analysis import (
    BENCH,
    Sample,
    analyse,
    describe,
    fmt,
    markdown,
    parse_line,
    verdict,
)
from swarm.app.scenario import Scenario
from swarm.wire import jsonio

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = DEPLOY / "bench_swarm.toml"
MIB = 2**20


@dataclass(frozen=True)
class Settings:
    """What is run and how often it is sampled."""

    seconds: float = 130.0  # world time; world steps = seconds * rate
    warmup: float = 10.0  # seconds after the world's start excluded from "steady"
    sample_every: float = 2.0  # seconds between memory / lag samples
    particles: int | None = None  # None: the scenario's
    observers: int | None = None  # keep the first N observers (None: all)
    gliders: int | None = None  # keep the first N gliders (None: all)
    quick: bool = False
    no_shm: bool = False  # every process with --no-shm (payloads over TCP, as between hosts)

    @classmethod
    def quick_run(cls, **overrides: Any) -> Settings:
        values = dict(
            seconds=8.0,
            warmup=2.0,
            sample_every=0.5,
            particles=2000,
            observers=2,
            gliders=1,
            quick=True,
        )
        values.update(overrides)
        return cls(**values)

    def __post_init__(self) -> None:
        for name in ("seconds", "sample_every"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if not (math.isfinite(self.warmup) and 0 <= self.warmup < self.seconds):
            raise ValueError(f"warmup must be in [0, seconds), got {self.warmup}")
        for name in ("particles", "observers", "gliders"):
            value = getattr(self, name)
            if value is not None and value < (1 if name == "particles" else 0):
                raise ValueError(f"{name} must be positive, got {value}")


# --------------------------------------------------------------------------------------
# The scenario


def bench_scenario(base: Scenario, settings: Settings, endpoint: str) -> Scenario:
    """``base`` with the benchmark's size, length and router endpoint.

    world.steps = round(seconds * rate); the hard cap on the run is 1.5 x seconds + 30 s
    (a loaded world runs its clock slower than ``rate``; the run normally ends as soon as
    the fusion has fused the last step). ``settings.no_shm`` adds ``--no-shm`` to every
    process's zenoh arguments.
    """
    if base.world is None:
        raise ValueError(f"scenario {base.name!r} has no [world]")
    if base.estimator is None and base.fusion is None:
        raise ValueError(f"scenario {base.name!r} has no fusion ([estimator] or [fusion])")
    world = base.world
    steps = max(1, round(settings.seconds * world.rate))
    particles = world.particles if settings.particles is None else settings.particles
    if world.layout == "paper" and settings.particles is not None:
        world = dataclasses.replace(world, layout="uniform")
    world = dataclasses.replace(world, steps=steps, particles=particles)
    observers = (
        base.observers if settings.observers is None else base.observers[: settings.observers]
    )
    gliders = base.gliders if settings.gliders is None else base.gliders[: settings.gliders]
    scenario = dataclasses.replace(
        base,
        world=world,
        observers=observers,
        gliders=gliders,
        until="done",
        duration=1.5 * settings.seconds + 30.0,
    )
    if settings.no_shm and "--no-shm" not in scenario.zenoh_args:
        scenario = dataclasses.replace(scenario, zenoh_args=(*scenario.zenoh_args, "--no-shm"))
    return scenario.with_router(endpoint)


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A tcp endpoint on a port the OS says is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return f"tcp/{host}:{sock.getsockname()[1]}"


# --------------------------------------------------------------------------------------
# Reading /proc


def read_rss_mb(pid: int) -> float | None:
    """Resident set of ``pid`` in MiB (VmRSS), None if it is gone or unreadable."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024 / MIB
    except (OSError, ValueError, IndexError):
        return None
    return None


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def read_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` so far, None if it is gone or unreadable."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            text = f.read()
        fields = text[text.rindex(")") + 2 :].split()
        return (int(fields[11]) + int(fields[12])) / _CLK_TCK  # utime, stime
    except (OSError, ValueError, IndexError):
        return None


# --------------------------------------------------------------------------------------
# What the swarm says and does while it runs


class OutputTap:
    """The launcher's output stream: forwards every line (to stderr) and keeps the ones
    :func:`parse_line` understands, with their time.monotonic(). Thread-safe."""

    def __init__(self, forward: IO[str] | None = None):
        self.forward = forward
        self.events: list[tuple[float, str, str, dict[str, Any]]] = []  # (time, name, kind, data)
        self._lock = threading.Lock()

    def write(self, text: str) -> int:
        now = time.monotonic()
        for line in text.splitlines():
            name, sep, rest = line.partition(" | ")
            parsed = parse_line(rest) if sep else None
            if parsed is not None:
                with self._lock:
                    self.events.append((now, name.strip(), *parsed))
        if self.forward is not None:
            self.forward.write(text)
        return len(text)

    def flush(self) -> None:
        if self.forward is not None:
            self.forward.flush()

    def snapshot(self) -> list[tuple[float, str, str, dict[str, Any]]]:
        with self._lock:
            return list(self.events)


class Sampler(threading.Thread):
    """Samples the launcher's processes and monitor every ``every`` seconds, from the
    world's start until the launcher starts stopping (or ``stop()``)."""

    def __init__(self, launcher: Any, every: float):
        super().__init__(name="bench sampler", daemon=True)
        self.launcher = launcher
        self.every = every
        self.samples: list[Sample] = []
        self.started_at: float | None = None  # monotonic time of the world's start
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def _world(self) -> Any:
        return next((c for c in list(self.launcher.children) if c.plan.role == "world"), None)

    def run(self) -> None:
        try:
            self._run()
        except Exception:  # sampling must never break the run
            log.exception("sampler failed; the results will be partial")

    def _run(self) -> None:
        world = None
        while not self._halt.is_set():
            world = self._world()
            if world is not None and world.ready.is_set():
                break
            self._halt.wait(0.05)
        if world is None or world.ready_at is None:
            return
        self.started_at = world.ready_at
        next_at = self.started_at
        while not self._halt.wait(max(0.0, next_at - time.monotonic())):
            children = list(self.launcher.children)
            if any(c.stop_requested for c in children):
                return
            self.samples.append(self._sample(children))
            next_at += self.every
            if next_at < time.monotonic():  # we fell behind: skip, do not bunch
                next_at = time.monotonic() + self.every

    def _sample(self, children: Sequence[Any]) -> Sample:
        now = time.monotonic()
        pids = {c.name: c.pid for c in children if c.poll() is None}
        pids[BENCH] = os.getpid()
        rss = {name: v for name, pid in pids.items() if (v := read_rss_mb(pid)) is not None}
        cpu = {name: v for name, pid in pids.items() if (v := read_cpu_s(pid)) is not None}
        monitor = self.launcher.monitor
        traffic: dict[str, dict[str, int]] = {}
        world_t = sets_t = None
        latencies = 0
        if monitor is not None:
            traffic = monitor.traffic()
            recorder = monitor.recorder
            truth = recorder.truth()
            world_t = truth[-1].t if truth else None
            last = recorder.last_sets
            sets_t = None if last is None else last.t
            latencies = recorder.latencies_ms().size
        assert self.started_at is not None
        return Sample(now - self.started_at, rss, cpu, traffic, world_t, sets_t, latencies)


# --------------------------------------------------------------------------------------
# Running it


def machine_info() -> dict[str, Any]:
    try:
        load = [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        load = None
    try:
        zenoh_version = importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:
        zenoh_version = None
    return {
        "cpus": os.cpu_count(),
        "loadavg_at_start": load,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "zenoh": zenoh_version,
    }


def run_benchmark(
    base: Scenario,
    settings: Settings,
    *,
    endpoint: str | None = None,
    forward: IO[str] | None = None,
    stop: threading.Event | None = None,
) -> tuple[dict[str, Any], int]:
    """Run the swarm and measure it; (results, launcher exit code)."""
    from swarm.app.launcher import Launcher

    began = time.monotonic()
    scenario = bench_scenario(base, settings, endpoint or free_endpoint())
    log.info(
        "bench swarm: %d particles, %d observers, %d gliders, %d steps at %g Hz on %s",
        scenario.world.n_particles,  # type: ignore[union-attr]
        len(scenario.observers),
        len(scenario.gliders),
        scenario.world.steps,  # type: ignore[union-attr]
        scenario.world.rate,  # type: ignore[union-attr]
        scenario.router_endpoint,
    )
    machine = machine_info()
    tap = OutputTap(forward)
    launcher = Launcher(scenario, out=tap, scenario_file=None)
    sampler = Sampler(launcher, settings.sample_every)
    sampler.start()
    try:
        result = launcher.run(stop=stop)
    finally:
        sampler.stop()
        sampler.join(10.0)
    monitor = launcher.monitor
    world = next((c for c in launcher.children if c.plan.role == "world"), None)
    results: dict[str, Any] = {
        "benchmark": "swarm",
        "quick": settings.quick,
        "settings": dataclasses.asdict(settings),
        "scenario": describe(scenario),
        "machine": machine,
        "run": {
            "exit_code": result.exit_code,
            "ended_by": result.summary.get("ended_by"),
            "duration_s": result.summary.get("duration_s"),
            "run_s": result.summary.get("run_s"),
            "processes": [
                {k: p.get(k) for k in ("name", "role", "exit_code", "ok", "failure", "ready_s")}
                for p in result.summary.get("processes", [])
            ],
        },
    }
    results.update(
        analyse(
            warmup=settings.warmup,
            scenario=scenario,
            samples=sampler.samples,
            events=tap.snapshot(),
            started_at=sampler.started_at,
            world_done_at=None if world is None else world.done_at,
            latencies_ms=[] if monitor is None else monitor.recorder.latencies_ms(),
            sets_transit_ms=[] if monitor is None else monitor.recorder.sets_transit_ms(),
            final_traffic=None if monitor is None else monitor.traffic(),
            summary=result.summary,
        )
    )
    results["elapsed_s"] = round(time.monotonic() - began, 3)
    return results, result.exit_code


# --------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="world time to run, s (world steps = seconds * rate) (default: 130; quick: 8)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="2,000 particles, 2 observers, 1 glider, 8 s, 2 s warm-up: a few seconds",
    )
    parser.add_argument(
        "--scenario",
        type=Path,
        default=DEFAULT_SCENARIO,
        metavar="FILE.toml",
        help=f"the scenario to run (default: {DEFAULT_SCENARIO.relative_to(REPO_ROOT)})",
    )
    parser.add_argument(
        "--router", metavar="ENDPOINT", help="router endpoint (default: a free port)"
    )
    parser.add_argument(
        "--no-shm",
        action="store_true",
        help="every process with --no-shm: payloads over TCP as between hosts, no shared "
        "memory (default: shared memory on one host)",
    )
    parser.add_argument(
        "--warmup", type=float, default=None, help="seconds excluded at the start (10; quick 2)"
    )
    parser.add_argument(
        "--sample-every",
        type=float,
        default=None,
        help="seconds between memory and lag samples (2; quick 0.5)",
    )


def settings_from_args(args: argparse.Namespace) -> Settings:
    overrides: dict[str, Any] = {
        k: v
        for k, v in (
            ("seconds", args.seconds),
            ("warmup", args.warmup),
            ("sample_every", args.sample_every),
        )
        if v is not None
    }
    if args.no_shm:
        overrides["no_shm"] = True
    return Settings.quick_run(**overrides) if args.quick else Settings(**overrides)


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
        base = scenario_mod.load(args.scenario)
    except (ValueError, OSError) as exc:  # ScenarioError is a ValueError
        log.error("%s", exc)
        return 2
    try:
        results, exit_code = run_benchmark(base, settings, endpoint=args.router, forward=sys.stderr)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    jsonio.write_json(args.out, results)
    log.info("wrote %s (%.0f s)", args.out, results["elapsed_s"])
    for name, t in results["targets"].items():
        log.info(
            "target %s %s %g: measured %s, %s",
            name,
            t["op"],
            t["target"],
            fmt(t["measured"], ".4g"),
            {"yes": "met", "NO": "NOT met"}.get(verdict(t), verdict(t)),
        )
    sys.stdout.write(markdown(results) + "\n")
    sys.stdout.flush()
    ended_by = str(results["run"]["ended_by"])
    if exit_code != 0:
        log.error("the run failed (exit code %d, ended by %s)", exit_code, ended_by)
        return 1
    if ended_by.startswith("signal") or results["latency_ms"]["all"]["count"] == 0:
        log.error(
            "incomplete run (ended by %s, %d latencies)",
            ended_by,
            results["latency_ms"]["all"]["count"],
        )
        return 1
    return 0
