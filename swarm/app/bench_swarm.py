"""`swarm bench swarm`: the whole swarm as real processes, measured while it runs.

It runs a scenario (default ``deploy/bench_swarm.toml``: the double gyre with 20,000
particles, 10 world snapshots per second, four aerial observers whose fields of view
overlap but leave a strip unseen, two gliders, the fusion) with the launcher of
``swarm up`` (:class:`swarm.app.launcher.Launcher`) on a free port, for ``--seconds`` of world
time (world steps = seconds * rate), and measures, from the bench process itself:

- **Latency**: for every CoherentSets the launcher's monitor receives, its receive time
  minus each ``source_stamps`` entry (an observer's or glider's publication time), as
  ``swarm up``'s evaluation computes it (swarm/evaluation.py); p50, p95, max in ms, over
  the whole run and over the steady part (after the warm-up). The fusion's own update
  time (its stats file, ``update_ms``) is reported next to it, and the target is on the
  p95 latency minus one median update: what the swarm adds to the estimator's own work.
- **Traffic**, per key class (truth, observations, fixes, sets): messages and payload
  bytes the monitor's subscriber on each key heard (``Monitor.traffic()``), per second
  over the steady part (from the end of the warm-up until the world's last step).
- **Dropped snapshots**: world steps published (the world's own count) against truths
  the observers received (their exit lines), snapshots the fusion released, assembled
  and fused, sets published and received, and the fusion's rejected / late / skipped
  counters (its stats file).
- **Memory**: the resident set (VmRSS in /proc/<pid>/status) of every process (router,
  world, each observer and glider, the fusion, and this process) every ``sample_every``
  seconds; at the start of the steady part, at the end, the maximum, and the slope of a
  least-squares line through the second half of the steady part in MiB per minute (bounded
  buffers, such as the sensors' history of 256 batches, fill during the first half; the
  slope over the whole steady part is reported beside it). CPU use per process
  (/proc/<pid>/stat) over the same part, for context on a shared machine.
- **Backlog**: the lag between the world's latest step and the fusion's latest fused
  time (both as the monitor heard them), in world steps, sampled with the memory, and
  its slope; the fusion's estimator queue (``backlog=`` of its status lines, every 5 s),
  open times and snapshots unprocessed at exit (its stats file).

Targets (JSON ``targets``: bound, measured value, met):

- ``latency_p95_beyond_update_ms <= 150``: p95 latency of the steady part minus the
  median estimator update.
- ``memory_slope_mb_per_min <= 1.0`` for the worst swarm process (this process is
  reported but not judged: its monitor keeps every truth for the evaluation, by design).
  Why 1 MiB/min: keeping any message by mistake grows far faster (one truth is ~480 KB at
  10 Hz, 280 MiB/min; one observer's batch ~115 KB, 67 MiB/min; even one 1 KB object per
  fused snapshot is 0.6 MiB/min of Python objects, close to the bound), while a process
  that does not leak shows only allocator noise and bounded buffers that fill and then
  stay (the warm-up and the first half of the steady part are excluded) and a few MiB of
  jitter, which a line fitted over a minute flattens to well under 1 MiB/min. 1 MiB/min
  is also what a day-long mission could absorb (1.4 GiB).
- ``lag_slope_steps_per_min <= 2.0``: the lag is quantised in steps and one sample can
  catch the world just after a tick and the fusion just before its update (+-1 step of
  noise, a fitted slope error of a fraction of a step per minute over two minutes);
  a fusion that keeps up only 97% of the time drops behind by 18 steps a minute.

With ``--quick`` (2,000 particles, two observers, one glider, 8 s, a 2 s warm-up) the
run takes a few seconds and its slopes are noise: for the test, not for conclusions.

The JSON goes to ``--out``; a markdown table of the results goes to stdout (the README
quotes it); the processes' output and this module's log go to stderr. The exit code is
0 when the run itself worked, whether or not a target was met; 1 when a process failed,
the run was interrupted or no coherent sets were received.

The measuring thread only reads /proc and the monitor's counters; everything is computed
after the run by plain functions of the samples (:func:`analyse`), testable without zenoh.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import logging
import math
import os
import platform
import re
import socket
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from swarm.app import DEPLOY, REPO_ROOT
from swarm.app import scenario as scenario_mod
from swarm.app.scenario import Scenario

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = DEPLOY / "bench_swarm.toml"
MIB = 2**20

# name -> (bound, comparison)
TARGETS: Mapping[str, tuple[float, str]] = {
    "latency_p95_beyond_update_ms": (150.0, "<="),
    "memory_slope_mb_per_min": (1.0, "<="),
    "lag_slope_steps_per_min": (2.0, "<="),
}

# Monitor kinds -> key classes of the JSON.
KEY_CLASSES: Mapping[str, str] = {
    "truth": "truth",
    "observation": "observations",
    "glider": "fixes",
    "sets": "sets",
}
BENCH = "bench"  # this process (the launcher and its monitor) in the memory table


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
    the fusion has fused the last step).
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
    return scenario.with_router(endpoint)


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A tcp endpoint on a port the OS says is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return f"tcp/{host}:{sock.getsockname()[1]}"


def coverage(scenario: Scenario, resolution: int = 400) -> float | None:
    """Fraction of the world's domain inside at least one (initial) field of view."""
    from robots.flows import make_flow
    if scenario.world is None:
        return None
    (xmin, xmax), (ymin, ymax) = make_flow(scenario.world.flow).bounds
    x = np.linspace(xmin, xmax, 2 * resolution)
    y = np.linspace(ymin, ymax, resolution)
    gx, gy = np.meshgrid(x, y)
    seen = np.zeros(gx.shape, dtype=bool)
    for o in scenario.observers:
        x0, x1, y0, y1 = o.fov
        seen |= (gx >= x0) & (gx <= x1) & (gy >= y0) & (gy <= y1)
    return float(seen.mean())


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
# The processes' output


