"""`swarm navigate`: each planner's mission flown in the TRUE tank flow, over many pairs.

``execute`` is a pure executor (the simulated autopilot's mission logic and the boat
model); ``benchmark`` draws seeded start/goal pairs and noisy models of the gyre, plans
with the coherent, unaware and oracle planners and compares success and energy
(docs/planning.md has the JSON it writes)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from estimator import OnlineCoherentSets
from planner import baselines, strategy
from robots import boat, flows
from robots.boat import BoatState
from robots.mission_runner import NAV_LOITER_TIME, MissionRunner, Phase, RunnerConfig
from swarm.wire.mavlink import MissionItem

log = logging.getLogger(__name__)

__all__ = [
    "PLANNERS",
    "Run",
    "Settings",
    "add_arguments",
    "benchmark",
    "coherent_sets",
    "draw_figure",
    "execute",
    "make_pairs",
    "markdown",
    "run",
    "summarise",
]

PLANNERS = ("coherent", "unaware", "oracle")
DEFAULT_RUNNER = RunnerConfig()
"""How the simulated autopilot runs missions by default (frozen: one shared instance is safe)."""
WALL_PAIR = ((0.5, 0.3), (4.0, 0.3))
"""The planning notes' pair: along the bottom wall against its current."""


@dataclass(frozen=True)
class Run:
    """One mission flown: success, time (s) at the end, effort E (m^2/s), motor-on time
    (s), and the track (k, 2)."""

    success: bool
    time_s: float
    energy: float
    motor_on_s: float
    track: np.ndarray = field(repr=False)


def execute(
    mission: Sequence[MissionItem],
    start: BoatState,
    flow: flows.Flow,
    goal: tuple[float, float],
    *,
    radius: float = 0.2,
    deadline: float = 300.0,
    dt: float = 0.2,
    config: RunnerConfig = DEFAULT_RUNNER,
    escape: strategy.EscapeRule | None = None,
) -> Run:
    """Fly ``mission`` from ``start`` in ``flow`` until the goal, the deadline or its end.

    ``escape``: the ground station's rule for drift legs. While the boat drifts in a
    MAV_CMD_NAV_LOITER_TIME item and ``escape.should_escape(state, goal)``, the mission
    jumps to the next item (what MISSION_SET_CURRENT does on a real vehicle). None: no
    such rule, drifts run their full time.
    """
    runner = MissionRunner(config)
    runner.load(mission)
    state = start
    track = [state.position]
    success = boat.distance(state, goal) <= radius
    while not success and state.t - start.t < deadline:
        if (
            escape is not None
            and runner.phase is Phase.DRIFTING
            and runner.mission[runner.current].command == NAV_LOITER_TIME
            and runner.current + 1 < len(runner.mission)
            and escape.should_escape(state, goal)
        ):
            runner.jump(runner.current + 1)
        command, _ = runner.update(state)
        if runner.phase is Phase.COMPLETE:  # motors off for good
            break
        state = boat.step(state, command, flow, state.t, dt, config.limits)
        track.append(state.position)
        success = boat.distance(state, goal) <= radius
    return Run(
        success=bool(success),
        time_s=state.t - start.t,
        energy=state.effort - start.effort,
        motor_on_s=state.motor_time - start.motor_time,
        track=np.asarray(track),
    )


def make_pairs(
    n: int,
    rng: np.random.Generator,
    flow: flows.Flow,
    *,
    margin: float = 0.3,
    min_separation: float = 1.5,
) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """``n`` start/goal pairs: the wall pair first, then uniform draws ``margin`` m off the
    walls and at least ``min_separation`` m apart."""
    (xmin, xmax), (ymin, ymax) = flow.bounds
    pairs = [WALL_PAIR][:n]
    while len(pairs) < n:
        a = rng.uniform((xmin + margin, ymin + margin), (xmax - margin, ymax - margin), (2, 2))
        if np.linalg.norm(a[0] - a[1]) >= min_separation:
            pairs.append(((float(a[0, 0]), float(a[0, 1])), (float(a[1, 0]), float(a[1, 1]))))
    return pairs


def coherent_sets(
    model: flows.Flow,
    rng: np.random.Generator,
    *,
    particles: int = flows.TANK_PARTICLES,
    steps: int = 150,
    dt: float = 1.0,
    sigma: float = 1.25,
    n_sets: int = 3,
) -> tuple[strategy.SetTracks, OnlineCoherentSets]:
    """Coherent sets of ``particles`` uniform particles advected ``steps`` x ``dt`` s in
    ``model`` (the noisy model), fitted online snapshot by snapshot."""
    positions = [flows.uniform_particles(model, particles, rng)]
    estimator = OnlineCoherentSets(n_sets, sigma=sigma, random_state=rng)
    estimator.partial_fit(positions[0])
    for k in range(steps):
        positions.append(flows.step(model, positions[-1], k * dt, dt))
        estimator.partial_fit(positions[-1])
    times = np.arange(steps + 1) * dt
    return strategy.SetTracks.from_estimator(estimator, np.stack(positions), times), estimator


