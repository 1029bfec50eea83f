"""The figures of ``swarm bench swarm``, from what its run sampled, and their tables.

Plain functions of the samples, the processes' parsed output lines and the launcher's
summary (:func:`analyse`), testable without zenoh or processes; :func:`markdown` makes the
tables the README quotes. swarm.app.bench_swarm runs the swarm and samples it;
docs/benchmarks.md says what each figure measures, and why the targets are what they are.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.stages import STAGES
from swarm.app.evaluation import percentiles_ms
from swarm.app.scenario import Scenario
from swarm.wire import roles

# name -> (bound, comparison)
TARGETS: Mapping[str, tuple[float, str]] = {
    "latency_p95_beyond_update_ms": (60.0, "<="),
    "memory_slope_mb_per_min": (1.0, "<="),
    "lag_slope_steps_per_min": (2.0, "<="),
}
# The shortest steady part (s) that can measure a target: a slope fitted over a few seconds
# is noise (a single allocation or one late step moves it past the bound), so a shorter run
# (`--quick`) reports the value and does not judge it. The latency needs no minimum.
MIN_STEADY_S: Mapping[str, float] = {
    "memory_slope_mb_per_min": 60.0,
    "lag_slope_steps_per_min": 60.0,
}


# Monitor kinds (swarm.app.evaluation) -> key classes of the JSON: a sensor role's class is
# its source's label (observations, fixes).
KEY_CLASSES: Mapping[str, str] = {
    "truth": "truth",
    **{r.name: r.source.label for r in roles.sources() if r.source is not None},
    "sets": "sets",
}
BENCH = "bench"  # this process (the launcher and its monitor) in the memory table


# --------------------------------------------------------------------------------------
# The processes' output

_STATUS = re.compile(
    r"status: updates=(?P<updates>\d+) snapshots=(?P<snapshots>\d+) accepted=(?P<accepted>\d+)"
    r" rejected=(?P<rejected>\d+) late=(?P<late>\d+) tracked=(?P<tracked>\d+) live=\S+"
    r" backlog=(?P<backlog>\d+)"
)
_SENSOR_STOPPED = re.compile(
    rf"(?P<role>{'|'.join(map(re.escape, roles.source_roles()))}) (?P<id>\S+) stopped: "
    r"(?P<published>\d+) \w+ published, "
    r"(?P<received>\d+) truths received(?: \((?P<superseded>\d+) superseded\))?"
    r"(?:, rejected (?P<rejected>.*))?$"
)
_WORLD_STOPPED = re.compile(r"world stopped \(id \S+\): published (?P<published>\d+) truths")


def parse_line(line: str) -> tuple[str, dict[str, Any]] | None:
    """What a process's output line says that the benchmark uses, or None.

    ``("fusion_status", {...})`` for the fusion's status lines, ``("sensor_stopped",
    {...})`` for a sensor's exit line (an observer's, a glider's), ``("world_stopped", {...})``.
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


# --------------------------------------------------------------------------------------
# The samples, and what they show


@dataclass
class Sample:
    t: float  # seconds since the world's start (its ready line)
    rss_mb: dict[str, float]
    cpu_s: dict[str, float]
    traffic: dict[str, dict[str, int]]
    world_t: float | None  # latest world time the monitor heard
    sets_t: float | None  # world time of the latest CoherentSets
    latencies: int  # latencies recorded so far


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
    return {**percentiles_ms(v), "count": int(v.size)}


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
    names = sorted({n for s in samples for n in s.rss_mb}, key=process_order)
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
    for name in sorted(set(first.cpu_s) & set(last.cpu_s), key=process_order):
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
        if messages == 0 and kind not in ("truth", "sets"):
            continue  # a sensor role the scenario does not run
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


def process_order(name: str) -> tuple[int, str]:
    """Sort key of the memory and CPU tables: by role in the role table's order, then by
    name; this process (or any name of no role) last."""
    role = name.split("/", 1)[0]
    order = list(roles.ROLES)
    return (order.index(role) if role in order else len(order), name)


