"""`swarm table1`: Table I of the paper, online and offline coherent sets scored against truth.

Protocol (see the README for the choices and their effect):

- particles advected by the flow model over the paper's horizon, every 0.1 time units;
- after every snapshot the online estimator (time average over all snapshots so far) and
  the offline one (that snapshot alone) give labels, scored against a truth with the
  adjusted Rand index, homogeneity and V-measure, and the scores are averaged over the
  scored snapshots;
- the same labels are scored against every truth of `TRUTHS` that applies to the flow; the
  main table uses ``Case.truth`` (default: the offline operator at the true lag, double
  gyre tau = 20, Bickley jet tau = 40, with many k-means restarts) and the JSON holds all.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robots.flows import FLOWS, BickleyJet, Flow, advect, grid_particles, uniform_particles

from .clustering import cluster_eigenfunctions
from .online import OnlineCoherentSets
from .truth import bickley_cells, transfer_operator_truths

log = logging.getLogger(__name__)

METRICS = ("ari", "homogeneity", "v_measure")
OPERATORS = ("online", "offline")

# Table I of the paper: (ARI, homogeneity, V-measure), averaged over snapshots.
PAPER = {
    "double_gyre": {"offline": (0.981, 0.965, 0.964), "online": (0.967, 0.940, 0.945)},
    "bickley_jet": {"offline": (0.696, 0.559, 0.628), "online": (0.745, 0.585, 0.663)},
}

# How people read the code names, in tables and figures.
FLOW_TITLES = {"double_gyre": "double gyre", "bickley_jet": "Bickley jet"}
TRUTH_TITLES = {
    "offline_final_lag": "offline operator at the true lag",
    "online_all_snapshots": "online operator, all snapshots",
    "transfer_final_lag": "transfer operator (Ulam) at the true lag",
    "transfer_time_averaged": "transfer operator (Ulam), time-averaged",
    "stream_function_cells": "stream-function cells",
}
# (length, time) units of each flow: the double gyre is nondimensional, the jet in Mm, days.
FLOW_UNITS = {"double_gyre": ("", ""), "bickley_jet": ("Mm", "days")}

# What the labels are scored against. The first two are the kernel operators' own last states
# (each is built to favour its own operator); the next two come from Ulam's box
# discretisation of the transfer operator (estimator/truth.py), which shares only the flow
# model and k-means with the estimators, and carry the two definitions of coherence in play;
# the last is the Bickley jet's Eulerian skeleton, from the formula of the flow alone.
TRUTHS = {
    "offline_final_lag": (
        "the offline kernel operator at the true lag (the pair t0, t0 + tau), "
        "truth_restarts k-means restarts: the paper's protocol as we read it; it is the "
        "offline operator's own last state, so it favours offline by construction"
    ),
    "online_all_snapshots": (
        "the online kernel operator after every snapshot (the time average over all lags), "
        "truth_restarts k-means restarts: the mirror image, the online operator's own last "
        "state"
    ),
    "transfer_final_lag": (
        "Ulam's transfer operator for the pair (t0, t0 + tau) from truth_samples^2 advected "
        "samples in each of about truth_boxes boxes (Froyland, Santitissadeekorn and "
        "Monahan 2010): no kernel, no eps, no tracked particle; the end-point definition "
        "of coherence that the offline operator uses"
    ),
    "transfer_time_averaged": (
        "the same Ulam forward-backward operators averaged over every snapshot lag (the "
        "discrete counterpart of the dynamic Laplacian, Froyland 2015): the whole-interval "
        "definition of coherence that the online operator uses"
    ),
    "stream_function_cells": (
        "Bickley jet only, no advection: the 9 cells of the steady stream function of the jet "
        "and its fastest wave in the frame moving with that wave (Rypina et al. 2007): "
        "northern background, 3 cat's eyes, jet, 3 cat's eyes, southern background; an "
        "Eulerian skeleton that ignores the chaotic transport the other two waves drive"
    ),
}


@dataclass(frozen=True)
class Case:
    """One flow of Table I: the flow, the particles, the time grid and the estimator."""

    name: str
    horizon: float  # the true lag tau: the truth is the offline operator at t = horizon
    dt: float
    n_sets: int
    sigma: float
    n_features: int
    particles: str  # "uniform:N" or "grid:NX:NY"
    periodic_x: bool = False
    burn_in: float = 0.25  # the first fraction of the horizon is not scored
    eps: float = 1e-5
    scale_eps: bool = True
    centre: bool = False
    truth: str = "offline_final_lag"  # which of TRUTHS the main table is scored against
    truth_restarts: int = 50
    truth_boxes: int = 3000  # Ulam truths: about this many square boxes over the domain
    truth_samples: int = 3  # Ulam truths: a truth_samples x truth_samples sub-grid per box
    seed: int = 0
    model: str | None = None  # the flow of robots.flows.FLOWS; None: the one called ``name``
    flow_params: tuple[tuple[str, float], ...] = ()  # its parameters other than the defaults

    def flow(self) -> Flow:
        return FLOWS[self.model or self.name].make(**dict(self.flow_params))

    def initial_positions(self, flow: Flow) -> np.ndarray:
        kind, *sizes = self.particles.split(":")
        if kind == "uniform":
            return uniform_particles(flow, int(sizes[0]), np.random.default_rng(self.seed))
        return grid_particles(flow, int(sizes[0]), int(sizes[1]))

    def estimator(self, operator: str, **overrides) -> OnlineCoherentSets:
        params = dict(
            n_sets=self.n_sets,
            kernel="gaussian",
            sigma=self.sigma,
            period=(self.flow().period[0], None) if self.periodic_x else None,
            eps=self.eps,
            scale_eps=self.scale_eps,
            centre=self.centre,
            operator=operator,
            n_features=self.n_features,
            random_state=self.seed,
        )
        params.update(overrides)
        return OnlineCoherentSets(**params)

    def truth_box(self) -> float:
        """Side of the Ulam boxes: about truth_boxes square boxes over the domain."""
        (x0, x1), (y0, y1) = self.flow().bounds
        return float(np.sqrt((x1 - x0) * (y1 - y0) / self.truth_boxes))


# The paper's settings; eps, scaling and centring are not given by the paper: these are the
# choices that reproduce each flow's sets (the README explains them and shows the others).
FULL_CASES = {
    "double_gyre": Case(
        "double_gyre",
        horizon=20.0,
        dt=0.1,
        n_sets=3,
        sigma=0.75,
        n_features=100,
        particles="uniform:20000",
        eps=1e-5,  # times n: the paper's formula, uncentred
    ),
    "bickley_jet": Case(
        "bickley_jet",
        horizon=40.0,
        dt=0.1,
        n_sets=9,
        sigma=1.0,
        n_features=200,
        particles="grid:180:55",
        periodic_x=True,
        eps=1e-3,  # unscaled and centred: the convention of d3s/deeptime (Klus et al.)
        scale_eps=False,
        centre=True,
    ),
}


def quick_case(case: Case) -> Case:
    """A reduced size for tests and CI: fewer particles, coarser snapshots and boxes."""
    particles = "uniform:1500" if case.name == "double_gyre" else "grid:60:25"
    return replace(
        case,
        particles=particles,
        dt=case.dt * 5,
        truth_restarts=10,
        truth_boxes=600,
        truth_samples=2,
    )


def scores(truth: np.ndarray, labels: np.ndarray) -> tuple[float, float, float]:
    """The three label-invariant scores of Table I: scikit-learn's adjusted Rand index,
    homogeneity and V-measure, from one contingency table (scikit-learn builds one per score,
    which made scoring 400 snapshots against several truths cost a minute)."""
    truth = np.unique(np.asarray(truth), return_inverse=True)[1].ravel()
    labels = np.unique(np.asarray(labels), return_inverse=True)[1].ravel()
    n = truth.size
    k = int(labels.max()) + 1
    table = np.bincount(truth * k + labels, minlength=(int(truth.max()) + 1) * k)
    table = table.reshape(-1, k).astype(float)
    rows, cols = table.sum(axis=1), table.sum(axis=0)
    # Adjusted Rand index from the pair confusion matrix, as scikit-learn computes it.
    same_both = (table * (table - 1)).sum()
    same_truth = (rows * (rows - 1)).sum() - same_both
    same_labels = (cols * (cols - 1)).sum() - same_both
    different = n * (n - 1) - same_both - same_truth - same_labels
    if same_truth == 0 and same_labels == 0:
        ari = 1.0
    else:
        ari = (
            2.0
            * (same_both * different - same_truth * same_labels)
            / (
                (same_both + same_truth) * (same_truth + different)
                + (same_both + same_labels) * (same_labels + different)
            )
        )
    homogeneity = _one_minus_conditional(table, cols, rows, n)
    completeness = _one_minus_conditional(table.T, rows, cols, n)
    total = homogeneity + completeness
    v_measure = 0.0 if total == 0 else 2.0 * homogeneity * completeness / total
    return float(ari), float(homogeneity), float(v_measure)


def _one_minus_conditional(
    table: np.ndarray, given: np.ndarray, marginal: np.ndarray, n: int
) -> float:
    """1 - H(rows | columns) / H(rows) of a contingency table (1 when H(rows) = 0)."""
    p = marginal[marginal > 0] / n
    entropy = -(p * np.log(p)).sum()
    if entropy == 0:
        return 1.0
    i, j = np.nonzero(table)
    counts = table[i, j]
    conditional = -(counts / n * np.log(counts / given[j])).sum()
    return float(1.0 - conditional / entropy)


@dataclass
class CaseResult:
    """Per-snapshot scores against every truth, and what the figure needs."""

    times: np.ndarray
    reference: np.ndarray
    truths: dict[str, np.ndarray] = field(default_factory=dict)  # truth -> labels
    # truth -> operator -> (snapshots, 3) scores
    per_snapshot: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    late_labels: dict[str, np.ndarray] = field(default_factory=dict)
    late_time: float = 0.0
    seconds: float = 0.0
    truth_seconds: dict[str, float] = field(default_factory=dict)
    main_truth: str = "offline_final_lag"  # the truth of the main table

    @property
    def truth(self) -> np.ndarray:
        """Labels of the truth the main table uses."""
        return self.truths[self.main_truth]


def advected(case: Case, flow: Flow | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The case's snapshot times (0..horizon every dt) and its particles advected over them,
    (snapshots, n, 2)."""
    flow = case.flow() if flow is None else flow
    times = np.linspace(0.0, case.horizon, round(case.horizon / case.dt) + 1)
    return times, advect(flow, case.initial_positions(flow), times)