_STATUS = re.compile(
    r"status: updates=(?P<updates>\d+) snapshots=(?P<snapshots>\d+) accepted=(?P<accepted>\d+)"
    r" rejected=(?P<rejected>\d+) late=(?P<late>\d+) tracked=(?P<tracked>\d+) live=\S+"
    r" backlog=(?P<backlog>\d+)"
)
_SENSOR_STOPPED = re.compile(
    r"(?P<role>observer|glider) (?P<id>\S+) stopped: (?P<published>\d+) \w+ published, "
    r"(?P<received>\d+) truths received(?: \((?P<superseded>\d+) superseded\))?"
    r"(?:, rejected (?P<rejected>.*))?$"
)
_WORLD_STOPPED = re.compile(r"world stopped \(id \S+\): published (?P<published>\d+) truths")


def parse_line(line: str) -> tuple[str, dict[str, Any]] | None:
    """What a process's output line says that the benchmark uses, or None.

    ``("fusion_status", {...})`` for the fusion's status lines, ``("sensor_stopped",
    {...})`` for an observer's or glider's exit line, ``("world_stopped", {...})``.
    """
    if m := _STATUS.search(line):
        return "fusion_status", {k: int(v) for k, v in m.groupdict().items()}
    if m := _SENSOR_STOPPED.search(line):
        d = m.groupdict()
        return "sensor_stopped", {
            "role": d["role"],
            "id": d["id"],
            "published": int(d["published"]),
            "received": int(d["received"]),
            "superseded": None if d["superseded"] is None else int(d["superseded"]),
            "rejected": None if d["rejected"] is None else d["rejected"].strip(),
        }
    if m := _WORLD_STOPPED.search(line):
        return "world_stopped", {"published": int(m["published"])}
    return None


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


# --------------------------------------------------------------------------------------
# Sampling while the swarm runs


@dataclass
class Sample:
    t: float  # seconds since the world's start (its ready line)
    rss_mb: dict[str, float]
    cpu_s: dict[str, float]
    traffic: dict[str, dict[str, int]]
    world_t: float | None  # latest world time the monitor heard
    sets_t: float | None  # world time of the latest CoherentSets
    latencies: int  # latencies recorded so far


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
# Analysis (plain functions of the samples)


def slope_per_min(times_s: Sequence[float], values: Sequence[float]) -> float | None:
    """Slope of the least-squares line through (time, value), per minute; None with fewer
    than two distinct times."""
    t = np.asarray(times_s, dtype=float)
    v = np.asarray(values, dtype=float)
    keep = np.isfinite(t) & np.isfinite(v)
    t, v = t[keep], v[keep]
    if t.size < 2 or np.ptp(t) == 0:
        return None
    return float(np.polyfit(t / 60.0, v, 1)[0])


