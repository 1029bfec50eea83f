"""`swarm bench set-count`: the set count ``n_sets="auto"`` chooses over time, per flow,
beside the count known for that flow.

Each case runs the online estimator with ``n_sets="auto"`` on one flow with that flow's own
estimator settings (the paper's, as Table I and the tank demo use them; none chosen for the
count) and records ``n_sets_`` and the proposal of every update. Early on the particles
have had no time to disperse, every eigenvalue is still near 1 and no count is meant; the
JSON gives ``settled_at``, the time from which the count in force equals the truth to the
end of the window (None if it never does), and a case is "recovered" when it settles within
the first half of the window (``SETTLE_BY``). ``tuned`` marks the flows the criterion's one
setting was chosen on (estimator/set_count.py); the others were first run after it was fixed.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.metrics import adjusted_rand_score

from robots.flows import (
    BickleyJet,
    DoubleGyre,
    Flow,
    MixedCells,
    SingleGyre,
    advect,
    grid_particles,
    uniform_particles,
)
from swarm.wire.jsonio import write_json

from .online import OnlineCoherentSets
from .set_count import AUTO, GAP_FRACTION, PATIENCE

log = logging.getLogger(__name__)

SETTLE_BY = 0.5
"""Fraction of the window by which the count must have settled on the truth."""

_DOUBLE_GYRE = dict(sigma=0.75, eps=1e-5, scale_eps=True, centre=False, n_features=100)
_TANK = dict(sigma=1.25, eps=1e-3, scale_eps=True, centre=False, n_features=100)
_BICKLEY = dict(sigma=1.0, eps=1e-3, scale_eps=False, centre=True, n_features=200)


@dataclass(frozen=True)
class CountCase:
    """One flow, its known count and why, the particles and the estimator's settings."""

    name: str
    make_flow: Callable[[], Flow]
    truth: int
    why: str
    horizon: float
    dt: float
    particles: str  # "uniform:N" or "grid:NX:NY"
    params: dict[str, Any] = field(default_factory=dict)
    tuned: bool = False

    def positions(self, flow: Flow, rng: np.random.Generator) -> np.ndarray:
        kind, *sizes = self.particles.split(":")
        if kind == "uniform":
            return uniform_particles(flow, int(sizes[0]), rng)
        return grid_particles(flow, int(sizes[0]), int(sizes[1]))


def _tank(seed: int | None) -> Callable[[], Flow]:
    if seed is None:
        return SingleGyre
    return lambda: SingleGyre().perturbed(np.random.default_rng(seed))


def _bickley_params() -> dict[str, Any]:
    return dict(_BICKLEY, period=(BickleyJet().period[0], None))


CASES: tuple[CountCase, ...] = (
    CountCase("double_gyre", DoubleGyre, 3, "the paper: two gyres and the background",
              20.0, 0.5, "uniform:2000", _DOUBLE_GYRE, tuned=True),
    CountCase("bickley_jet", BickleyJet, 9, "the paper's reading: 6 eddies, the jet, 2 "
              "backgrounds", 40.0, 0.5, "grid:60:25", _bickley_params(), tuned=True),
    CountCase("tank", _tank(7), 3, "the paper's tank (the demo's noisy model, seed 7)",
              150.0, 2.0, "uniform:1500", _TANK, tuned=True),
    *(CountCase(f"cells_{n}", lambda n=n: MixedCells(cells=n), n,
                f"{n} sealed, stirred cells (by construction)", 20.0, 0.5,
                f"uniform:{700 * n}", _DOUBLE_GYRE, tuned=True) for n in (3, 4, 5)),
    # First run after GAP_FRACTION was fixed.
    CountCase("double_gyre_eps0.35_omega1.5pi", lambda: DoubleGyre(epsilon=0.35,
              omega=1.5 * math.pi), 3, "two gyres and the background, another forcing",
              20.0, 0.5, "uniform:2000", _DOUBLE_GYRE),
    CountCase("tank_seed11", _tank(11), 3, "the paper's tank count, another noisy model",
              150.0, 2.0, "uniform:1500", _TANK),
    CountCase("tank_true", _tank(None), 3, "the paper's tank count, the exact gyre",
              150.0, 2.0, "uniform:1500", _TANK),
    *(CountCase(f"cells_{n}", lambda n=n: MixedCells(cells=n), n,
                f"{n} sealed, stirred cells (by construction)", 20.0, 0.5,
                f"uniform:{700 * n}", _DOUBLE_GYRE) for n in (2, 6)),
)  # fmt: skip
CASE_NAMES = tuple(case.name for case in CASES)