def evaluate_targets(
    measured: Mapping[str, float | None], steady_s: float | None = None
) -> dict[str, Any]:
    """``{name: {"target", "op", "measured", "met", "judged"}}``; a missing measurement is
    not met. With ``steady_s`` shorter than a target's MIN_STEADY_S the target is not
    judged: ``met`` is None and ``why`` says so."""
    out: dict[str, Any] = {}
    for name, (bound, op) in TARGETS.items():
        value = measured.get(name)
        ok = value is not None and math.isfinite(value)
        met = ok and (value <= bound if op == "<=" else value >= bound)  # type: ignore[operator]
        entry: dict[str, Any] = {"target": bound, "op": op, "measured": value, "met": bool(met)}
        needed = MIN_STEADY_S.get(name, 0.0)
        entry["judged"] = steady_s is None or steady_s >= needed
        if not entry["judged"]:
            entry["met"] = None
            entry["why"] = f"{steady_s:.0f} s of steady run, {needed:.0f} s needed"
        out[name] = entry
    return out


def verdict(target: Mapping[str, Any]) -> str:
    """``yes``, ``NO`` or ``not judged (why)``: the met column of the table and the log."""
    if target.get("met") is None:
        return f"not judged ({target.get('why')})"
    return "yes" if target["met"] else "NO"


def _steady_seconds(
    warmup: float, world_done: float | None, samples: Sequence[Sample]
) -> float | None:
    """How long the steady part lasted: from the warm-up to the world's end (or the last
    sample); None when nothing tells."""
    end = world_done if world_done is not None else (samples[-1].t if samples else None)
    return None if end is None else max(0.0, end - warmup)


def finite(value: Any) -> float | None:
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


def stage_summary(
    stages: Mapping[str, Any] | None, sets_transit_ms: Sequence[float]
) -> dict[str, Any]:
    """The fusion's stages (its stats' ``stages_ms``, estimator.stages; whole run) and the
    sets' transit to the monitor: ``{stage: {"p50", "p95", "max", "count"}}``, in the
    pipeline's order, and ``released_by``."""
    out: dict[str, Any] = {}
    for name in STAGES:  # the stats file's keys come sorted
        row = (stages or {}).get(name)
        if isinstance(row, Mapping):
            out[name] = {k: row.get(k) for k in ("p50", "p95", "max", "count")}
    out["sets_to_monitor"] = percentiles(sets_transit_ms)
    out["released_by"] = dict((stages or {}).get("released_by") or {})
    return out


def analyse(
    *,
    warmup: float,
    scenario: Scenario,
    samples: Sequence[Sample],
    events: Sequence[tuple[float, str, str, dict[str, Any]]],
    started_at: float | None,
    world_done_at: float | None,
    latencies_ms: Sequence[float],
    final_traffic: Mapping[str, Mapping[str, int]] | None,
    summary: Mapping[str, Any],
    sets_transit_ms: Sequence[float] = (),
) -> dict[str, Any]:
    """Every figure of the JSON, from what was sampled and the launcher's summary.

    ``sets_transit_ms``: per CoherentSets the monitor received, its receive time minus
    the sets' own stamp (the publication side of the latency, which the fusion's stages
    end before)."""
    assert scenario.world is not None
    world = scenario.world
    done = None if world_done_at is None or started_at is None else world_done_at - started_at
    window = steady(samples, warmup, None)  # memory: until the stop began
    busy = steady(samples, warmup, done)  # rates, lag, CPU: while the world ran
    fusion = summary.get("fusion") or {}
    stats = fusion.get("stats") if isinstance(fusion.get("stats"), dict) else None

    warm = next((s for s in samples if s.t >= warmup), None)
    first_steady = warm.latencies if warm is not None else 0
    latencies = np.asarray(latencies_ms, dtype=float)
    update = (stats or {}).get("update_ms") or {}
    steady_latency = percentiles(latencies[first_steady:])
    update_p50 = finite(update.get("p50"))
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
            "steady_from_s": warmup,
            "stages": stage_summary((stats or {}).get("stages_ms"), sets_transit_ms),
        },
        "traffic": traffic,
        "snapshots": snapshot_summary(events, stats, traffic, world.steps),
        "memory_mb": memory,
        "memory_worst_process": worst,
        "cpu_percent": cpu_summary(busy),
        "backlog": {
            "lag_steps": lag,
            "fusion_queue": fusion_queue_summary(events, started_at, warmup, done),
            "unprocessed_at_exit": (stats or {}).get("unprocessed_at_exit"),
            "open_times_at_exit": (stats or {}).get("open_times"),
        },
        "windows_s": {
            "warmup": warmup,
            "world_done": None if done is None else round(done, 3),
            "last_sample": round(samples[-1].t, 3) if samples else None,
            "samples": len(samples),
        },
        "ari_vs_offline_truth": fusion.get("ari_vs_offline_truth"),
        "evaluation_s": (fusion.get("evaluation") or {}).get("seconds"),
        "targets": evaluate_targets(measured, _steady_seconds(warmup, done, samples)),
    }