def percentiles(values: Sequence[float]) -> dict[str, float | int | None]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"p50": None, "p95": None, "max": None, "count": 0}
    p50, p95 = np.percentile(v, [50, 95])
    return {"p50": float(p50), "p95": float(p95), "max": float(v.max()), "count": int(v.size)}


def steady(samples: Sequence[Sample], start: float, end: float | None) -> list[Sample]:
    """Samples with start <= t <= end (end None: no upper limit); all samples if fewer
    than two fall inside (a run too short for its warm-up)."""
    inside = [s for s in samples if s.t >= start and (end is None or s.t <= end)]
    return inside if len(inside) >= 2 else list(samples)


def memory_summary(samples: Sequence[Sample], window: Sequence[Sample]) -> dict[str, Any]:
    """Per process: RSS at the window's start and end, the run's max, the slope over the
    second half of the window (judged) and over all of it (reported).

    Why the second half: bounded buffers fill during the first part of a run (the sensors'
    history keeps 256 batches, 25.6 s at 10 Hz, ~30 MiB for an observer of the bench
    scenario) and then stay flat; a leak keeps growing in the second half too."""
    names = sorted({n for s in samples for n in s.rss_mb}, key=_process_order)
    out: dict[str, Any] = {}
    for name in names:
        series = [(s.t, s.rss_mb[name]) for s in window if name in s.rss_mb]
        everything = [s.rss_mb[name] for s in samples if name in s.rss_mb]
        middle = (series[0][0] + series[-1][0]) / 2 if series else 0.0
        late = [(t, v) for t, v in series if t >= middle]
        out[name] = {
            "start": series[0][1] if series else None,
            "end": series[-1][1] if series else None,
            "max": max(everything) if everything else None,
            "slope_mb_per_min": slope_per_min([t for t, _ in late], [v for _, v in late]),
            "slope_whole_window_mb_per_min": slope_per_min(
                [t for t, _ in series], [v for _, v in series]
            ),
            "samples": len(series),
        }
    return out


def cpu_summary(window: Sequence[Sample]) -> dict[str, float | None]:
    """Per process: CPU use over the window, in % of one core."""
    if len(window) < 2:
        return {}
    first, last = window[0], window[-1]
    span = last.t - first.t
    out: dict[str, float | None] = {}
    for name in sorted(set(first.cpu_s) & set(last.cpu_s), key=_process_order):
        used = last.cpu_s[name] - first.cpu_s[name]
        out[name] = None if span <= 0 else round(100.0 * used / span, 1)
    return out


def traffic_summary(
    window: Sequence[Sample], final: Mapping[str, Mapping[str, int]] | None
) -> dict[str, Any]:
    """Per key class: totals over the run and rates over the window."""
    out: dict[str, Any] = {}
    first = window[0] if window else None
    last = window[-1] if window else None
    span = 0.0 if first is None or last is None else last.t - first.t
    for kind, name in KEY_CLASSES.items():
        total = (final or {}).get(kind) or (last.traffic.get(kind) if last else None) or {}
        messages, nbytes = int(total.get("messages", 0)), int(total.get("bytes", 0))
        row: dict[str, Any] = {
            "messages": messages,
            "bytes": nbytes,
            "mean_bytes": None if messages == 0 else nbytes / messages,
            "messages_per_s": None,
            "bytes_per_s": None,
        }
        if first is not None and last is not None and span > 0:
            a, b = first.traffic.get(kind, {}), last.traffic.get(kind, {})
            row["messages_per_s"] = (b.get("messages", 0) - a.get("messages", 0)) / span
            row["bytes_per_s"] = (b.get("bytes", 0) - a.get("bytes", 0)) / span
        out[name] = row
    return out


def lag_summary(window: Sequence[Sample], dt: float) -> dict[str, Any]:
    """The world's latest step minus the fusion's latest fused step, over the window."""
    series = [
        (round(s.t, 3), (s.world_t - s.sets_t) / dt)
        for s in window
        if s.world_t is not None and s.sets_t is not None
    ]
    lags = [lag for _, lag in series]
    return {
        "series": [[t, round(lag, 3)] for t, lag in series],
        "mean": float(np.mean(lags)) if lags else None,
        "max": float(np.max(lags)) if lags else None,
        "slope_steps_per_min": slope_per_min([t for t, _ in series], lags),
    }


