"""The figures of ``swarm bench soak``, from what its run recorded, and their tables.

The kills (planned and done, with their times), the times the soak's client heard the
world, each sensor and the fusion, and the memory samples go in; :func:`analyse` gives
the JSON's figures (kills survived, updates lost, memory over time) and :func:`markdown`
its tables. Plain functions, testable without processes; swarm.app.soak runs the soak
and docs/benchmarks.md describes its protocol and figures.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.app.bench_swarm_analysis import fmt, process_order, slope_per_min

DATA_TIMEOUT = 60.0  # seconds after a restart for the victim's data to flow again


@dataclass(frozen=True)
class PlannedKill:
    """One kill of the schedule."""

    at: float  # seconds after the world's start
    victim: str  # process name ("observer/sw", "fusion")
    down: float  # seconds before the restart


@dataclass
class Kill:
    """One kill as it happened (monotonic times)."""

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


# --------------------------------------------------------------------------------------
# The figures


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
    names = sorted({n for _, rss in samples for n in rss}, key=process_order)
    out: dict[str, Any] = {}
    for name in names:
        series = [(t, rss[name]) for t, rss in samples if name in rss]
        steady = [(t, v) for t, v in series if t >= warmup] or series
        out[name] = {
            "start": steady[0][1] if steady else None,
            "end": series[-1][1] if series else None,
            "max": max(v for _, v in series) if series else None,
            "slope_mb_per_min": slope_per_min([t for t, _ in steady], [v for _, v in steady]),
            "series": [[t, v] for t, v in series],
        }
    return out


def analyse(
    *,
    kill_every: float,
    warmup: float,
    dt: float,
    sources: set[str],
    planned: int,
    kills: Sequence[Kill],
    unexpected: Sequence[Mapping[str, Any]],
    samples: Sequence[tuple[float, Mapping[str, float]]],
    truth_times: Sequence[float],
    sets: Sequence[tuple[float, float, tuple[str, ...]]],
    monitor_rejected: int | None,
    t0: float | None,
    stats: Mapping[str, Any] | None,
    replays: int,
    resumes: int,
) -> dict[str, Any]:
    """The soak's figures. ``sets``: (received, world t, sources) of every CoherentSets
    heard; ``sources``: the names of the scenario's sensors (a set lacking one is partial).
    """
    lost = updates_lost(truth_times, [t for _, t, _ in sets], dt)
    base = t0 if t0 is not None else 0.0
    kill_rows = [k.to_dict(base) for k in kills]
    died = {u["process"] for u in unexpected}
    for row, kill in zip(kill_rows, kills, strict=True):
        row["survived"] = (
            kill.data_at is not None
            and kill.data_at - (kill.restarted_at or kill.data_at) <= DATA_TIMEOUT
            and not died
        )
        row["updates_lost_in_window"] = _lost_between(lost["gaps"], kill.world_t, kill_every, dt)
    partial = sum(1 for _, _, src in sets if not sources <= set(src))
    return {
        "kills": {
            "planned": planned,
            "done": len(kills),
            "survived": sum(1 for r in kill_rows if r["survived"]),
            "by_role": _by_role(kill_rows),
            "list": kill_rows,
        },
        "unexpected_exits": list(unexpected),
        "world_steps_heard": len(truth_times),
        "sets_received": len(sets),
        "updates_lost": lost,
        "sets_missing_a_source": partial,
        "fusion_resumes": resumes,
        "history_replays": replays,
        "memory_mb": memory_over_time(samples, warmup),
        "monitor_rejected": monitor_rejected,
        "fusion_stats_at_exit": stats,
    }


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
# Output


def markdown(results: Mapping[str, Any]) -> str:
    """The results as markdown tables (the README quotes them)."""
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
            f"| {name} | {fmt(m['start'])} | {fmt(m['end'])} | {fmt(m['max'])} "
            f"| {fmt(m['slope_mb_per_min'], '.2f')} |"
        )
    return "\n".join(lines)


def _med(values: Sequence[float]) -> str:
    return "-" if not values else f"{float(np.median(values)):.1f}"


def _max(values: Sequence[float]) -> str:
    return "-" if not values else f"{max(values):.1f}"


def _pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100 * fraction:.2f}%"