def offline_truth(case: Case, trajectory: np.ndarray) -> np.ndarray:
    """The default truth: the offline operator at the true lag (the first and last
    snapshots), ``truth_restarts`` k-means restarts."""
    estimator = case.estimator("offline", n_init=case.truth_restarts)
    return estimator.fit(trajectory[[0, -1]]).labels_


def run_case(case: Case, *, progress: bool = True) -> CaseResult:
    """Advect, run both operators over every snapshot, compute the truths, and score every
    operator's labels at every snapshot against every truth."""
    if case.truth not in TRUTHS:
        raise ValueError(f"unknown truth {case.truth!r}; expected one of {', '.join(TRUTHS)}")
    start = time.perf_counter()
    flow = case.flow()
    if case.truth == "stream_function_cells" and not isinstance(flow, BickleyJet):
        raise ValueError("the stream_function_cells truth exists for the Bickley jet only")
    times, trajectory = advected(case, flow)
    n_steps = len(times) - 1
    result = CaseResult(times=times[1:], reference=trajectory[0], main_truth=case.truth)
    rng = np.random.default_rng(case.seed)

    clock = time.perf_counter()
    result.truths["offline_final_lag"] = offline_truth(case, trajectory)
    result.truth_seconds["offline_final_lag"] = time.perf_counter() - clock

    # "Late in the run" for the figure: three quarters of the horizon.
    late = round(0.75 * n_steps)
    result.late_time = float(times[late])
    labels = {}
    for operator in OPERATORS:
        estimator = case.estimator(operator)
        estimator.partial_fit(trajectory[0])
        rows = np.empty((n_steps, trajectory.shape[1]), dtype=np.int16)
        steps = tqdm(
            trajectory[1:], desc=f"{case.name} {operator}", disable=not progress, leave=False
        )
        for i, snapshot in enumerate(steps, start=1):
            estimator.partial_fit(snapshot)
            rows[i - 1] = estimator.labels_
            if i == late:
                result.late_labels[operator] = estimator.labels_.copy()
        labels[operator] = rows
        if operator == "online":
            # The online operator after every snapshot, clustered as the offline truth is.
            clock = time.perf_counter()
            clustering = cluster_eigenfunctions(
                estimator.eigenfunctions_, case.n_sets, rng, n_init=case.truth_restarts
            )
            result.truths["online_all_snapshots"] = clustering.labels
            result.truth_seconds["online_all_snapshots"] = time.perf_counter() - clock

    clock = time.perf_counter()
    transfer = transfer_operator_truths(
        flow,
        times,
        n_sets=case.n_sets,
        box=case.truth_box(),
        per_side=case.truth_samples,
        rng=rng,
        restarts=case.truth_restarts,
    )
    for name, sets in transfer.items():
        result.truths[f"transfer_{name}"] = sets.labels(trajectory[0])
    result.truth_seconds["transfer"] = time.perf_counter() - clock
    if isinstance(flow, BickleyJet):
        result.truths["stream_function_cells"] = bickley_cells(flow, trajectory[0], times[0])

    for name, truth in result.truths.items():
        result.per_snapshot[name] = {
            operator: np.array([scores(truth, row) for row in labels[operator]])
            for operator in OPERATORS
        }
    result.seconds = time.perf_counter() - start
    return result