def run_case(case: CountCase, *, max_sets: int, patience: int, seed: int) -> dict[str, Any]:
    """The count over time for one case, and whether it was recovered."""
    rng = np.random.default_rng(seed)
    flow = case.make_flow()
    times = np.arange(0.0, case.horizon + 0.5 * case.dt, case.dt)
    started = time.perf_counter()
    trajectory = advect(flow, case.positions(flow, rng), times)
    advected = time.perf_counter() - started
    est = OnlineCoherentSets(
        AUTO, max_sets=max_sets, count_patience=patience, random_state=seed, **case.params
    )
    est.partial_fit(trajectory[0])
    counts, proposed, update_ms = [], [], []
    for snapshot in trajectory[1:]:
        tick = time.perf_counter()
        est.partial_fit(snapshot)
        update_ms.append((time.perf_counter() - tick) * 1e3)
        if est.labels_.max() >= est.n_sets_:
            raise AssertionError(f"{case.name}: a label is not below n_sets_ {est.n_sets_}")
        counts.append(int(est.n_sets_))
        proposed.append(int(est.proposed_n_sets_))
    right = np.asarray(counts) == case.truth
    wrong = np.flatnonzero(~right)
    settled = 0 if wrong.size == 0 else int(wrong[-1]) + 1  # first index of the last run
    settled_at = float(times[1 + settled]) if settled < len(counts) else None
    return {
        "truth": case.truth,
        "why": case.why,
        "tuned_on": case.tuned,
        "times": [float(t) for t in times[1:]],
        "n_sets": counts,
        "proposed": proposed,
        "settled_at": settled_at,
        "recovered": settled_at is not None
        and settled_at <= times[0] + SETTLE_BY * (times[-1] - times[0]),
        "fraction_right": float(right.mean()),
        "final": counts[-1],
        "changes": int(np.count_nonzero(np.diff(counts))),
        "final_eigenvalues": [float(v) for v in est.eigenvalues_],
        # The stirred cells' sets are known particle by particle: the cell each starts in.
        "final_ari_vs_cells": float(
            adjusted_rand_score(np.floor(trajectory[0][:, 0]).astype(int), est.labels_)
        )
        if isinstance(flow, MixedCells)
        else None,
        "n_particles": int(trajectory.shape[1]),
        "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in case.params.items()},
        "advect_s": advected,
        "update_ms_median": float(np.median(update_ms)),
    }


