"""`swarm bench confidence`: is the membership confidence calibrated?

On each flow, the online estimator runs over every snapshot as in `swarm table1` (the same
cases). At every scored snapshot each particle has a confidence and a label; its label
disagrees with a truth when it differs from the truth set its own set is matched to
(Hungarian, on the overlap). Two truths (``TRUTHS``): table1's, the offline operator at the
true lag, and where the particle ends up, the estimator's own sets after the last snapshot.
Particles of every scored snapshot are pooled and cut into ten confidence deciles; the table
gives the fraction that disagrees in each, and the ROC AUC of 1 - confidence as a predictor
of disagreement. Confidence is calibrated when that fraction falls from decile to decile.
Measured beside it: the alternatives of estimator.confidence and the label's persistence over
the last snapshots. The tank gyre and the classic double gyre were not used to choose.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from .clustering import label_mapping
from .confidence import ALTERNATIVES, TEMPERATURE, label_persistence, membership_confidence
from .table1 import FLOW_TITLES, FULL_CASES, Case, advected, offline_truth, quick_case, scores

log = logging.getLogger(__name__)

CHOSEN = "boundary_softmax"  # what OnlineCoherentSets.confidence_ is
PERSISTENCE = "label_persistence"
PERSISTENCE_SNAPSHOTS = 10  # the label's persistence over this many snapshots
DECILES = 10
# Which snapshots are pooled: table1's scored ones (after its burn-in), and the second half.
WINDOWS = {"scored": None, "second_half": 0.5}
TRUTHS = {
    "offline_final_lag": "the offline operator at the true lag (swarm table1's truth)",
    "online_final": "the online estimator's own sets after the last snapshot: where the "
    "particle ends up",
}

# Flows not used to choose the confidence: the tank's steady single gyre (as deploy/tank.toml
# computes its sets) and the classic double gyre of Shadden et al. 2005 (A 0.1, eps 0.1,
# period 10), other parameters than the paper's.
HELD_OUT = {
    "tank": Case(
        "tank",
        horizon=150.0,
        dt=1.0,
        n_sets=3,
        sigma=1.25,
        n_features=100,
        particles="uniform:3591",
        eps=1e-3,
    ),
    "double_gyre_classic": Case(
        "double_gyre_classic",
        horizon=20.0,
        dt=0.1,
        n_sets=3,
        sigma=0.75,
        n_features=100,
        particles="uniform:20000",
        model="double_gyre",
        flow_params=(("amplitude", 0.1), ("epsilon", 0.1), ("omega", 2 * np.pi / 10)),
    ),
}
CASES = {**FULL_CASES, **HELD_OUT}
TITLES = {**FLOW_TITLES, "tank": "tank gyre", "double_gyre_classic": "classic double gyre"}


def small_case(case: Case) -> Case:
    """table1's quick size for its flows; for the others 1,500 particles, 5x coarser steps."""
    if case.name in FULL_CASES:
        return quick_case(case)
    return replace(case, particles="uniform:1500", dt=case.dt * 5, truth_restarts=10)


@dataclass
class Pooled:
    """Per measure, the confidences of every particle at every pooled snapshot; and whether
    each label disagreed with the truth then."""

    times: list[float]
    confidence: dict[str, list[np.ndarray]]
    disagrees: dict[str, list[np.ndarray]]  # truth -> per snapshot
    confidence_ms: list[float]


def disagreement(labels: np.ndarray, truth: np.ndarray, n_sets: int) -> np.ndarray:
    """(n,) bool: the particle's set, matched to the truth's sets, is not its truth set."""
    return label_mapping(labels, truth, n_sets)[labels] != truth