# --------------------------------------------------------------------------------------
# The scenario run, and the tables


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
        "shared_memory": "--no-shm" not in scenario.zenoh_args,
    }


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


def fmt(value: Any, spec: str = ".1f") -> str:
    """``value`` formatted, or "-" when it is missing or not a finite number."""
    value = finite(value)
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
        f"(covering {fmt(100 * (s['coverage'] or 0), '.0f')}% of the box), "
        f"{_n(len(s['gliders']), 'glider')}, {s['steps']} steps at {s['rate_hz']:g} Hz"
        f"{'' if s.get('shared_memory', True) else ', no shared memory (--no-shm)'}; "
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
        lines.append(f"| {label} | {fmt(row['p50'])} | {fmt(row['p95'])} | {fmt(row['max'])} |")
    stages = {k: v for k, v in (lat.get("stages") or {}).items() if k != "released_by"}
    if stages:
        released = lat["stages"].get("released_by") or {}
        how = ", ".join(f"{n} {c}" for n, c in released.items()) or "-"
        lines += [
            "",
            f"| where the time goes (ms, whole run; released: {how}) | p50 | p95 | max |",
            "|---|---:|---:|---:|",
        ]
        for name, row in stages.items():
            lines.append(f"| {name} | {fmt(row['p50'])} | {fmt(row['p95'])} | {fmt(row['max'])} |")
    lines += [
        "",
        "| key class | messages | msg/s | KB/s | mean KB |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, row in results["traffic"].items():
        lines.append(
            f"| {name} | {row['messages']:,} | {fmt(row['messages_per_s'])} "
            f"| {fmt(None if row['bytes_per_s'] is None else row['bytes_per_s'] / 1e3)} "
            f"| {fmt(None if row['mean_bytes'] is None else row['mean_bytes'] / 1e3, '.2f')} |"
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
        f"| lag world - fusion (steps): mean / max / slope per min | {fmt(lag['mean'], '.2f')} / "
        f"{fmt(lag['max'], '.0f')} / {fmt(lag['slope_steps_per_min'], '.3f')} |",
        f"| fusion queue: max / slope per min | {fmt(queue_['max'], '.0f')} / "
        f"{fmt(queue_['slope_per_min'], '.3f')} |",
        "",
        "| process | RSS start (MiB) | end | max | slope, 2nd half (MiB/min) | slope, whole "
        "| CPU (% of a core) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    cpu = results["cpu_percent"]
    for name, m in results["memory_mb"].items():
        label = f"{name} (launcher + monitor, not judged)" if name == BENCH else name
        lines.append(
            f"| {label} | {fmt(m['start'])} | {fmt(m['end'])} | {fmt(m['max'])} "
            f"| {fmt(m['slope_mb_per_min'], '.2f')} "
            f"| {fmt(m.get('slope_whole_window_mb_per_min'), '.2f')} "
            f"| {fmt(cpu.get(name), '.0f')} |"
        )
    lines += ["", "| target | bound | measured | met |", "|---|---:|---:|---|"]
    for name, t in results["targets"].items():
        lines.append(
            f"| {name} | {t['op']} {t['target']:g} | {fmt(t['measured'], '.3g')} | {verdict(t)} |"
        )
    return "\n".join(lines)