def update_cost(n_particles: int, *, max_sets: int, patience: int, seed: int) -> dict[str, Any]:
    """Milliseconds per update on the paper's double gyre with ``n_particles``: a fixed count
    of 3 beside "auto" (the same snapshots, t = 0 .. 20 every 0.5)."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, n_particles, np.random.default_rng(seed))
    trajectory = advect(flow, x0, np.arange(0.0, 20.01, 0.5))
    out: dict[str, Any] = {"n_particles": n_particles}
    for label, n_sets in (("fixed_3", 3), ("auto", AUTO)):
        est = OnlineCoherentSets(
            n_sets, max_sets=max_sets, count_patience=patience, random_state=seed, **_DOUBLE_GYRE
        )
        est.partial_fit(trajectory[0])
        times, counts = [], []
        for snapshot in trajectory[1:]:
            tick = time.perf_counter()
            est.partial_fit(snapshot)
            times.append((time.perf_counter() - tick) * 1e3)
            counts.append(est.n_sets_)
        ms = np.asarray(times)
        settled = np.asarray(counts) == counts[-1]
        out[label] = {
            "median_ms": float(np.median(ms)),
            "max_ms": float(ms.max()),
            "median_ms_once_settled": float(np.median(ms[settled])),
            "final_n_sets": counts[-1],
        }
    return out


def run_benchmark(
    names: tuple[str, ...],
    *,
    max_sets: int,
    patience: int,
    seed: int,
    cost_particles: int = 0,
    sigma: float | None = None,
) -> dict[str, Any]:
    """Every named case; ``sigma`` replaces each case's kernel width (a sensitivity check:
    the count a flow shows may depend on the scale the kernel resolves)."""
    started = time.perf_counter()
    cases = {}
    for case in CASES:
        if case.name in names:
            log.info("case %s", case.name)
            if sigma is not None:
                case = dataclasses.replace(case, params={**case.params, "sigma": sigma})
            cases[case.name] = run_case(case, max_sets=max_sets, patience=patience, seed=seed)
    return {
        "criterion": (
            "largest k in 2..max_sets whose eigengap (constant function put back when "
            "centred) is at least gap_fraction of the largest; held for patience updates"
        ),
        "gap_fraction": GAP_FRACTION,
        "patience": patience,
        "max_sets": max_sets,
        "settle_by": SETTLE_BY,
        "seed": seed,
        "sigma_override": sigma,
        "cases": cases,
        "recovered": [name for name, c in cases.items() if c["recovered"]],
        "not_recovered": [name for name, c in cases.items() if not c["recovered"]],
        "update_cost": update_cost(cost_particles, max_sets=max_sets, patience=patience, seed=seed)
        if cost_particles
        else None,
        "elapsed_s": time.perf_counter() - started,
    }


def figure(results: dict[str, Any], path: Path) -> None:
    """The chosen count over time beside the truth, one panel per case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = results["cases"]
    columns = 3
    rows = math.ceil(len(cases) / columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(4.2 * columns, 2.6 * rows), squeeze=False, sharey=True
    )
    for ax, (name, case) in zip(axes.flat, cases.items(), strict=False):
        times = np.asarray(case["times"])
        ax.step(times, case["proposed"], where="post", color="#9e9e9e", lw=1.0,
                label="proposed")  # fmt: skip
        ax.step(times, case["n_sets"], where="post", color="#1f77b4", lw=2.0, label="n_sets_")
        ax.axhline(case["truth"], color="#d62728", ls="--", lw=1.2, label="truth")
        if case["settled_at"] is not None:
            ax.axvline(case["settled_at"], color="#2ca02c", ls=":", lw=1.2, label="settled")
        ax.axvspan(times[0] + SETTLE_BY * (times[-1] - times[0]), times[-1], color="#eeeeee",
                   zorder=0)  # fmt: skip
        verdict = "recovered" if case["recovered"] else "NOT recovered"
        held = "tuned on" if case["tuned_on"] else "held out"
        ax.set_title(f"{name}: {verdict} ({held})", fontsize=9)
        ax.set_xlabel("time (flow time units; tank: s)")
        ax.set_ylabel("sets (count)")
        ax.set_ylim(1.5, results["max_sets"] + 0.5)
    for ax in list(axes.flat)[len(cases) :]:
        ax.set_visible(False)
    axes.flat[0].legend(loc="upper right", fontsize=7)
    fig.suptitle(
        f"n_sets='auto': gap fraction {results['gap_fraction']}, patience "
        f"{results['patience']} updates (grey: where a recovered count must hold)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="JSON to write")
    parser.add_argument(
        "--figure", type=Path, metavar="FILE", help="PNG of the count over time per flow"
    )
    parser.add_argument(
        "--cases",
        nargs="+",
        choices=CASE_NAMES,
        default=list(CASE_NAMES),
        metavar="CASE",
        help=f"which flows (default: all: {', '.join(CASE_NAMES)})",
    )
    parser.add_argument(
        "--max-sets", type=int, default=10, metavar="N", help="largest count (default: 10)"
    )
    parser.add_argument(
        "--patience",
        type=int,
        default=PATIENCE,
        metavar="UPDATES",
        help=f"updates a new count must win in a row (default: {PATIENCE})",
    )
    parser.add_argument(
        "--cost-particles",
        type=int,
        default=0,
        metavar="N",
        help="also time updates, fixed 3 sets beside auto, on the double gyre with N "
        "particles (the fusion's scale: 20000; default: 0, not timed)",
    )
    parser.add_argument("--seed", type=int, default=0, help="particles, landmarks, k-means "
                        "(default: 0)")  # fmt: skip
    parser.add_argument(
        "--sigma",
        type=float,
        metavar="WIDTH",
        help="replace every case's kernel width, in its flow's length units, to see how the "
        "count depends on the scale the kernel resolves (default: each case's own)",
    )


def run(args: argparse.Namespace) -> int:
    if args.max_sets < 2 or args.patience < 1:
        raise ValueError("--max-sets must be at least 2 and --patience at least 1")
    if args.cost_particles < 0:
        raise ValueError(f"--cost-particles must be >= 0, got {args.cost_particles}")
    if args.sigma is not None and not (math.isfinite(args.sigma) and args.sigma > 0):
        raise ValueError(f"--sigma must be a positive width, got {args.sigma}")
    results = run_benchmark(
        tuple(args.cases),
        max_sets=args.max_sets,
        patience=args.patience,
        seed=args.seed,
        cost_particles=args.cost_particles,
        sigma=args.sigma,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, results)
    if args.figure is not None:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        figure(results, args.figure)
    for name, case in results["cases"].items():
        print(
            f"{name:32s} truth {case['truth']:2d}  final {case['final']:2d}  settled at "
            f"{case['settled_at']}  {'recovered' if case['recovered'] else 'NOT recovered'}  "
            f"rho^2 {', '.join(f'{v:.3f}' for v in case['final_eigenvalues'][:5])}"
        )
    cost = results["update_cost"]
    if cost is not None:
        for label in ("fixed_3", "auto"):
            print(
                f"update, {cost['n_particles']} particles, {label}: median "
                f"{cost[label]['median_ms']:.0f} ms, max {cost[label]['max_ms']:.0f} ms, "
                f"once settled {cost[label]['median_ms_once_settled']:.0f} ms"
            )
    log.info("wrote %s (%.0f s)", args.out, results["elapsed_s"])
    return 0