def _process_order(name: str) -> tuple[int, str]:
    order = ("router", "world", "observer", "glider", "fusion", BENCH)
    role = name.split("/", 1)[0]
    return (order.index(role) if role in order else len(order) - 1, name)


def evaluate_targets(measured: Mapping[str, float | None]) -> dict[str, Any]:
    """``{name: {"target", "op", "measured", "met"}}``; a missing measurement is not met."""
    out: dict[str, Any] = {}
    for name, (bound, op) in TARGETS.items():
        value = measured.get(name)
        ok = value is not None and math.isfinite(value)
        met = ok and (value <= bound if op == "<=" else value >= bound)  # type: ignore[operator]
        out[name] = {"target": bound, "op": op, "measured": value, "met": bool(met)}
    return out


def _finite(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def snapshot_summary(
    events: Sequence[tuple[float, str, str, dict[str, Any]]],
    stats: Mapping[str, Any] | None,
    traffic: Mapping[str, Any],
    world_steps: int,
) -> dict[str, Any]:
    """World steps published against what the sensors and the fusion made of them."""
    world = [d for _, _, kind, d in events if kind == "world_stopped"]
    sensors = {
        f"{d['role']}/{d['id']}": {k: v for k, v in d.items() if k not in ("role", "id")}
        for _, _, kind, d in events
        if kind == "sensor_stopped"
    }
    published = world[-1]["published"] if world else None
    s = stats or {}
    fused = s.get("snapshots_fused")
    return {
        "world_steps_planned": world_steps + 1,
        "world_steps_published": published,
        "truths_received_by_monitor": traffic["truth"]["messages"],
        "sensors": sensors,
        "snapshots_released": s.get("snapshots_released"),
        "snapshots_assembled": s.get("snapshots_assembled"),
        "snapshots_fused": fused,
        "snapshots_dropped": None
        if published is None or fused is None
        else int(published) - int(fused),
        "snapshots_skipped": s.get("snapshots_skipped"),
        "updates_published": s.get("updates_published"),
        "sets_received_by_monitor": traffic["sets"]["messages"],
        "accepted": s.get("accepted"),
        "rejected": s.get("rejected"),
        "late_dropped": s.get("late_dropped"),
        "duplicates": s.get("duplicates"),
        "estimator_errors": s.get("estimator_errors"),
        "unprocessed_at_exit": s.get("unprocessed_at_exit"),
        "open_times_at_exit": s.get("open_times"),
        "tracked_particles": s.get("tracked_particles"),
    }


def fusion_queue_summary(
    events: Sequence[tuple[float, str, str, dict[str, Any]]],
    started_at: float | None,
    start: float,
    end: float | None,
) -> dict[str, Any]:
    """The fusion's estimator queue (``backlog=`` of its status lines) over time."""
    if started_at is None:
        return {"series": [], "max": None, "slope_per_min": None}
    series = [
        (round(at - started_at, 3), d["backlog"])
        for at, _, kind, d in events
        if kind == "fusion_status"
    ]
    inside = [(t, b) for t, b in series if t >= start and (end is None or t <= end)]
    return {
        "series": [list(p) for p in series],
        "max": max((b for _, b in series), default=None),
        "slope_per_min": slope_per_min([t for t, _ in inside], [b for _, b in inside]),
    }


def analyse(
    *,
    settings: Settings,
    scenario: Scenario,
    samples: Sequence[Sample],
    events: Sequence[tuple[float, str, str, dict[str, Any]]],
    started_at: float | None,
    world_done_at: float | None,
    latencies_ms: Sequence[float],
    final_traffic: Mapping[str, Mapping[str, int]] | None,
    summary: Mapping[str, Any],
) -> dict[str, Any]:
    """Every figure of the JSON, from what was sampled and the launcher's summary."""
    assert scenario.world is not None
    world = scenario.world
    done = None if world_done_at is None or started_at is None else world_done_at - started_at
    window = steady(samples, settings.warmup, None)  # memory: until the stop began
    busy = steady(samples, settings.warmup, done)  # rates, lag, CPU: while the world ran
    fusion = summary.get("fusion") or {}
    stats = fusion.get("stats") if isinstance(fusion.get("stats"), dict) else None

    warm = next((s for s in samples if s.t >= settings.warmup), None)
    first_steady = warm.latencies if warm is not None else 0
    latencies = np.asarray(latencies_ms, dtype=float)
    update = (stats or {}).get("update_ms") or {}
    steady_latency = percentiles(latencies[first_steady:])
    update_p50 = _finite(update.get("p50"))
    beyond = (
        None
        if steady_latency["p95"] is None or update_p50 is None
        else steady_latency["p95"] - update_p50
    )

    memory = memory_summary(samples, window)
    judged = {n: m for n, m in memory.items() if n != BENCH}
    slopes = [m["slope_mb_per_min"] for m in judged.values() if m["slope_mb_per_min"] is not None]
    worst = max(judged, key=lambda n: judged[n]["slope_mb_per_min"] or -math.inf, default=None)
    traffic = traffic_summary(busy, final_traffic)
    lag = lag_summary(busy, world.dt)

    measured = {
        "latency_p95_beyond_update_ms": beyond,
        "memory_slope_mb_per_min": max(slopes) if slopes else None,
        "lag_slope_steps_per_min": lag["slope_steps_per_min"],
    }
    return {
        "latency_ms": {
            "steady": steady_latency,
            "all": percentiles(latencies),
            "update_ms": {k: update.get(k) for k in ("p50", "p95", "max", "mean", "count")},
            "p95_beyond_update": beyond,
            "steady_from_s": settings.warmup,
        },
        "traffic": traffic,
        "snapshots": snapshot_summary(events, stats, traffic, world.steps),
        "memory_mb": memory,
        "memory_worst_process": worst,
        "cpu_percent": cpu_summary(busy),
        "backlog": {
            "lag_steps": lag,
            "fusion_queue": fusion_queue_summary(events, started_at, settings.warmup, done),
            "unprocessed_at_exit": (stats or {}).get("unprocessed_at_exit"),
            "open_times_at_exit": (stats or {}).get("open_times"),
        },
        "windows_s": {
            "warmup": settings.warmup,
            "world_done": None if done is None else round(done, 3),
            "last_sample": round(samples[-1].t, 3) if samples else None,
            "samples": len(samples),
        },
        "ari_vs_offline_truth": fusion.get("ari_vs_offline_truth"),
        "evaluation_s": (fusion.get("evaluation") or {}).get("seconds"),
        "targets": evaluate_targets(measured),
    }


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


def describe(scenario: Scenario) -> dict[str, Any]:
    w = scenario.world
    assert w is not None
    return {
        "name": scenario.name,
        "flow": w.flow,
        "particles": w.n_particles,
        "layout": w.layout,
        "dt": w.dt,
        "rate_hz": w.rate,
        "steps": w.steps,
        "observers": {o.id: list(o.fov) for o in scenario.observers},
        "gliders": [g.id for g in scenario.gliders],
        "coverage": coverage(scenario),
        "router": scenario.router_endpoint,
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
            settings=settings,
            scenario=scenario,
            samples=sampler.samples,
            events=tap.snapshot(),
            started_at=sampler.started_at,
            world_done_at=None if world is None else world.done_at,
            latencies_ms=[] if monitor is None else monitor.recorder.latencies_ms(),
            final_traffic=None if monitor is None else monitor.traffic(),
            summary=result.summary,
        )
    )
    results["elapsed_s"] = round(time.monotonic() - began, 3)
    return results, result.exit_code


