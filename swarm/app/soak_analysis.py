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
ATTACK_SETTLE_S = 5.0  # world seconds after an attack's end that still count as its window
KEPT_BAR = 0.95  # an attack's window keeps at least this fraction of its updates
LATENCY_BAR = 2.0  # ... and, for floods, p95 latency under this multiple of the quiet p95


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


@dataclass(frozen=True)
class PlannedAttack:
    """One attack of the schedule (swarm.app.attacks)."""

    at: float  # seconds after the world's start
    name: str


@dataclass
class AttackRun:
    """One attack as it happened: monotonic times, the world times heard at its start and
    end, and what the attack reported (or the error it raised)."""

    planned: PlannedAttack
    bar: str
    started_at: float
    world_start: float | None
    ended_at: float | None = None
    world_end: float | None = None
    result: dict[str, Any] | None = None
    error: str | None = None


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
    truth: Sequence[tuple[float, float]],
    sets: Sequence[tuple[float, float, tuple[str, ...]]],
    monitor_rejected: int | None,
    t0: float | None,
    stats: Mapping[str, Any] | None,
    replays: int,
    resumes: int,
    attacks: Sequence[AttackRun] = (),
) -> dict[str, Any]:
    """The soak's figures. ``truth``: (received, world t) of every world truth heard;
    ``sets``: (received, world t, sources) of every CoherentSets heard; ``sources``: the
    names of the scenario's sensors (a set lacking one is partial).
    """
    truth_times = [t for _, t in truth]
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
    latency = sets_latency(truth, sets, dt)
    return {
        "attacks": attack_outcomes(attacks, lost["gaps"], latency, kills, kill_every, dt, base),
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


def sets_latency(
    truth: Sequence[tuple[float, float]],
    sets: Sequence[tuple[float, float, tuple[str, ...]]],
    dt: float,
) -> list[tuple[float, float]]:
    """(world t, seconds from the world's truth to the sets of that step) of every sets
    message whose step's truth was heard: the whole pipeline's latency, sensors to fusion."""
    heard_at: dict[int, float] = {}
    for at, t in truth:
        heard_at.setdefault(round(t / dt), at)
    out = []
    for at, t, _ in sets:
        truth_at = heard_at.get(round(t / dt))
        if truth_at is not None:
            out.append((t, at - truth_at))
    return out


def _p95(values: Sequence[float]) -> float | None:
    return round(float(np.percentile(values, 95)), 4) if len(values) else None


def attack_outcomes(
    attacks: Sequence[AttackRun],
    gaps: Sequence[Sequence[float]],
    latency: Sequence[tuple[float, float]],
    kills: Sequence[Kill],
    kill_every: float,
    dt: float,
    t0: float,
) -> dict[str, Any]:
    """Each attack's window (world time from its start to ATTACK_SETTLE_S after its end):
    updates kept, p95 latency beside the quiet p95 (sets outside every attack's and
    kill's window), and whether the window met its bar."""
    windows = [
        (a.world_start, (a.world_end or a.world_start) + ATTACK_SETTLE_S)
        for a in attacks
        if a.world_start is not None
    ]
    windows += [(k.world_t, k.world_t + kill_every) for k in kills if k.world_t is not None]
    quiet = [s for t, s in latency if not any(lo <= t <= hi for lo, hi in windows)]
    quiet_p95 = _p95(quiet)
    rows = []
    for a in attacks:
        row: dict[str, Any] = {
            "attack": a.planned.name,
            "bar": a.bar,
            "at_s": round(a.started_at - t0, 3),
            "world_t": a.world_start,
            "result": a.result,
            "error": a.error,
        }
        if a.world_start is not None and a.error is None:
            start, end = a.world_start, (a.world_end or a.world_start) + ATTACK_SETTLE_S
            steps = round((end - start) / dt) + 1
            lost = _lost_between(gaps, start, end - start, dt)
            p95 = _p95([s for t, s in latency if start <= t <= end])
            kept = 1.0 - lost / steps
            met = {
                "none lost": lost == 0,
                "kept": kept >= KEPT_BAR,
                "latency": kept >= KEPT_BAR
                and p95 is not None
                and quiet_p95 is not None
                and p95 <= LATENCY_BAR * quiet_p95,
            }[a.bar]
            row.update(steps=steps, lost=lost, kept=round(kept, 4), p95_latency_s=p95, met=met)
        else:
            row["met"] = False
        rows.append(row)
    return {
        "done": len(rows),
        "met": sum(1 for r in rows if r["met"]),
        "quiet_p95_latency_s": quiet_p95,
        "list": rows,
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
    ]
    lines += _attack_lines(results.get("attacks"))
    lines += [
        "| process | RSS start (MiB) | end | max | slope (MiB/min) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, m in results["memory_mb"].items():
        lines.append(
            f"| {name} | {fmt(m['start'])} | {fmt(m['end'])} | {fmt(m['max'])} "
            f"| {fmt(m['slope_mb_per_min'], '.2f')} |"
        )
    return "\n".join(lines)


def _attack_lines(attacks: Mapping[str, Any] | None) -> list[str]:
    """One row per attack: its window's updates kept and p95 latency, and its bar."""
    if not attacks or not attacks["list"]:
        return []
    lines = [
        f"| attack (quiet p95 latency {fmt(attacks['quiet_p95_latency_s'], '.3f')} s) "
        "| world t | updates kept | p95 latency (s) | bar | held |",
        "|---|---:|---:|---:|---|---|",
    ]
    for row in attacks["list"]:
        kept = "-" if "kept" not in row else f"{row['steps'] - row['lost']} / {row['steps']}"
        lines.append(
            f"| {row['attack']} | {fmt(row['world_t'], '.1f')} | {kept} "
            f"| {fmt(row.get('p95_latency_s'), '.3f')} | {row['bar']} "
            f"| {'yes' if row['met'] else 'NO' + (': ' + row['error'] if row['error'] else '')} |"
        )
    return [*lines, ""]


def _med(values: Sequence[float]) -> str:
    return "-" if not values else f"{float(np.median(values)):.1f}"


def _max(values: Sequence[float]) -> str:
    return "-" if not values else f"{max(values):.1f}"


def _pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100 * fraction:.2f}%"