def run_case(
    case: Case, *, temperature: float = TEMPERATURE, progress: bool = True
) -> tuple[Pooled, dict]:
    """Advect, compute the truth, run the online estimator and pool every scored snapshot."""
    started = time.perf_counter()
    times, trajectory = advected(case)
    truth = offline_truth(case, trajectory)
    estimator = case.estimator("online")
    estimator.partial_fit(trajectory[0])
    first = case.burn_in * case.horizon - 1e-9
    pooled = Pooled([], {}, {name: [] for name in TRUTHS}, [])
    scored_labels = []
    history: deque[np.ndarray] = deque(maxlen=PERSISTENCE_SNAPSHOTS)
    steps = tqdm(trajectory[1:], desc=case.name, disable=not progress, leave=False)
    for t, snapshot in zip(times[1:], steps, strict=True):
        estimator.partial_fit(snapshot)
        labels, values, centres = (
            estimator.labels_,
            estimator.eigenfunctions_,
            estimator.cluster_centers_,
        )
        history.append(labels)
        if t < first:
            continue
        with threadpool_limits(estimator.blas_threads, user_api="blas"):
            clock = time.perf_counter()
            chosen = membership_confidence(values, centres, temperature)
            pooled.confidence_ms.append((time.perf_counter() - clock) * 1e3)
        measures = {CHOSEN: chosen}
        measures.update(
            (name, f(values, centres)) for name, f in ALTERNATIVES.items() if name != CHOSEN
        )
        measures[PERSISTENCE] = label_persistence(np.array(history), labels)
        for name, value in measures.items():
            pooled.confidence.setdefault(name, []).append(value.astype(np.float32))
        pooled.disagrees["offline_final_lag"].append(disagreement(labels, truth, case.n_sets))
        scored_labels.append(labels)
        pooled.times.append(float(t))
    final = estimator.labels_
    pooled.disagrees["online_final"] = [
        disagreement(labels, final, case.n_sets) for labels in scored_labels
    ]
    info = {
        "particles": int(trajectory.shape[1]),
        "snapshots": len(times) - 1,
        "final_ari_against_offline_truth": round(scores(truth, final)[0], 4),
        "seconds": round(time.perf_counter() - started, 1),
    }
    return pooled, info


def decile_table(
    confidence: np.ndarray,
    disagrees: np.ndarray,
    rng: np.random.Generator,
    when: np.ndarray | None = None,
) -> dict:
    """Disagreement per confidence decile (ties cut at random), and the ROC AUC; with
    ``when`` (each value's snapshot time), when the surest decile's disagreements happened
    (counts in four equal spans of the pooled times)."""
    n = confidence.size
    order = np.lexsort((rng.random(n), confidence))
    decile = np.empty(n, dtype=np.intp)
    decile[order] = np.arange(n) * DECILES // n
    counts = np.bincount(decile, minlength=DECILES)
    wrong = np.bincount(decile, weights=disagrees, minlength=DECILES) / counts
    mean = np.bincount(decile, weights=confidence, minlength=DECILES) / counts
    both = 0 < disagrees.sum() < n
    auc = float(roc_auc_score(disagrees, -confidence)) if both else None
    low, high = float(wrong[0]), float(wrong[-1])
    extra = {}
    if when is not None:
        edges = np.linspace(float(when.min()), float(when.max()), 5)
        surest_wrong = when[(decile == DECILES - 1) & disagrees]
        extra["surest_decile_disagreements_by_time"] = {
            "edges": [round(float(x), 3) for x in edges],
            "counts": np.histogram(surest_wrong, bins=edges)[0].tolist(),
        }
    return {
        **extra,
        "disagreement": [round(float(x), 5) for x in wrong],
        "mean_confidence": [round(float(x), 4) for x in mean],
        "count": counts.tolist(),
        "auc": None if auc is None else round(auc, 4),
        "lowest_over_highest": round(low / high, 2) if high > 0 else None,
        "falls": bool(np.all(np.diff(wrong) <= 0)),
        "disagreement_overall": round(float(disagrees.mean()), 5),
    }


def summarise(case: Case, pooled: Pooled) -> dict:
    """Per truth, window and measure, the decile table of the pooled snapshots."""
    times = np.array(pooled.times)
    out: dict = {}
    for truth, per_snapshot in pooled.disagrees.items():
        out[truth] = {}
        for window, start in WINDOWS.items():
            keep = times >= (case.burn_in if start is None else start) * case.horizon - 1e-9
            if not keep.any():
                continue
            disagrees = np.concatenate([d for d, k in zip(per_snapshot, keep, strict=True) if k])
            when = np.repeat(times[keep], per_snapshot[0].size)  # every snapshot: all particles
            tables: dict = {"snapshots": int(keep.sum())}
            for name, values in pooled.confidence.items():
                rng = np.random.default_rng(case.seed)  # the same ties for every measure
                kept = np.concatenate([v for v, k in zip(values, keep, strict=True) if k])
                tables[name] = decile_table(kept, disagrees, rng, when)
            out[truth][window] = tables
        out[truth]["per_snapshot"] = {
            "t": [round(t, 4) for t in pooled.times],
            "disagreement": [round(float(d.mean()), 5) for d in per_snapshot],
        }
    return out