def scored_snapshots(case: Case, times: np.ndarray, burn_in: float | None = None) -> np.ndarray:
    """Mask of the snapshots that are scored: those after the burn-in fraction of the run."""
    burn_in = case.burn_in if burn_in is None else burn_in
    return times >= burn_in * case.horizon - 1e-9


def summarise(
    case: Case, result: CaseResult, burn_in: float | None = None, truth: str | None = None
) -> dict:
    """Mean scores over the scored snapshots, as the JSON of `swarm table1` holds them."""
    scored = scored_snapshots(case, result.times, burn_in)
    per_snapshot = result.per_snapshot[case.truth if truth is None else truth]
    return {
        operator: dict(
            zip(METRICS, per_snapshot[operator][scored].mean(axis=0).round(4), strict=True)
        )
        for operator in OPERATORS
    }


def truth_agreement(result: CaseResult) -> dict:
    """Adjusted Rand index of every truth against every other (how much they differ)."""
    names = list(result.truths)
    return {
        a: {b: round(scores(result.truths[a], result.truths[b])[0], 4) for b in names}
        for a in names
    }


def main(
    *,
    out: Path,
    figure: Path | None = None,
    quick: bool = False,
    cases: tuple[str, ...] = tuple(FULL_CASES),
    progress: bool = True,
    overrides: dict | None = None,
) -> int:
    report: dict = {}
    variants: dict = {}
    truths: dict = {name: {} for name in TRUTHS}
    settings: dict = {
        "quick": quick,
        "overrides": overrides or {},
        "truths": TRUTHS,
        "cases": {},
    }
    results = {}
    for name in cases:
        case = quick_case(FULL_CASES[name]) if quick else FULL_CASES[name]
        case = replace(case, **(overrides or {}))
        log.info(
            "%s: %s, t = 0..%g every %g, %s",
            FLOW_TITLES.get(name, name),
            describe_particles(case.particles),
            case.horizon,
            case.dt,
            "quick size" if quick else "the paper's size",
        )
        result = run_case(case, progress=progress)
        results[name] = (case, result)
        report[name] = summarise(case, result)
        # The same run scored from the very first snapshot: the protocol choice that matters.
        variants.setdefault("every_snapshot_scored", {})[name] = summarise(case, result, 0.0)
        for truth in result.truths:  # stream_function_cells: the Bickley jet only
            truths[truth][name] = summarise(case, result, truth=truth)
        settings["cases"][name] = {
            **asdict(case),
            "truth_box_side": round(case.truth_box(), 4),
            "estimator": case.estimator("online").get_params(),
            "snapshots": len(result.times),
            "snapshots_scored": int(scored_snapshots(case, result.times).sum()),
            "truth_agreement_ari": truth_agreement(result),
            "truth_seconds": {k: round(v, 1) for k, v in result.truth_seconds.items()},
            "seconds": round(result.seconds, 1),
        }
        log.info("%s done in %.1f s", FLOW_TITLES.get(name, name), result.seconds)
    report["settings"] = settings
    report["variants"] = variants
    report["truths"] = truths
    report["paper"] = {
        name: {op: dict(zip(METRICS, values, strict=False)) for op, values in ops.items()}
        for name, ops in PAPER.items()
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=_jsonable))
    written = [f"wrote {out}"]
    if figure is not None:
        from .figures import table1_figure

        table1_figure(
            {name: (case, result) for name, (case, result) in results.items()},
            figure,
            flow_titles=FLOW_TITLES,
            truth_titles=TRUTH_TITLES,
            units=FLOW_UNITS,
        )
        written.append(f"wrote {figure}")
    sys.stdout.write(markdown(report, cases) + "\n".join(written) + "\n")
    return 0


