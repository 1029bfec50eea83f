"""The summary of one ``swarm up`` run, and its figures.

:func:`summarise` makes the JSON summary: each process's outcome, how the run ended, the
fusion's figures (its stats file and the monitor's evaluation, swarm.app.evaluation) and
each boat's mission; with a figure path it also draws the fusion's final sets beside the
offline truth and, when there are boats, their tracks over the fused sets (Fig. 9).
docs/launcher.md describes every field.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from swarm.app.evaluation import Recorder, fusion_summary, reference_sets
from swarm.app.scenario import EstimatorSpec, FusionSpec, ReplaySpec, Scenario
from swarm.wire import schemas

log = logging.getLogger(__name__)

# The length unit of each flow's coordinates, for the figures' axes (the double gyre is
# nondimensional). Better read from the flow registry, robots.flows.FLOWS, once it has them.
LENGTH_UNITS = {"tank": "m", "bickley_jet": "Mm"}


def summarise(
    scenario: Scenario,
    *,
    scenario_file: str | None,
    ended_by: str,
    wall_s: float,
    run_s: float | None,
    processes: Sequence[Mapping[str, Any]],
    recorder: Recorder | None,
    stats_file: Path,
    figure: Path | None,
) -> dict[str, Any]:
    """The run's summary; ``recorder`` is the monitor's (None: the run had no monitor)."""
    started = time.time() - 1.0  # file times are coarse on some file systems
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "file": scenario_file,
        "router": scenario.router_endpoint,
        "duration_s": round(wall_s, 3),
        "run_s": None if run_s is None else round(run_s, 3),
        "ended_by": ended_by,
        "processes": list(processes),
        "fusion": None,
        "written": {},  # what -> path of every file this run wrote, for the human summary
    }
    missions = recorder.missions() if recorder is not None else {}
    if scenario.replay is not None and recorder is not None:
        record_replayed_truth(recorder, scenario.replay)
    if scenario.runs_fusion:
        fusion_figure = sets_figure(figure, missions)
        # A few silent seconds otherwise: the offline truth is computed from every step.
        log.info(
            "scoring the fusion's sets against the offline truth%s",
            "" if figure is None else " and drawing the figures",
        )
        summary["fusion"] = evaluate_fusion(
            scenario,
            recorder if recorder is not None else Recorder(),
            read_stats(stats_file),
            fusion_figure,
        )
        if fusion_figure is not None and _written_since(fusion_figure, started):
            summary["written"]["figure, sets beside the truth"] = str(fusion_figure)
    if missions:
        summary["boats"] = {boat: m.summary() for boat, m in missions.items()}
        if figure is not None and recorder is not None:
            if draw_missions_figure(figure, scenario, recorder, missions):
                summary["written"]["figure, boats over the sets"] = str(figure)
    return summary


def _written_since(path: Path, since: float) -> bool:
    """Whether ``path`` was (re)written at or after ``since`` (an old file does not count)."""
    try:
        return path.stat().st_mtime >= since
    except OSError:
        return False


def record_replayed_truth(recorder: Recorder, replay: ReplaySpec) -> None:
    """A replay's truth is its recording: the fusion is then scored against the
    estimator's offline result on the very data it was sent."""
    from swarm.wire.tracks import load_tracks

    try:
        tracks = load_tracks(replay.data, fps=replay.fps, dt=replay.given_dt)
    except (ValueError, OSError) as exc:
        log.warning("cannot read the replayed recording again: %s", exc)
        return
    recorder.add_recording(tracks.snapshots())


def read_stats(path: Path) -> dict[str, Any] | None:
    """The fusion's stats file (its ``--out``), None (and a warning) if it is missing or bad."""
    try:
        stats = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        log.warning("the fusion wrote no stats file")
        return None
    except (OSError, ValueError) as exc:
        log.warning("cannot read the fusion's stats file: %s", exc)
        return None
    if not isinstance(stats, dict):
        log.warning("fusion stats file holds %s, not an object", type(stats).__name__)
        return None
    return stats


def evaluate_fusion(
    scenario: Scenario,
    recorder: Recorder,
    stats: Mapping[str, Any] | None,
    figure: Path | None,
) -> dict[str, Any]:
    """The summary's ``fusion`` part, with the scenario's estimator and fusion settings."""
    estimator = scenario.estimator or EstimatorSpec()
    fusion = scenario.fusion or FusionSpec()
    try:
        return fusion_summary(
            recorder,
            estimator.estimator_params(),
            fusion.min_observed,
            stats,
            figure,
            figure_options={
                "units": None if scenario.world is None else LENGTH_UNITS.get(scenario.world.flow),
                "fields_of_view": [o.fov for o in scenario.observers],
            },
        )
    except Exception:  # a failed evaluation must not lose the rest of the summary
        log.exception("evaluating the fusion failed")
        return {"updates_published": None, "ari_vs_offline_truth": None, "stats": stats}


def sets_figure(figure: Path | None, missions: Mapping[str, Any]) -> Path | None:
    """Where the fusion's figure goes: ``figure``, or beside it when the boats' figure
    takes that name (``F.png`` -> ``F_sets.png``)."""
    if figure is None or not missions:
        return figure
    return figure.with_name(f"{figure.stem}_sets{figure.suffix}")


def draw_missions_figure(
    figure: Path,
    scenario: Scenario,
    recorder: Recorder,
    missions: Mapping[str, schemas.MissionStatus],
) -> bool:
    """Fig. 9-like: the fused sets at the reference time under the boats' tracks, on the
    domain of the scenario's world flow. Returns whether the figure was written."""
    from planner.figures import BoatPath, draw_missions
    from robots.flows import make_flow

    if scenario.world is None:
        log.warning("the scenario has no world (no flow domain): no figure of the missions")
        return False
    reference = reference_sets(recorder)
    if reference is None:
        log.warning("no sets or truth recorded: no figure of the missions")
        return False
    boats = [
        BoatPath(
            m.planner,
            f"boat {boat}, {m.planner}: {m.state} (E = {m.effort:.3f} m^2/s, {m.time_s:.0f} s)",
            m.track,
            m.waypoints,
        )
        for boat, m in missions.items()
    ]
    first = next(iter(missions.values()))
    try:
        figure.parent.mkdir(parents=True, exist_ok=True)
        draw_missions(
            figure,
            bounds=make_flow(scenario.world.flow).bounds,
            sets_xy=reference[0],
            sets_labels=reference[1],
            boats=boats,
            start=first.start,
            goal=first.goal,
            title="Tank: fused coherent sets (noisy model) and the boats in the true flow",
            sets_time=recorder.last_sets.t if recorder.last_sets is not None else None,
        )
        log.debug("wrote %s", figure)
        return True
    except Exception:  # a failed figure must not lose the summary
        log.exception("drawing the missions figure failed")
        return False