@dataclass(frozen=True)
class Settings:
    pairs: int = 50
    models: int = 5
    seed: int = 2022
    particles: int = flows.TANK_PARTICLES
    steps: int = 150
    sample_dt: float = 1.0
    sigma: float = 1.25
    n_sets: int = 3
    radius: float = 0.2
    deadline: float = 300.0
    dt: float = 0.2
    amplitude_sd: float = 0.1
    centre_sd: float = 0.1
    min_closing: float = strategy.StrategyParams.min_closing  # the escape rule's, m/s

    @classmethod
    def quick(cls, **overrides) -> Settings:
        values = dict(pairs=6, models=1, particles=1200)
        values.update(overrides)
        return cls(**values)


def _stats(runs: list[Run]) -> dict:
    ok = [r for r in runs if r.success]

    def median(values: list[float]) -> float | None:
        return float(np.median(values)) if values else None

    return {
        "success_rate": len(ok) / len(runs) if runs else None,
        "energy_median": median([r.energy for r in ok]),
        "motor_on_s_median": median([r.motor_on_s for r in ok]),
        "time_s_median": median([r.time_s for r in ok]),
    }


def _ratio(a: list[Run], b: list[Run]) -> float | None:
    ratios = [x.energy / y.energy for x, y in zip(a, b, strict=True) if x.success and y.success]
    ratios = [r for r in ratios if math.isfinite(r)]
    return float(np.median(ratios)) if ratios else None


def summarise(runs: dict[str, list[Run]], settings: Settings) -> dict:
    """The JSON document of a benchmark's runs (see the module doc)."""
    n = len(runs["coherent"])
    return {
        "pairs": n,
        "planners": {name: _stats(runs[name]) for name in PLANNERS},
        "coherent_energy_vs_unaware": _ratio(runs["coherent"], runs["unaware"]),
        "coherent_energy_vs_oracle": _ratio(runs["coherent"], runs["oracle"]),
        "coherent_succeeds_where_unaware_fails": sum(
            c.success and not u.success
            for c, u in zip(runs["coherent"], runs["unaware"], strict=True)
        ),
        "settings": {
            **vars(settings),
            "medians": "over each planner's successful runs",
            "energy": "effort E = integral of |u through water|^2 dt (m^2/s)",
        },
    }