def describe_particles(spec: str) -> str:
    """``uniform:1500`` -> ``1,500 particles (uniform)``; ``grid:60:25`` -> ``1,500 particles
    (60 x 25 grid)``."""
    kind, *sizes = spec.split(":")
    if kind == "grid":
        nx, ny = (int(v) for v in sizes)
        return f"{nx * ny:,} particles ({nx} x {ny} grid)"
    return f"{int(sizes[0]):,} particles ({kind})"


def markdown(report: dict, cases: tuple[str, ...]) -> str:
    """The README's Table I of a run, rounded to three decimals, beside the paper's."""
    lines = [
        "| flow | operator | ARI | homogeneity | V-measure | paper (ARI / hom. / V) |",
        "|---|---|---:|---:|---:|---|",
    ]
    for name in cases:
        for operator in ("offline", "online"):
            ours = report[name][operator]
            paper = PAPER.get(name, {}).get(operator)
            cells = [f"{ours[m]:.3f}" for m in METRICS]
            cells.append(" / ".join(f"{v:.3f}" for v in paper) if paper else "-")
            lines.append(
                f"| {FLOW_TITLES.get(name, name)} | {operator} | " + " | ".join(cells) + " |"
            )
    return "\n".join(lines) + "\n"


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value)}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--figure", type=Path, help="PNG file for the figure (like Fig. 7)")
    parser.add_argument("--quick", action="store_true", help="reduced size for tests and CI")
    parser.add_argument(
        "--case", action="append", choices=list(FULL_CASES), help="run only this case"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    protocol = parser.add_argument_group("protocol overrides (default: each flow's own settings)")
    protocol.add_argument("--eps", type=float, help="regulariser eps")
    protocol.add_argument(
        "--scale-eps", action=argparse.BooleanOptionalAction, help="regularise with n * eps"
    )
    protocol.add_argument(
        "--centre", action=argparse.BooleanOptionalAction, help="centre the Gram matrices"
    )
    protocol.add_argument("--burn-in", type=float, help="fraction of the run not scored")
    protocol.add_argument("--n-features", type=int, help="Nystrom landmarks")
    protocol.add_argument(
        "--truth",
        choices=list(TRUTHS),
        help="truth of the main table (the JSON's 'truths' holds the scores against all)",
    )
    protocol.add_argument(
        "--truth-boxes", type=int, help="about this many Ulam boxes for the transfer truths"
    )


def run(args: argparse.Namespace) -> int:
    cases = tuple(args.case or FULL_CASES)
    if args.truth == "stream_function_cells" and cases != ("bickley_jet",):
        # Checked here, before minutes of work: a usage error, not a traceback.
        log.error(
            "--truth stream_function_cells exists for the Bickley jet only: add --case bickley_jet"
        )
        return 2
    return main(
        out=args.out,
        figure=args.figure,
        quick=args.quick,
        cases=cases,
        progress=not args.no_progress,
        overrides={
            field_name: value
            for field_name, value in (
                ("eps", args.eps),
                ("scale_eps", args.scale_eps),
                ("centre", args.centre),
                ("burn_in", args.burn_in),
                ("n_features", args.n_features),
                ("truth", args.truth),
                ("truth_boxes", args.truth_boxes),
            )
            if value is not None
        },
    )
