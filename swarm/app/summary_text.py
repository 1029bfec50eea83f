"""The few lines a person reads at the end of a ``swarm up`` run (the JSON is for files).

:func:`summary_lines` turns the run's summary (swarm.app.run_summary) into at most ~20
lines: how the run ended, the processes that failed, each boat's outcome with its time
and energy, the fusion's ARI and latency, and every file the run wrote. Pure: it reads
the summary dict only, so a field missing from a failed run is left out, never raised.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

# Beyond this many failed processes the rest are counted, not listed (the limit is ~20 lines).
MAX_FAILED_LISTED = 5


def summary_lines(summary: Mapping[str, Any]) -> list[str]:
    """The run in a few lines, for stdout."""
    lines = [_headline(summary)]
    lines += _failed_lines(summary.get("processes") or [])
    for boat, mission in (summary.get("boats") or {}).items():
        lines.append(_boat_line(str(boat), mission))
    fusion = summary.get("fusion")
    if isinstance(fusion, Mapping):
        lines.append(_fusion_line(fusion))
    written = summary.get("written") or {}
    if written:
        lines.append("wrote:")
        width = max(len(what) for what in written)
        lines += [f"  {what:<{width}}  {path}" for what, path in written.items()]
    return lines


def _headline(summary: Mapping[str, Any]) -> str:
    processes = summary.get("processes") or []
    failed = sum(1 for p in processes if not p.get("ok"))
    verdict = (
        f"all {len(processes)} processes exited cleanly"
        if not failed
        else f"{failed} of {len(processes)} processes failed"
    )
    ran = summary.get("run_s")
    ran_text = "" if ran is None else f" after {ran:.1f} s of run"
    ended = f"ended ({summary.get('ended_by')}){ran_text}"
    return f"scenario {summary.get('scenario')}: {ended}; {verdict}"


def _failed_lines(processes: Sequence[Mapping[str, Any]]) -> list[str]:
    failed = [p for p in processes if not p.get("ok")]
    lines = [
        f"  {p.get('name')}: {p.get('failure') or 'exit code ' + str(p.get('exit_code'))}"
        for p in failed[:MAX_FAILED_LISTED]
    ]
    if len(failed) > MAX_FAILED_LISTED:
        lines.append(f"  ... and {len(failed) - MAX_FAILED_LISTED} more (see the JSON summary)")
    return lines


def _boat_line(boat: str, mission: Mapping[str, Any]) -> str:
    """``boat 1 (coherent): reached in 59.7 s, energy 0.0175 m^2/s, motors on 1.6 s``."""
    text = (
        f"boat {boat} ({mission.get('planner')}): {mission.get('outcome')}"
        f"{_number(' in ', mission.get('time_s'), '.1f', ' s')}"
        # The boat's energy: the integral of |velocity through the water|^2 over time.
        f"{_number(', energy ', mission.get('effort'), '.4f', ' m^2/s')}"
        f"{_number(', motors on ', mission.get('motor_on_s'), '.1f', ' s')}"
    )
    detail = mission.get("detail")
    return f"{text} ({detail})" if detail else text


def _fusion_line(fusion: Mapping[str, Any]) -> str:
    """``fusion: 150 updates; ARI 0.995 against the offline truth; latency p50 42 ms, ...``."""
    parts = [f"fusion: {fusion.get('updates_published')} updates"]
    ari = fusion.get("ari_vs_offline_truth")
    if isinstance(ari, int | float):
        parts.append(f"ARI {ari:.3f} against the offline truth")
    else:
        why = (fusion.get("evaluation") or {}).get("why_no_ari")
        parts.append(f"no ARI ({why})" if why else "no ARI")
    latency = fusion.get("latency_ms") or {}
    if isinstance(latency.get("p50"), int | float) and isinstance(latency.get("p95"), int | float):
        parts.append(f"latency p50 {latency['p50']:.0f} ms, p95 {latency['p95']:.0f} ms")
    return "; ".join(parts)


def _number(prefix: str, value: object, spec: str, unit: str) -> str:
    """``prefix + value + unit``, or nothing when the value is missing."""
    if not isinstance(value, int | float):
        return ""
    return f"{prefix}{value:{spec}}{unit}"