# --------------------------------------------------------------------------------------
# Output


def _f(value: Any, spec: str = ".1f") -> str:
    value = _finite(value)
    return "-" if value is None else format(value, spec)


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def markdown(results: Mapping[str, Any]) -> str:
    """The results as markdown tables (the README quotes them)."""
    s = results["scenario"]
    lat = results["latency_ms"]
    snap = results["snapshots"]
    lag = results["backlog"]["lag_steps"]
    queue_ = results["backlog"]["fusion_queue"]
    lines = [
        f"{s['particles']:,} particles ({s['flow']}), {_n(len(s['observers']), 'observer')} "
        f"(covering {_f(100 * (s['coverage'] or 0), '.0f')}% of the box), "
        f"{_n(len(s['gliders']), 'glider')}, {s['steps']} steps at {s['rate_hz']:g} Hz; "
        f"steady part from {results['windows_s']['warmup']:g} s; "
        f"{results['machine']['cpus']} CPUs, load {results['machine']['loadavg_at_start']}",
        "",
        "| quantity | p50 | p95 | max |",
        "|---|---:|---:|---:|",
    ]
    for label, row in (
        ("latency, steady (ms)", lat["steady"]),
        ("latency, whole run (ms)", lat["all"]),
        ("estimator update (ms)", lat["update_ms"]),
    ):
        lines.append(f"| {label} | {_f(row['p50'])} | {_f(row['p95'])} | {_f(row['max'])} |")
    lines += [
        "",
        "| key class | messages | msg/s | KB/s | mean KB |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, row in results["traffic"].items():
        lines.append(
            f"| {name} | {row['messages']:,} | {_f(row['messages_per_s'])} "
            f"| {_f(None if row['bytes_per_s'] is None else row['bytes_per_s'] / 1e3)} "
            f"| {_f(None if row['mean_bytes'] is None else row['mean_bytes'] / 1e3, '.2f')} |"
        )
    skipped = snap.get("snapshots_skipped") or {}
    rejected = snap.get("rejected") or {}
    lines += [
        "",
        "| snapshots | count |",
        "|---|---:|",
        f"| world steps published | {snap['world_steps_published']} |",
        f"| snapshots fused (reference included) | {snap['snapshots_fused']} |",
        f"| dropped (published - fused) | {snap['snapshots_dropped']} |",
        f"| sets published / received | {snap['updates_published']} / "
        f"{snap['sets_received_by_monitor']} |",
        f"| skipped (too few / backlog / stale) | {skipped.get('too_few_observed', '-')} / "
        f"{skipped.get('backlog', '-')} / {skipped.get('stale', '-')} |",
        f"| rejected messages / late | {sum(rejected.values()) if rejected else 0} / "
        f"{snap['late_dropped']} |",
        f"| lag world - fusion (steps): mean / max / slope per min | {_f(lag['mean'], '.2f')} / "
        f"{_f(lag['max'], '.0f')} / {_f(lag['slope_steps_per_min'], '.3f')} |",
        f"| fusion queue: max / slope per min | {_f(queue_['max'], '.0f')} / "
        f"{_f(queue_['slope_per_min'], '.3f')} |",
        "",
        "| process | RSS start (MiB) | end | max | slope, 2nd half (MiB/min) | slope, whole "
        "| CPU (% of a core) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    cpu = results["cpu_percent"]
    for name, m in results["memory_mb"].items():
        label = f"{name} (launcher + monitor, not judged)" if name == BENCH else name
        lines.append(
            f"| {label} | {_f(m['start'])} | {_f(m['end'])} | {_f(m['max'])} "
            f"| {_f(m['slope_mb_per_min'], '.2f')} "
            f"| {_f(m.get('slope_whole_window_mb_per_min'), '.2f')} | {_f(cpu.get(name), '.0f')} |"
        )
    lines += ["", "| target | bound | measured | met |", "|---|---:|---:|---|"]
    for name, t in results["targets"].items():
        lines.append(
            f"| {name} | {t['op']} {t['target']:g} | {_f(t['measured'], '.3g')} "
            f"| {'yes' if t['met'] else 'NO'} |"
        )
    return "\n".join(lines)


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


# --------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="world time to run, s (world steps = seconds * rate); default 130 (quick: 8)",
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
        "--warmup", type=float, default=None, help="seconds excluded at the start (10; quick 2)"
    )
    parser.add_argument(
        "--sample-every",
        type=float,
        default=None,
        help="seconds between memory and lag samples (2; quick 0.5)",
    )


def settings_from_args(args: argparse.Namespace) -> Settings:
    overrides = {
        k: v
        for k, v in (
            ("seconds", args.seconds),
            ("warmup", args.warmup),
            ("sample_every", args.sample_every),
        )
        if v is not None
    }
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=_json_default) + "\n")
    log.info("wrote %s (%.0f s)", args.out, results["elapsed_s"])
    for name, t in results["targets"].items():
        log.info(
            "target %s %s %g: measured %s, %s",
            name,
            t["op"],
            t["target"],
            _f(t["measured"], ".4g"),
            "met" if t["met"] else "NOT met",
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
