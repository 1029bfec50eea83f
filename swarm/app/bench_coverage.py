"""`swarm bench coverage`: static vs adaptive aerial observers with the same field-of-view
area, scored against the estimate that sees every particle.

Protocol, per flow (the double gyre and the Bickley jet with the settings of Table I,
estimator/table1.py, at fewer particles; the tank gyre of estimator/calibration.py, held out):

- the particles are advected over the flow's horizon at its snapshot step; their positions
  at t = 0 are known for all of them (the seeding: the estimator's reference);
- four observers whose rectangles together cover at most ``COVERAGE`` of the domain: the
  static arm keeps them at the centres of the domain's quadrants (today's layout, shrunk to
  that area); the adaptive arms start there and fly them with robots.coverage (a need map
  from what the observers have seen: how long each particle has been unseen, put where it
  is expected now; claims shared between the four so they do not converge);
- after every snapshot the online estimator is given the positions of the particles inside
  some field of view and NaN for the others; its labels are scored (adjusted Rand index)
  against those of the same estimator given every particle at that snapshot (the
  full-observation truth);
- reported: the ARI over time, at the end and averaged over the last tenth of the run, the
  particles never seen, the measured trust in the predictions, and the target of issue 14:
  the adaptive arm reaches the static arm's final ARI in half the horizon, or ends at least
  ``GAIN`` higher. When it does not, the JSON says by how much it missed.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from estimator import calibration
from estimator.table1 import FLOW_TITLES, FLOW_UNITS, FULL_CASES, Case, advected, scores
from robots import coverage
from swarm.wire.jsonio import write_json

log = logging.getLogger(__name__)

COVERAGE = 0.30
"""Largest fraction of the domain the observers see together at any time."""
OBSERVERS = (2, 2)
"""Columns x rows of the static layout (one observer per quadrant, as deploy/ has it)."""
GAIN = 0.1
"""The other half of the target: the adaptive arm's final ARI this much above static's."""
TRUST_AGES = (0.25, 0.5, 1.0, 2.0)
"""Ages (in units of the flow's stale_time) at which the JSON reports the measured trust."""
ARMS = ("static", "adaptive")
"""The two rows of the issue: today's layout, and the policy with its designed weights."""


WHERE = ("last_seen", "reckoned", "field", "model")
"""Where an arm expects each particle: where it was last seen (or seeded); by dead reckoning
along its last measured velocity (robots.coverage.ReckoningGain); along a flow field learned
from the observed tracks (robots.coverage.VelocityField); or where the flow really carries
it (in this simulation the model is the flow itself: an oracle, an upper bound)."""


@dataclass(frozen=True)
class Arm:
    """How one arm flies: ``adaptive`` or held at the static layout; the weights of the
    confidence and boundary needs (staleness always weighs 1); where the need is put
    (``where``, one of WHERE); and whether each particle's need is placed in proportion to
    the measured trust in its predicted position (robots.coverage.CatchRate) and spread
    over the domain for the rest (``trusted``)."""

    adaptive: bool
    why: str
    confidence: float = 1.0
    boundary: float = 1.0
    where: str = "last_seen"
    trusted: bool = False

    def __post_init__(self) -> None:
        if self.where not in WHERE:
            raise ValueError(f"where must be one of {', '.join(WHERE)}, got {self.where!r}")


ARM_SETTINGS = {
    "static": Arm(False, "today's layout: one observer per quadrant, held"),
    "adaptive": Arm(
        True,
        "the policy: staleness only, put where a flow field learned from the observed tracks "
        "carries each particle, in proportion to the measured trust in that prediction",
        confidence=0.0,
        boundary=0.0,
        where="field",
        trusted=True,
    ),
    "adaptive_untrusted": Arm(
        True,
        "ablation: the policy with every prediction trusted fully",
        confidence=0.0,
        boundary=0.0,
        where="field",
    ),
    "adaptive_reckoned": Arm(
        True,
        "ablation: the policy with dead reckoning along each particle's last velocity "
        "instead of the learned field",
        confidence=0.0,
        boundary=0.0,
        where="reckoned",
        trusted=True,
    ),
    "adaptive_with_confidence": Arm(
        True,
        "ablation: the policy with the first policy's confidence and boundary needs, 1 each",
        where="field",
        trusted=True,
    ),
    "first_policy": Arm(
        True,
        "the first policy (the adaptive arm until the learned field): confidence, staleness "
        "and boundary, 1 each, at the last-seen positions",
    ),
    "first_policy_no_confidence": Arm(
        True, "ablation of the first policy: without the confidence term", confidence=0.0
    ),
    "oracle_first_policy": Arm(
        True,
        "upper bound of the first policy: its three needs at the particles' true positions",
        where="model",
    ),
    "oracle_stale_only": Arm(
        True,
        "upper bound: staleness only at the particles' true positions (a perfect flow model)",
        confidence=0.0,
        boundary=0.0,
        where="model",
    ),
}
"""Every arm the bench runs: the two rows of the issue, ablations of the policy, the first
policy and one of its ablations (kept so that its measurement stays visible), and an
oracle that bounds what a flow model could give. The policy's settings were chosen on the
double gyre and the Bickley jet; the tank gyre was run once, after that choice."""


@dataclass(frozen=True)
class CoverageCase:
    """One flow: Table I's case at a particle count, the observers' limits and the grid."""

    case: Case
    max_speed: float  # domain units per time unit
    max_turn_rate: float  # rad per time unit
    grid: tuple[int, int]  # candidate centres, nx x ny
    stale_time: float  # time units: a particle unseen this long is 63% stale
    reach_time: float  # time units of travel that halve a target's score

    def motion(self) -> coverage.Motion:
        """Each of the four rectangles: 1/4 of COVERAGE of the domain, the domain's aspect;
        endurance: the whole horizon (stated, not modelled as a drain)."""
        (x0, x1), (y0, y1) = self.case.flow().bounds
        area = COVERAGE * (x1 - x0) * (y1 - y0) / (OBSERVERS[0] * OBSERVERS[1])
        aspect = (x1 - x0) / (y1 - y0)
        return coverage.Motion(
            width=math.sqrt(area * aspect),
            height=math.sqrt(area / aspect),
            max_speed=self.max_speed,
            max_turn_rate=self.max_turn_rate,
            endurance=self.case.horizon,
        )


CASES = {
    # Double gyre: domain 2 x 1, time nondimensional; the observer crosses the domain in 4
    # time units (the flow's top speed is pi A = 0.79) and turns half a circle per unit.
    "double_gyre": CoverageCase(
        replace(FULL_CASES["double_gyre"], particles="uniform:4000"),
        max_speed=0.5,
        max_turn_rate=math.pi,
        grid=(40, 20),
        stale_time=2.0,
        reach_time=2.0,
    ),
    # Bickley jet: domain 20 Mm x 6 Mm, time in days; 2.5 Mm/day (29 m/s, the jet's core
    # runs at 5.4 Mm/day) and half a circle per day.
    "bickley_jet": CoverageCase(
        replace(FULL_CASES["bickley_jet"], particles="grid:120:36"),
        max_speed=2.5,
        max_turn_rate=math.pi,
        grid=(80, 24),
        stale_time=4.0,
        reach_time=4.0,
    ),
}
# Held out: the tank gyre (estimator/calibration.py's held-out case: the paper's tank, 3
# sets, sigma 1.25), added after the policy was chosen on the two flows above and run once.
# Its limits follow the same rules as theirs, fixed before that run: the observer crosses the
# domain's long side in a fifth of the horizon (4.5 m in 30 s: 0.15 m/s, 0.6 of the gyre's
# top speed of 0.25 m/s; the double gyre's 0.5 and the jet's 2.5 do the same), turns half a
# circle in a fortieth of it (the jet's pi per day; pi / 3.75 rad/s), the grid's cells are
# 0.1 m, and the staleness and reach times are a tenth of the horizon.
HELD_OUT = {
    "tank": CoverageCase(
        calibration.HELD_OUT["tank"],
        max_speed=0.15,
        max_turn_rate=math.pi / 3.75,
        grid=(45, 30),
        stale_time=15.0,
        reach_time=15.0,
    ),
}
CASES = {**CASES, **HELD_OUT}
TITLES = {**FLOW_TITLES, "tank": calibration.TITLES["tank"]}
UNITS = {**FLOW_UNITS, "tank": ("m", "s")}
QUICK_PARTICLES = {"double_gyre": "uniform:800", "bickley_jet": "grid:48:15", "tank": "uniform:800"}


def quick(case: CoverageCase) -> CoverageCase:
    """Tests and CI: fewer particles and a snapshot every 5 of the flow's steps (every 0.5
    time units on the double gyre and the jet, every 5 s in the tank)."""
    small = replace(case.case, particles=QUICK_PARTICLES[case.case.name], dt=case.case.dt * 5)
    return replace(case, case=small)


def full_observation(case: Case, trajectory: np.ndarray) -> np.ndarray:
    """(snapshots - 1, n) labels of the estimator given every particle at every snapshot."""
    estimator = case.estimator("online")
    estimator.partial_fit(trajectory[0])
    rows = np.empty((len(trajectory) - 1, trajectory.shape[1]), dtype=np.int16)
    for i, snapshot in enumerate(trajectory[1:]):
        rows[i] = estimator.partial_fit(snapshot).labels_
    return rows


def run_arm(
    setup: CoverageCase,
    arm: Arm,
    times: np.ndarray,
    trajectory: np.ndarray,
    truth: np.ndarray,
) -> dict[str, Any]:
    """One arm over the run: ARI per snapshot, particles never seen, the observers' path.

    What the observers know is only what they saw (the tracks, the learned gain, field and
    catch rate, all updated after each snapshot); ``where="model"`` alone reads the flow."""
    case = setup.case
    flow = case.flow()
    bounds, period_x = flow.bounds, flow.period[0]
    motion = setup.motion()
    grid = coverage.Grid(bounds, *setup.grid)
    weights = coverage.NeedWeights(
        confidence=arm.confidence, boundary=arm.boundary, stale_time=setup.stale_time
    )
    policy = coverage.Policy(reach_time=setup.reach_time)
    neighbours = coverage.neighbour_index(trajectory[0])

    states = [
        coverage.ViewState(x, y) for x, y in coverage.static_layout(bounds, motion, *OBSERVERS)
    ]
    targets = [s.centre for s in states]
    n = trajectory.shape[1]
    tracks = coverage.seed_tracks(trajectory[0], times[0])
    gain = coverage.ReckoningGain.empty(case.dt, case.horizon)
    field = coverage.VelocityField.empty(grid, setup.stale_time)
    catch = coverage.CatchRate.empty(case.dt, case.horizon)
    expected = trajectory[0].copy()  # where each particle is expected at the last snapshot

    def predicted(i: int, dt: float) -> np.ndarray:
        """Where each particle is expected at snapshot i, from what was known at i - 1."""
        if arm.where == "model":
            return trajectory[i]
        if arm.where == "field":
            return field.advance(expected, dt, bounds, period_x) if dt > 0 else expected
        if arm.where == "reckoned":
            return coverage.predicted_positions(tracks, gain, times[i], bounds, period_x)
        return tracks.position

    estimator = case.estimator("online")
    estimator.partial_fit(trajectory[0])
    confidence = labels = None
    ari = np.empty(len(times) - 1)
    seen_fraction = np.empty(len(times) - 1)
    path = np.empty((len(times) - 1, len(states), 2))
    for i in range(1, len(times)):
        dt = times[i] - times[i - 1]
        if arm.adaptive:
            age = tracks.age(times[i - 1])
            boundary: np.ndarray | None = (
                None if labels is None else coverage.boundary_fraction(labels, neighbours)
            )
            need = coverage.particle_need(confidence, age, boundary, weights)
            where = predicted(i - 1, 0.0)
            if arm.trusted:
                trust = catch.rate(times[i - 1] - tracks.known_at)
                needs = coverage.trusted_need_map(where, need, trust, grid, period_x)
            else:
                needs = coverage.need_map(where, need, grid, period_x)
            window = coverage.window_scores(needs, grid, motion, period_x)
            for k, state in enumerate(states):
                claims = np.array([t for j, t in enumerate(targets) if j != k])
                targets[k] = coverage.choose_target(
                    state, window, grid, motion, claims, policy, period_x
                )
                states[k] = coverage.step_towards(state, targets[k], motion, dt, bounds, period_x)
        seen = np.zeros(n, dtype=bool)
        hoped = np.zeros(n, dtype=bool)  # expected inside a field of view
        ahead = predicted(i, dt) if arm.trusted else None
        for state in states:
            if coverage.aloft(state, motion):
                seen |= coverage.inside(trajectory[i], state.centre, motion, period_x)
                if ahead is not None:
                    hoped |= coverage.inside(ahead, state.centre, motion, period_x)
        if arm.trusted:
            catch = catch.learn(times[i] - tracks.known_at, hoped, seen)
        if arm.where == "reckoned":
            gain = gain.learn(tracks, trajectory[i], seen, times[i], period_x)
        if arm.where == "field":
            field = field.learn(tracks, trajectory[i], seen, times[i], dt, dt, period_x)
            expected = field.advance(expected, dt, bounds, period_x)  # with the new data
            expected[seen] = trajectory[i][seen]
        tracks = coverage.observe(tracks, trajectory[i], seen, times[i], dt, period_x)
        if seen.any():  # a snapshot that sees nothing says nothing: no update
            estimator.partial_fit(np.where(seen[:, None], trajectory[i], np.nan))
        labels, confidence = estimator.labels_, estimator.confidence_
        ari[i - 1] = scores(truth[i - 1], labels)[0]
        seen_fraction[i - 1] = seen.mean()
        path[i - 1] = [s.centre for s in states]
    ages = setup.stale_time * np.array(TRUST_AGES)
    return {
        "ari": ari,
        "seen_fraction": seen_fraction,
        "never_seen": int((~tracks.seen).sum()),
        "path": path,
        "catch_rate": dict(zip(TRUST_AGES, catch.rate(ages).tolist(), strict=True))
        if arm.trusted
        else None,
    }


def reach_time(times: np.ndarray, ari: np.ndarray, level: float) -> float | None:
    """The first snapshot time at which ``ari`` reaches ``level`` (None: never)."""
    hit = np.flatnonzero(ari >= level - 1e-12)
    return None if hit.size == 0 else float(times[hit[0]])


def stays_from(times: np.ndarray, ari: np.ndarray, level: float) -> float | None:
    """The snapshot time from which ``ari`` stays at or above ``level`` to the end (None:
    it ends below): unlike ``reach_time``, not carried by an early transient."""
    below = np.flatnonzero(ari < level - 1e-12)
    if below.size == 0:
        return float(times[0])
    return None if below[-1] == len(ari) - 1 else float(times[below[-1] + 1])


def verdict(times: np.ndarray, static: np.ndarray, adaptive: np.ndarray) -> dict[str, Any]:
    """The target of issue 14 on one flow, and by how much it was missed. The time half
    is judged at the first time the adaptive curve reaches static's final ARI, as the issue
    words it; ``adaptive_stays_above_static_final_from`` says when it stays there."""
    horizon = float(times[-1])
    level = float(static[-1])
    reached = reach_time(times, adaptive, level)
    gain = float(adaptive[-1] - static[-1])
    in_half = reached is not None and reached <= horizon / 2
    return {
        "static_final": level,
        "adaptive_final": float(adaptive[-1]),
        "gain": gain,
        "adaptive_reaches_static_final_at": reached,
        "static_reaches_own_final_at": reach_time(times, static, level),
        "adaptive_stays_above_static_final_from": stays_from(times, adaptive, level),
        "reached_in_half_the_horizon": in_half,
        "gained_at_least": GAIN,
        "gain_met": gain >= GAIN,
        "met": in_half or gain >= GAIN,
        "gain_short_by": max(0.0, GAIN - gain),
        "time_over_half_horizon": None if reached is None else reached - horizon / 2,
    }


def run_flow(setup: CoverageCase, arms: tuple[str, ...], seeds: tuple[int, ...]) -> dict[str, Any]:
    """Every arm on one flow for every seed (particles, landmarks and k-means), the ARI
    curves averaged over seeds; the target is judged on the averaged curves and per seed."""
    started = time.perf_counter()
    runs: dict[str, list[dict[str, Any]]] = {arm: [] for arm in arms}
    for seed in seeds:
        case = replace(setup.case, seed=seed)
        times, trajectory = advected(case)
        truth = full_observation(case, trajectory)
        for arm in arms:
            runs[arm].append(
                run_arm(replace(setup, case=case), ARM_SETTINGS[arm], times, trajectory, truth)
            )
    case = setup.case
    n = int(trajectory.shape[1])
    motion = setup.motion()
    (x0, x1), (y0, y1) = case.flow().bounds
    times = times[1:]
    tail = times >= times[-1] - 0.1 * case.horizon - 1e-9
    curves = {arm: np.array([r["ari"] for r in runs[arm]]) for arm in arms}
    out: dict[str, Any] = {
        "particles": n,
        "particle_layout": case.particles,
        "horizon": case.horizon,
        "dt": case.dt,
        "n_sets": case.n_sets,
        "seeds": list(seeds),
        "units": dict(zip(("length", "time"), UNITS[case.name], strict=True)),
        "observers": OBSERVERS[0] * OBSERVERS[1],
        "fov": {"width": motion.width, "height": motion.height},
        "fov_area_fraction": OBSERVERS[0] * OBSERVERS[1] * motion.area / ((x1 - x0) * (y1 - y0)),
        "max_speed": motion.max_speed,
        "max_turn_rate": motion.max_turn_rate,
        "endurance": motion.endurance,
        "stale_time": setup.stale_time,
        "reach_time": setup.reach_time,
        "times": times,
        "arms": {},
    }
    for arm in arms:
        curve = curves[arm]
        never = [r["never_seen"] for r in runs[arm]]
        out["arms"][arm] = {
            "why": ARM_SETTINGS[arm].why,
            "ari": curve.mean(axis=0),  # the mean over seeds at every snapshot
            "final_ari": float(curve[:, -1].mean()),
            "final_ari_per_seed": curve[:, -1],
            "mean_ari_last_tenth": float(curve[:, tail].mean()),
            "mean_ari": float(curve.mean()),
            "never_seen": float(np.mean(never)),
            "never_seen_per_seed": never,
            "never_seen_fraction": float(np.mean(never)) / n,
            "mean_seen_fraction": float(np.mean([r["seen_fraction"].mean() for r in runs[arm]])),
            "path_first_seed": runs[arm][0]["path"],
            "catch_rate_by_age_in_stale_times": [r["catch_rate"] for r in runs[arm]],
        }
    if "static" in arms:
        out["targets"] = {
            arm: {
                **verdict(times, curves["static"].mean(axis=0), curves[arm].mean(axis=0)),
                "met_per_seed": [
                    verdict(times, s, a)["met"]
                    for s, a in zip(curves["static"], curves[arm], strict=True)
                ],
            }
            for arm in arms
            if arm != "static"
        }
    out["seconds"] = time.perf_counter() - started
    return out


def run_benchmark(
    names: tuple[str, ...], *, quick_size: bool, seeds: tuple[int, ...], arms: tuple[str, ...]
) -> dict[str, Any]:
    flows = {}
    for name in names:
        setup = quick(CASES[name]) if quick_size else CASES[name]
        log.info("%s: %s particles, seeds %s", name, setup.case.particles, list(seeds))
        flows[name] = run_flow(setup, arms, seeds)
    return {
        "coverage": COVERAGE,
        "quick": quick_size,
        "seeds": list(seeds),
        "truth": "the same online estimator given every particle at every snapshot",
        "target": (
            f"adaptive reaches static's final ARI by half the horizon, or ends at least "
            f"{GAIN} ARI higher (judged on the ARI curves averaged over the seeds)"
        ),
        "flows": flows,
    }


def table(results: dict[str, Any]) -> str:
    """The printed (and docs') table: one row per flow and arm, then the verdicts."""
    lines = [
        "| flow | arm | final ARI | mean ARI, last tenth | never seen | seen per snapshot |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for name, flow in results["flows"].items():
        for arm, a in flow["arms"].items():
            lines.append(
                f"| {TITLES[name]} | {arm} | {a['final_ari']:.3f} | "
                f"{a['mean_ari_last_tenth']:.3f} | {a['never_seen']:.1f} of {flow['particles']} | "
                f"{a['mean_seen_fraction']:.1%} |"
            )
    lines.append("")
    for name, flow in results["flows"].items():
        unit = flow["units"]["time"] or "time units"
        for arm, t in flow.get("targets", {}).items():
            reached = t["adaptive_reaches_static_final_at"]
            when = "never" if reached is None else f"{reached:g} {unit}"
            stays = t["adaptive_stays_above_static_final_from"]
            after = "ends below it" if stays is None else f"stays above from {stays:g}"
            seeds = sum(t["met_per_seed"])
            lines.append(
                f"{TITLES[name]}, {arm}: target {'MET' if t['met'] else 'MISSED'}: "
                f"reaches static's final ARI {t['static_final']:.3f} at {when}, {after} (half "
                f"the horizon: {flow['horizon'] / 2:g}); final gain {t['gain']:+.3f} (needed "
                f"{GAIN:+.1f}); met on {seeds} of {len(t['met_per_seed'])} seeds"
            )
    return "\n".join(lines) + "\n"


ARM_STYLES = {
    "static": ("#7f7f7f", "-"),
    "adaptive": ("#1f77b4", "-"),
    "adaptive_untrusted": ("#17becf", "--"),
    "adaptive_reckoned": ("#bcbd22", "--"),
    "adaptive_with_confidence": ("#e377c2", "-."),
    "first_policy": ("#ff7f0e", "-"),
    "first_policy_no_confidence": ("#ff7f0e", ":"),
    "oracle_first_policy": ("#2ca02c", ":"),
    "oracle_stale_only": ("#9467bd", ":"),
}


def figure(results: dict[str, Any], path: Path) -> None:
    """ARI against the full-observation truth over time (mean over seeds), every arm, per
    flow; the static arm's final ARI and half the horizon marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flows = results["flows"]
    fig, axes = plt.subplots(1, len(flows), figsize=(6.0 * len(flows), 6.0), squeeze=False)
    for ax, (name, flow) in zip(axes.flat, flows.items(), strict=True):
        times = np.asarray(flow["times"])
        for arm, a in flow["arms"].items():
            colour, style = ARM_STYLES[arm]
            width = 2.0 if arm in ARMS else 1.1
            ax.plot(times, a["ari"], color=colour, ls=style, lw=width,
                    label=f"{arm} (never seen: {a['never_seen']:.1f})")  # fmt: skip
        if "static" in flow["arms"]:
            ax.axhline(flow["arms"]["static"]["ari"][-1], color="#d62728", ls=":", lw=1.0,
                       label="static final ARI")  # fmt: skip
        ax.axvline(flow["horizon"] / 2, color="#8c564b", ls="--", lw=0.8, label="half horizon")
        unit = flow["units"]["time"] or "nondimensional"
        ax.set_xlabel(f"time ({unit})")
        ax.set_ylabel("ARI vs full observation (unitless)")
        ax.set_ylim(-0.05, 1.05)
        target = flow.get("targets", {}).get("adaptive")
        verdict_text = ""
        if target is not None:
            stays = target["adaptive_stays_above_static_final_from"]
            verdict_text = (
                f"\nadaptive: target {'met' if target['met'] else 'missed'}, final gain "
                f"{target['gain']:+.3f}, "
                + ("ends below static's final" if stays is None else f"above it from {stays:g}")
            )
        ax.set_title(
            f"{TITLES[name]}: {flow['particles']} particles, {flow['observers']} observers, "
            f"{flow['fov_area_fraction']:.0%} of the domain, {len(flow['seeds'])} seeds"
            f"{verdict_text}",
            fontsize=9,
        )
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="JSON to write")
    parser.add_argument(
        "--figure", type=Path, metavar="FILE", help="PNG of the ARI over time per flow"
    )
    parser.add_argument(
        "--flows",
        nargs="+",
        choices=list(CASES),
        default=list(CASES),
        metavar="FLOW",
        help=f"which flows (default: all: {', '.join(CASES)})",
    )
    parser.add_argument(
        "--arms",
        nargs="+",
        choices=list(ARM_SETTINGS),
        default=list(ARM_SETTINGS),
        metavar="ARM",
        help=f"which arms (default: all: {', '.join(ARM_SETTINGS)})",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="fewer particles, a snapshot every 5 of the flow's steps: tests and CI (default: off)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0],
        metavar="N",
        help="seeds of the particles, landmarks and k-means; the curves are averaged (default: 0)",
    )


def run(args: argparse.Namespace) -> int:
    if len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds must be distinct, got {args.seeds}")
    results = run_benchmark(
        tuple(args.flows), quick_size=args.quick, seeds=tuple(args.seeds), arms=tuple(args.arms)
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, results)
    written = [f"wrote {args.out}"]
    if args.figure is not None:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        figure(results, args.figure)
        written.append(f"wrote {args.figure}")
    print(table(results) + "\n".join(written))
    return 0