def markdown(summary: dict) -> str:
    """The README's table of a benchmark, rounded, and the ratios under it."""
    lines = [
        "| planner | success | median energy E (m^2/s) | median motor-on (s) | median time (s) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, st in summary["planners"].items():
        cells = [
            _fmt(st["success_rate"], ".2f"),
            _fmt(st["energy_median"], ".3f"),
            _fmt(st["motor_on_s_median"], ".1f"),
            _fmt(st["time_s_median"], ".1f"),
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"{summary['pairs']} pairs; where both succeed, the coherent boat's median energy is "
        f"{_fmt(summary['coherent_energy_vs_unaware'], '.2f')} of the unaware boat's and "
        f"{_fmt(summary['coherent_energy_vs_oracle'], '.2f')} of the oracle's; it succeeds on "
        f"{summary['coherent_succeeds_where_unaware_fails']} pairs where the unaware boat fails.",
    ]
    return "\n".join(lines) + "\n"


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def benchmark(settings: Settings) -> tuple[dict, dict]:
    """Run every planner on every pair; returns (summary, details for the figure)."""
    rng = np.random.default_rng(settings.seed)
    truth = flows.SingleGyre()
    pairs = make_pairs(settings.pairs, rng, truth)
    models = []
    for m in tqdm(range(settings.models), desc="noisy models", disable=None, file=sys.stderr):
        noisy = truth.perturbed(
            rng, amplitude_sd=settings.amplitude_sd, centre_sd=settings.centre_sd
        )
        began = time.perf_counter()
        sets, estimator = coherent_sets(
            noisy, rng, particles=settings.particles, steps=settings.steps,
            dt=settings.sample_dt, sigma=settings.sigma, n_sets=settings.n_sets,
        )  # fmt: skip
        log.info("noisy model %d: coherent sets in %.1f s", m, time.perf_counter() - began)
        log.debug("noisy model %d: %s", m, noisy)
        models.append((noisy, sets, estimator))
    runs: dict[str, list[Run]] = {name: [] for name in PLANNERS}
    missions: list[dict[str, list[MissionItem]]] = []
    per_pair = []
    params = strategy.StrategyParams(min_closing=settings.min_closing)
    escape = strategy.EscapeRule.from_params(params)
    bar = tqdm(pairs, desc="pairs", unit="pair", disable=None, file=sys.stderr)
    for k, (start_xy, goal) in enumerate(bar):
        _, sets, _ = models[k % len(models)]
        heading = math.atan2(goal[1] - start_xy[1], goal[0] - start_xy[0])
        start = BoatState(start_xy[0], start_xy[1], heading)
        plans = {
            "coherent": strategy.plan_coherent(sets, start, goal, params),
            "unaware": baselines.plan_unaware(start, goal),
            "oracle": baselines.plan_oracle(truth, start, goal),
        }
        missions.append(plans)
        row = {
            "start": start_xy,
            "goal": goal,
            "model": k % len(models),
            "oracle_planned_energy": baselines.oracle_path(truth, start_xy, goal).planned_effort,
        }
        for name in PLANNERS:
            result = execute(
                plans[name], start, truth, goal,
                radius=settings.radius, deadline=settings.deadline, dt=settings.dt,
                escape=escape if name == "coherent" else None,
            )  # fmt: skip
            runs[name].append(result)
            row[name] = {
                "success": result.success,
                "energy": result.energy,
                "motor_on_s": result.motor_on_s,
                "time_s": result.time_s,
            }
        log.debug(
            "pair %d: %s",
            k,
            ", ".join(
                f"{n} {'reached' if row[n]['success'] else 'failed'} E={row[n]['energy']:.3f}"
                for n in PLANNERS
            ),
        )
        per_pair.append(row)
    summary = summarise(runs, settings)
    summary["oracle_planned_energy_median"] = float(
        np.median([row["oracle_planned_energy"] for row in per_pair])
    )
    summary["per_pair"] = per_pair
    details = {"pairs": pairs, "runs": runs, "missions": missions, "models": models}
    return summary, details


def draw_figure(details: dict, path: str | Path, pair: int = 0) -> None:
    """Fig. 9-like: coherent sets, the boats' tracks, start, goal and waypoints."""
    from planner.figures import BoatPath, draw_missions

    _, sets, _ = details["models"][pair % len(details["models"])]
    start, goal = details["pairs"][pair]
    boats = []
    for name in PLANNERS:
        r = details["runs"][name][pair]
        tag = "reached" if r.success else "failed"
        waypoints = np.array(strategy.mission_positions(details["missions"][pair][name]))
        boats.append(
            BoatPath(
                name,
                f"{name} ({tag}, E = {r.energy:.3f} m^2/s, {r.time_s:.0f} s)",
                r.track,
                waypoints.reshape(-1, 2),
            )
        )
    draw_missions(
        path,
        bounds=flows.SingleGyre().bounds,
        sets_xy=sets.reference,
        sets_labels=sets.labels,
        boats=boats,
        start=start,
        goal=goal,
        title="Tank gyre: coherent sets (noisy model) and missions in the true flow",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = Settings()
    parser.add_argument("--out", required=True, metavar="FILE.json", help="results (JSON)")
    parser.add_argument("--figure", metavar="FILE.png", help="figure of pair 0 (Fig. 9-like)")
    parser.add_argument("--quick", action="store_true", help="few pairs, one model (tests)")
    parser.add_argument(
        "--pairs", type=int, help=f"number of start/goal pairs (default: {defaults.pairs})"
    )
    parser.add_argument(
        "--models", type=int, help=f"number of noisy flow models (default: {defaults.models})"
    )
    parser.add_argument(
        "--seed", type=int, help=f"seed of everything drawn (default: {defaults.seed})"
    )
    parser.add_argument(
        "--min-closing",
        type=float,
        metavar="M/S",
        help="escape once the drift closes on the goal slower than this "
        f"(default: {strategy.StrategyParams.min_closing}; 0: only once it moves away)",
    )


def run(args: argparse.Namespace) -> int:
    overrides = {
        k: v
        for k in ("pairs", "models", "seed", "min_closing")
        if (v := getattr(args, k, None)) is not None
    }
    for k in ("pairs", "models"):
        if k in overrides and overrides[k] < 1:
            log.error("--%s must be at least 1, got %d", k, overrides[k])
            return 2
    settings = Settings.quick(**overrides) if args.quick else Settings(**overrides)
    began = time.perf_counter()
    summary, details = benchmark(settings)
    summary["settings"]["wall_time_s"] = round(time.perf_counter() - began, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2) + "\n")
    written = [f"wrote {out}"]
    if args.figure:
        Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
        draw_figure(details, args.figure)
        written.append(f"wrote {args.figure}")
    sys.stdout.write(markdown(summary) + "\n".join(written) + "\n")
    return 0