def markdown(
    report: dict,
    names: tuple[str, ...],
    rows: tuple[tuple[str, str, str], ...],
) -> str:
    """Disagreement (%) per confidence decile, lowest first: one row per (flow, truth,
    window, measure) of ``rows`` ((truth, window, measure); "*" for every measure)."""
    head = " | ".join(f"d{j + 1}" for j in range(DECILES))
    lines = [
        f"| flow | truth | pooled | confidence | {head} | AUC | d1 / d10 |",
        "|---|---|---|---|" + "---:|" * (DECILES + 2),
    ]
    for name in names:
        for truth, window, wanted in rows:
            tables = report[name][truth].get(window, {})
            for measure, table in tables.items():
                if measure == "snapshots" or wanted not in ("*", measure):
                    continue
                lines.append(
                    f"| {TITLES.get(name, name)} | {truth} | {window} | " + _row(measure, table)
                )
    return "\n".join(lines) + "\n"


def _row(measure: str, table: dict) -> str:
    """The cells of one measure's row, from its name on."""
    cells = " | ".join(f"{100 * x:.1f}" for x in table["disagreement"])
    ratio = table["lowest_over_highest"]
    auc = "-" if table["auc"] is None else f"{table['auc']:.3f}"
    return f"{measure} | {cells} | {auc} | {'inf' if ratio is None else f'{ratio:g}'} |"


def main(
    *,
    out: Path,
    figure: Path | None = None,
    quick: bool = False,
    cases: tuple[str, ...] = tuple(CASES),
    temperature: float = TEMPERATURE,
    progress: bool = True,
) -> int:
    report: dict = {}
    settings: dict = {
        "quick": quick,
        "temperature": temperature,
        "chosen": CHOSEN,
        "persistence_snapshots": PERSISTENCE_SNAPSHOTS,
        "truths": TRUTHS,
        "windows": {
            k: "after the burn-in" if v is None else f"t >= {v} horizon" for k, v in WINDOWS.items()
        },
        "held_out": list(HELD_OUT),
        "cases": {},
    }
    for name in cases:
        case = small_case(CASES[name]) if quick else CASES[name]
        pooled, info = run_case(case, temperature=temperature, progress=progress)
        report[name] = summarise(case, pooled)
        ms = np.array(pooled.confidence_ms)
        settings["cases"][name] = {
            **asdict(case),
            **info,
            "confidence_ms_median": round(float(np.median(ms)), 3),
            "confidence_ms_max": round(float(ms.max()), 3),
        }
        log.info("%s done in %.1f s", TITLES.get(name, name), info["seconds"])
    report["settings"] = settings
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    written = [f"wrote {out}"]
    if figure is not None:
        from .figures import calibration_figure

        calibration_figure(
            report,
            cases,
            figure,
            titles=TITLES,
            chosen=CHOSEN,
            truth="offline_final_lag",
            other_truth="online_final",
        )
        written.append(f"wrote {figure}")
    text = "Labels disagreeing with the truth (%) per confidence decile, every measure:\n"
    text += markdown(report, cases, (("offline_final_lag", "scored", "*"),))
    text += f"\n{CHOSEN} (confidence_), every truth and window:\n"
    text += markdown(report, cases, tuple((t, w, CHOSEN) for t in TRUTHS for w in WINDOWS))
    sys.stdout.write(text + "\n".join(written) + "\n")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--figure", type=Path, help="PNG file: disagreement per decile")
    parser.add_argument(
        "--quick", action="store_true", help="1,500 particles, coarser steps: well under 1 min"
    )
    parser.add_argument(
        "--case",
        action="append",
        choices=list(CASES),
        help="run only this flow (repeatable; default: all, " + ", ".join(HELD_OUT) + " held out)",
    )
    parser.add_argument(
        "--temperature",
        type=float,
        default=TEMPERATURE,
        metavar="Z",
        help=f"softness of the assignment, in boundary-margin units (default: {TEMPERATURE:g})",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    if not args.temperature > 0:
        log.error("--temperature must be positive, got %g", args.temperature)
        return 2
    return main(
        out=args.out,
        figure=args.figure,
        quick=args.quick,
        cases=tuple(args.case or CASES),
        temperature=args.temperature,
        progress=not args.no_progress,
    )
