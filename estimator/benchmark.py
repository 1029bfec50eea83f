"""`swarm bench estimator`: what the low-rank solver costs and how close it is to exact.

On the double gyre: Nystrom against the exact solver (and deeptime's dense KernelCCA,
offline, when installed) at a few sizes, then the default solver at the paper's scale
(20,000 particles, 201 snapshots), each measurement in a fresh process for its memory
peak. docs/estimator.md says what is compared and how memory is measured.

Over 600 lines: the runner, its child process and its table are one measurement, read
together."""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import logging
import os
import platform
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from sklearn.metrics import adjusted_rand_score
from threadpoolctl import threadpool_info, threadpool_limits
from tqdm import tqdm

from robots.flows import DoubleGyre, advect, uniform_particles

from .clustering import cluster_eigenfunctions
from .compiled import warm_up
from .online import OnlineCoherentSets

log = logging.getLogger(__name__)

MIB = 2**20
DEFAULTS = OnlineCoherentSets().get_params()

# Targets: name -> (bound, comparison). Memory is the absolute peak of the process.
# "scale" is the paper's size (20,000 particles), "large" five times it.
TARGETS = {
    "scale_update_ms_median": (20.0, "<="),
    "scale_update_ms_p95": (30.0, "<="),
    "scale_floor_ratio": (1.0, "<="),
    "scale_peak_mb": (1.5 * 1024, "<="),
    "scale_ari_vs_today_min": (0.999, ">="),
    "scale_ari_vs_today_final": (0.999, ">="),
    "large_update_ms_median": (100.0, "<="),
    "large_peak_mb": (2 * 1024, "<="),
    "large_eig_err_vs_today": (1e-3, "<="),
    "nystrom_ari_vs_exact": (0.98, ">="),
    "nystrom_eig_err_vs_exact": (1e-3, "<="),
}
# "Today's solver": the arithmetic before single-precision blocks (precision "double"):
# the reference the fast update's labels are held to.
TODAY = {"precision": "double"}


@dataclass(frozen=True)
class Settings:
    """What is measured. The estimator's own parameters are its defaults (``DEFAULTS``)."""

    comparison_sizes: tuple[int, ...] = (1000, 2000, 4000)
    compare_times: tuple[float, ...] = (10.0, 20.0)
    offline_lag: float = 20.0
    timing_updates: int = 10
    timing_dt: float = 0.1
    scale_n: int = 20_000
    large_n: int | None = 100_000  # None: no large run
    scale_snapshots: int = 201
    scale_dt: float = 0.1
    sigma: float = 0.75
    n_sets: int = 3
    seed: int = 0
    # deeptime's fit runs with as many BLAS threads as our estimator (None: its default).
    deeptime_blas_threads: int | None = DEFAULTS["blas_threads"]

    @classmethod
    def quick(cls, **overrides) -> Settings:
        return cls(
            **{
                "comparison_sizes": (300, 600),
                "scale_n": 2000,
                "large_n": 5000,
                "scale_snapshots": 21,
                **overrides,
            }
        )


# ---------------------------------------------------------------------------- inputs


def particle_trajectory(n: int, times: np.ndarray, seed: int) -> np.ndarray:
    """Positions (len(times), n, 2) of n uniform double-gyre particles (seeded) at times."""
    flow = DoubleGyre()
    start = uniform_particles(flow, n, np.random.default_rng(seed))
    return advect(flow, start, np.asarray(times, dtype=float))


def comparison_times(settings: Settings) -> np.ndarray:
    """t = 0, the compared snapshots, then the Nystrom timing snapshots after them."""
    last = settings.compare_times[-1]
    timing = last + settings.timing_dt * np.arange(1, settings.timing_updates + 1)
    return np.concatenate([[0.0], settings.compare_times, timing])


def estimator_params(settings: Settings, solver: str, **overrides) -> dict:
    return {
        **DEFAULTS,
        "n_sets": settings.n_sets,
        "sigma": settings.sigma,
        "solver": solver,
        "random_state": settings.seed,
        **overrides,
    }


# ---------------------------------------------------------------------------- memory


def _status_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def memory_start() -> dict:
    """Baseline resident set; resets the high-water mark so later peaks are this phase's."""
    reset = False
    try:
        with open("/proc/self/clear_refs", "w") as clear:
            clear.write("5")
        reset = True
    except OSError:
        pass
    rss = _status_kib("VmRSS")
    if rss is None:  # no /proc: fall back on the lifetime peak, which cannot be reset
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"baseline_kib": rss, "peak_reset": reset}


def memory_end(start: dict) -> dict:
    peak = _status_kib("VmHWM")
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "peak_mb": (peak - start["baseline_kib"]) * 1024 / MIB,
        "peak_abs_mb": peak * 1024 / MIB,
        "baseline_mb": start["baseline_kib"] * 1024 / MIB,
        "peak_reset": start["peak_reset"],
    }


def run_isolated(function, /, *args):
    """``function(*args)`` in a fresh spawned process (its own memory peak), and its result."""
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        return pool.submit(function, *args).result()


def _blas_threads() -> int | None:
    counts = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    return max(counts) if counts else None


# ---------------------------------------------------------------------------- children


def measure_estimator(trajectory: np.ndarray, params: dict, n_compared: int) -> dict:
    """Child: feed ``trajectory[0]`` then every later snapshot to one estimator, timing each
    call; eigenvalues, eigenfunction values and labels as they were after ``n_compared``
    updates. The compiled passes are loaded first, as a service does at its start
    (a once-per-process cost, not an update's)."""
    warm_up()
    memory = memory_start()
    estimator = OnlineCoherentSets(**params)
    start = time.perf_counter()
    estimator.partial_fit(trajectory[0])
    reference_s = time.perf_counter() - start
    update_s = []
    compared = {}
    for i, snapshot in enumerate(trajectory[1:], start=1):
        start = time.perf_counter()
        estimator.partial_fit(snapshot)
        update_s.append(time.perf_counter() - start)
        if i == n_compared:
            compared = {
                "eigenvalues": estimator.eigenvalues_.copy(),
                "values": estimator.eigenfunctions_.copy(),
                "labels": estimator.labels_.copy(),
            }
    return {
        "reference_s": reference_s,
        "update_s": update_s,
        **compared,
        "blas_threads": params["blas_threads"],
        "memory": memory_end(memory),
    }


def _unit_rms(values: np.ndarray) -> np.ndarray:
    rms = np.sqrt((values**2).mean(axis=0))
    rms[rms == 0] = 1.0
    return values / rms


def cluster_values(values: np.ndarray, n_sets: int, seed: int) -> np.ndarray:
    """Labels from eigenfunction values, scaled and clustered as the estimator does."""
    return cluster_eigenfunctions(_unit_rms(values), n_sets, np.random.default_rng(seed)).labels


def measure_deeptime(
    x: np.ndarray,
    y: np.ndarray,
    sigma: float,
    epsilon: float,
    n_eigs: int,
    blas_threads: int | None,
) -> dict:
    """Child: one deeptime KernelCCA fit on (x, y) with ``blas_threads`` BLAS threads (None:
    the library's default); its top eigenpairs, and its transform of x."""
    from deeptime.decomposition import KernelCCA
    from deeptime.kernels import GaussianKernel

    memory = memory_start()
    with threadpool_limits(blas_threads, user_api="blas"):
        threads = _blas_threads()
        start = time.perf_counter()
        estimator = KernelCCA(GaussianKernel(sigma), n_eigs=n_eigs, epsilon=epsilon)
        model = estimator.fit((x, y)).fetch_model()
        fit_s = time.perf_counter() - start
    memory = memory_end(memory)
    eigenvalues = np.asarray(model.eigenvalues[:n_eigs])
    return {
        "reference_s": 0.0,
        "update_s": [fit_s],
        "eigenvalues": eigenvalues.real,
        "eigenvalues_max_imag": float(np.abs(eigenvalues.imag).max()),
        "values": np.asarray(model.eigenvectors[:, :n_eigs]).real,
        "transform_values": np.asarray(model.transform(x)).real,
        "blas_threads": threads,
        "memory": memory,
    }


class FloorBlock:
    """The bare numpy work an update cannot avoid, timed: the (n, m) float64 Gaussian block
    of a snapshot against m of its particles, and its (m, m) product K^T K.

    Its arrays are made once and reused, as the solver's are (estimator.solvers.Workspace):
    made afresh, its 16 MB blocks (at 20,000) paid page faults inside the floor, and once
    freed they left the next update's blocks to fault their pages again."""

    def __init__(self, n: int, n_features: int):
        self._block = np.empty((n, n_features))
        self.product = np.empty((n_features, n_features))
        """K^T K of the last snapshot timed."""

    def seconds(self, snapshot: np.ndarray, sigma: float) -> float:
        start = time.perf_counter()
        landmarks = snapshot[: self.product.shape[0]]
        block = np.matmul(snapshot, -2.0 * landmarks.T, out=self._block)
        block += (snapshot * snapshot).sum(axis=1)[:, None]
        block += (landmarks * landmarks).sum(axis=1)[None]
        block *= -0.5 / sigma**2
        np.exp(block, out=block)
        np.matmul(block.T, block, out=self.product)
        return time.perf_counter() - start


def measure_scale(trajectory: np.ndarray, params: dict, today: bool = False) -> dict:
    """Child: one solver over a whole run, timing every update and, right after it on the
    same snapshot (so under the same load), the floor; labels and rho^2 after each update.
    ``today``: the reference arithmetic (``TODAY``)."""
    if today:
        params = {**params, "precision": TODAY["precision"]}
    warm_up()  # as a service does at its start (measure_estimator)
    memory = memory_start()
    estimator = OnlineCoherentSets(**params)
    begin = time.perf_counter()
    estimator.partial_fit(trajectory[0])
    reference_s = time.perf_counter() - begin
    floor = FloorBlock(trajectory.shape[1], params["n_features"])
    update_s, floor_s, labels, eigenvalues = [], [], [], []
    label_type = np.int8 if params["n_sets"] <= 127 else np.int16
    desc = f"{'today' if today else 'scale'} n={trajectory.shape[1]:,}"
    for snapshot in tqdm(trajectory[1:], desc=desc, disable=None):
        start = time.perf_counter()
        estimator.partial_fit(snapshot)
        update_s.append(time.perf_counter() - start)
        with threadpool_limits(params["blas_threads"], user_api="blas"):
            floor_s.append(floor.seconds(snapshot, params["sigma"]))
        labels.append(estimator.labels_.astype(label_type))
        eigenvalues.append(estimator.eigenvalues_.copy())
    total_s = time.perf_counter() - begin
    return {
        "reference_s": reference_s,
        "update_s": update_s,
        "floor_s": floor_s,
        "total_s": total_s,
        "labels": np.stack(labels),
        "eigenvalues": np.stack(eigenvalues),
        "memory": memory_end(memory),
    }


# ---------------------------------------------------------------------------- comparison


def eigenvalue_error(eigenvalues: np.ndarray, reference: np.ndarray) -> float:
    """max |rho^2 - rho^2_ref| over the top eigenvalues (both sorted descending)."""
    k = min(len(eigenvalues), len(reference))
    return float(np.abs(np.asarray(eigenvalues[:k]) - np.asarray(reference[:k])).max())


def eigenvector_cosine(values: np.ndarray, reference: np.ndarray) -> float:
    """Smallest |cos| between matching eigenfunctions (value vectors at the particles):
    1 when each is the reference one up to scale and sign."""
    k = min(values.shape[1], reference.shape[1])
    a, b = values[:, :k], reference[:, :k]
    cos = np.abs((a * b).sum(axis=0)) / (np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0))
    return float(cos.min())


def agreement(measured: dict, reference: dict, n_sets: int, seed: int, *, recluster: bool) -> dict:
    """ARI, eigenvalue error and eigenvector cosine of a measurement against a reference.

    ``recluster``: cluster both value sets with the same k-means call (same seed), so the
    ARI reflects the eigenfunctions alone; otherwise compare the estimators' own labels
    (both solvers of the estimator cluster with the same random numbers)."""
    if recluster:
        labels = cluster_values(measured["values"], n_sets, seed)
        reference_labels = cluster_values(reference["values"], n_sets, seed)
    else:
        labels, reference_labels = measured["labels"], reference["labels"]
    out = {
        "ari_vs_exact": float(adjusted_rand_score(reference_labels, labels)),
        "eig_err_vs_exact": eigenvalue_error(measured["eigenvalues"], reference["eigenvalues"]),
        "eigvec_cos_min": eigenvector_cosine(measured["values"], reference["values"]),
    }
    if "transform_values" in measured:
        transformed = cluster_values(measured["transform_values"], n_sets, seed)
        out["ari_transform_vs_exact"] = float(adjusted_rand_score(reference_labels, transformed))
    return out


def _row(
    n: int,
    solver: str,
    operator: str,
    measured: dict,
    compared: dict | None = None,
    reference: str | None = None,
) -> dict:
    updates = np.asarray(measured["update_s"]) * 1e3
    row = {
        "n": n,
        "solver": solver,
        "operator": operator,
        "timed_updates": len(updates),
        "update_ms_median": float(np.median(updates)),
        "update_ms_max": float(updates.max()),
        "reference_ms": measured["reference_s"] * 1e3,
        "peak_mb": measured["memory"]["peak_mb"],
        "peak_abs_mb": measured["memory"]["peak_abs_mb"],
        "baseline_mb": measured["memory"]["baseline_mb"],
        "blas_threads": measured["blas_threads"],
        "eigenvalues": [float(v) for v in measured["eigenvalues"]],
        "reference": reference,
        "ari_vs_exact": None,
        "eig_err_vs_exact": None,
        "eigvec_cos_min": None,
    }
    row.update(compared or {})
    if "eigenvalues_max_imag" in measured:
        row["eigenvalues_max_imag"] = measured["eigenvalues_max_imag"]
    return row


def compare_at(n: int, settings: Settings, with_deeptime: bool) -> list[dict]:
    """The comparison rows at one n (each solver measured in its own process)."""
    times = comparison_times(settings)
    trajectory = particle_trajectory(n, times, settings.seed)
    k = len(settings.compare_times)
    log.info("n=%d: nystrom (%d compared + %d timed updates)", n, k, settings.timing_updates)
    nystrom = run_isolated(measure_estimator, trajectory, estimator_params(settings, "nystrom"), k)
    # Only the compared snapshots for the dense solver: an update is ~60 s at n = 4,000.
    log.info("n=%d: exact (%d updates)", n, k)
    exact = run_isolated(
        measure_estimator, trajectory[: k + 1], estimator_params(settings, "exact"), k
    )
    nystrom_vs_exact = agreement(nystrom, exact, settings.n_sets, settings.seed, recluster=False)
    rows = [
        _row(
            n,
            "nystrom",
            "online",
            {**nystrom, "update_s": nystrom["update_s"][k:]},
            nystrom_vs_exact,
            "exact",
        ),
        _row(n, "exact", "online", exact),
    ]
    if with_deeptime:
        pair = particle_trajectory(n, [0.0, settings.offline_lag], settings.seed)
        epsilon = n * DEFAULTS["eps"]
        offline_params = estimator_params(
            settings, "exact", operator="offline", centre=True, scale_eps=False, eps=epsilon
        )
        log.info("n=%d: exact offline, centred, eps=%g unscaled (1 update)", n, epsilon)
        offline = run_isolated(measure_estimator, pair, offline_params, 1)
        log.info("n=%d: deeptime KernelCCA, epsilon=%g (1 fit)", n, epsilon)
        deeptime = run_isolated(
            measure_deeptime,
            pair[0],
            pair[1],
            settings.sigma,
            epsilon,
            settings.n_sets,
            settings.deeptime_blas_threads,
        )
        deeptime_vs_offline = agreement(
            deeptime, offline, settings.n_sets, settings.seed, recluster=True
        )
        rows.append(_row(n, "exact-offline", "offline", offline))
        rows.append(
            _row(n, "deeptime-kcca", "offline", deeptime, deeptime_vs_offline, "exact-offline")
        )
    for row in rows:
        log.info(
            "n=%d %-13s %10.1f ms/update  peak %7.1f MiB  ARI %s  eig err %s",
            n,
            row["solver"],
            row["update_ms_median"],
            row["peak_mb"],
            _fmt(row["ari_vs_exact"], ".4f"),
            _fmt(row["eig_err_vs_exact"], ".1e"),
        )
    return rows


def snapshot_aris(labels: np.ndarray, reference: np.ndarray) -> list[float]:
    """ARI of two runs' labels, snapshot by snapshot."""
    return [float(adjusted_rand_score(a, b)) for a, b in zip(labels, reference, strict=True)]


def scale_run(settings: Settings, n: int) -> dict:
    """The default solver over a whole run of n particles, beside the floor and beside
    today's solver (``TODAY``) on the same snapshots."""
    times = settings.scale_dt * np.arange(settings.scale_snapshots)
    log.info("scale: advecting %d particles to t = %g", n, times[-1])
    trajectory = particle_trajectory(n, times, settings.seed)
    params = estimator_params(settings, "nystrom")
    log.info("scale: %d updates of the default solver, then of today's", len(times) - 1)
    measured = run_isolated(measure_scale, trajectory, params)
    today = run_isolated(measure_scale, trajectory, params, True)
    # The labels' own sensitivity: today's solver again, on the positions rounded to single
    # precision (as the fast path's float32 blocks see them). Where this agreement is low,
    # sets are forming and a rounding moves boundary particles, whatever the arithmetic.
    rounded = run_isolated(measure_scale, trajectory.astype(np.float32).astype(float), params, True)
    updates = np.asarray(measured["update_s"]) * 1e3
    floor = np.asarray(measured["floor_s"]) * 1e3
    aris = snapshot_aris(measured["labels"], today["labels"])
    rounded_aris = snapshot_aris(rounded["labels"], today["labels"])
    return {
        "n": n,
        "solver": DEFAULTS["solver"],
        "precision": DEFAULTS["precision"],
        "snapshots": settings.scale_snapshots,
        "updates": len(updates),
        "t_end": float(times[-1]),
        "update_ms_median": float(np.median(updates)),
        "update_ms_p95": float(np.percentile(updates, 95)),
        "update_ms_max": float(updates.max()),
        "floor_ms_median": float(np.median(floor)),
        "floor_ratio": float(np.median(updates) / np.median(floor)),
        "today_update_ms_median": float(np.median(today["update_s"]) * 1e3),
        "ari_vs_today_min": min(aris),
        "ari_vs_today_mean": float(np.mean(aris)),
        "ari_vs_today_final": aris[-1],
        "ari_today_rounded_min": min(rounded_aris),
        "ari_today_rounded_final": rounded_aris[-1],
        "ari_today_rounded_at_worst": rounded_aris[int(np.argmin(aris))],
        "eig_err_vs_today": float(np.abs(measured["eigenvalues"] - today["eigenvalues"]).max()),
        "reference_ms": measured["reference_s"] * 1e3,
        "total_s": measured["total_s"],
        "peak_mb": measured["memory"]["peak_mb"],
        "peak_abs_mb": measured["memory"]["peak_abs_mb"],
        "baseline_mb": measured["memory"]["baseline_mb"],
        "peak_reset": measured["memory"]["peak_reset"],
    }


def evaluate_targets(comparison: list[dict], scale: dict, large: dict | None) -> dict:
    nystrom = [row for row in comparison if row["solver"] == "nystrom"]
    measured = {
        "scale_update_ms_median": scale["update_ms_median"],
        "scale_update_ms_p95": scale["update_ms_p95"],
        "scale_floor_ratio": scale["floor_ratio"],
        "scale_peak_mb": scale["peak_abs_mb"],
        "scale_ari_vs_today_min": scale["ari_vs_today_min"],
        "scale_ari_vs_today_final": scale["ari_vs_today_final"],
    }
    if nystrom:  # none with --scale-only
        measured["nystrom_ari_vs_exact"] = min(row["ari_vs_exact"] for row in nystrom)
        measured["nystrom_eig_err_vs_exact"] = max(row["eig_err_vs_exact"] for row in nystrom)
    if large is not None:
        measured["large_update_ms_median"] = large["update_ms_median"]
        measured["large_peak_mb"] = large["peak_abs_mb"]
        measured["large_eig_err_vs_today"] = large["eig_err_vs_today"]
    out = {}
    for name, (bound, op) in TARGETS.items():
        if name not in measured:
            continue
        value = measured[name]
        met = value <= bound if op == "<=" else value >= bound
        out[name] = {"target": bound, "op": op, "measured": value, "met": bool(met)}
        out[name]["n"] = (large if name.startswith("large") else scale)["n"]
    out["scale_peak_mb"]["note"] = "absolute peak RSS of the process, MiB (1.5 GiB)"
    out["scale_floor_ratio"]["note"] = (
        "median update / median floor (the bare float64 n x m Gaussian block and its "
        "m x m product K^T K, timed right after each update on the same snapshot)"
    )
    out["scale_ari_vs_today_min"]["note"] = (
        "worst snapshot; compare the sets' own change between consecutive snapshots"
    )
    if nystrom:
        out["nystrom_ari_vs_exact"]["note"] = "worst (min) over the comparison sizes"
        out["nystrom_eig_err_vs_exact"]["note"] = "worst (max) over the comparison sizes, top 3"
    return out


# ---------------------------------------------------------------------------- report


def _deeptime_version() -> str | None:
    if importlib.util.find_spec("deeptime") is None:
        return None
    return importlib.metadata.version("deeptime")


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict:
    blas = [
        {
            key: pool.get(key)
            for key in (
                "user_api",
                "internal_api",
                "version",
                "num_threads",
                "threading_layer",
                "architecture",
            )
        }
        for pool in threadpool_info()
    ]
    return {
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "processor": platform.machine(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "scikit-learn": _version("scikit-learn"),
        "threadpools": blas,
        "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def run_benchmark(settings: Settings) -> dict:
    """The whole benchmark as a JSON-ready dict (see the module docstring)."""
    deeptime = _deeptime_version()
    if deeptime is None:
        log.warning("deeptime is not installed: its comparison is skipped (pip install .[bench])")
    machine = machine_info()
    began = time.perf_counter()
    comparison = []
    for n in tqdm(settings.comparison_sizes, desc="comparison", disable=None):
        comparison += compare_at(n, settings, deeptime is not None)
    scale = scale_run(settings, settings.scale_n)
    large = None if settings.large_n is None else scale_run(settings, settings.large_n)
    machine["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {
        "machine": machine,
        "deeptime": deeptime if deeptime is not None else "not installed",
        "comparison": comparison,
        "scale": scale,
        "large": large,
        "targets": evaluate_targets(comparison, scale, large),
        "settings": {
            **asdict(settings),
            "flow": "double gyre (robots.flows.DoubleGyre defaults)",
            "estimator": {
                key: DEFAULTS[key]
                for key in (
                    "eps",
                    "scale_eps",
                    "centre",
                    "n_features",
                    "n_init",
                    "blas_threads",
                    "solver",
                    "precision",
                )
            },
            "comparison_snapshot_times": comparison_times(settings).tolist(),
            "timing": (
                "nystrom: median over the timing_updates snapshots after the reference and "
                "the compared snapshots; exact: median over the compared updates only; "
                "exact-offline: its one update; deeptime-kcca: one fit on (X, Y)"
            ),
            "deeptime_epsilon": "n * eps (unscaled in deeptime); exact-offline uses the same "
            "value with scale_eps=False, centre=True",
            "deeptime_clustering": "k-means (estimator.clustering, same seed) on its "
            "eigenvectors (eigenfunction values at X) and on exact-offline's eigenfunction "
            "values, both unit-RMS scaled; ARI between the two",
            "nystrom_vs_exact": "the estimators' own labels and eigenvalues after the same "
            "compared snapshots (same seed, same k-means random numbers)",
            "memory": "MiB; peak_mb = VmHWM - baseline (child RSS after imports and inputs); "
            "peak_abs_mb = VmHWM; each (solver, n) in a fresh spawned process",
        },
        "elapsed_s": time.perf_counter() - began,
    }


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def markdown(results: dict) -> str:
    """The comparison, scale and target tables, as the README quotes them."""
    lines = [
        "| n | solver | operator | update (ms, median) | timed updates | peak MiB (over baseline)"
        " | peak MiB (abs) | ARI vs exact | max abs err rho^2 | min abs cos eigvec | vs |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for row in results["comparison"]:
        lines.append(
            f"| {row['n']:,} | {row['solver']} | {row['operator']} "
            f"| {row['update_ms_median']:,.1f} | {row['timed_updates']} "
            f"| {row['peak_mb']:,.0f} | {row['peak_abs_mb']:,.0f} "
            f"| {_fmt(row['ari_vs_exact'], '.4f')} | {_fmt(row['eig_err_vs_exact'], '.1e')} "
            f"| {_fmt(row['eigvec_cos_min'], '.6f')} | {row['reference'] or '-'} |"
        )
    transform = [
        f"{row['ari_transform_vs_exact']:.3f} (n = {row['n']:,})"
        for row in results["comparison"]
        if "ari_transform_vs_exact" in row
    ]
    if transform:
        lines.append(
            "\ndeeptime-kcca clustered on transform(X) instead of its eigenvectors: ARI "
            + ", ".join(transform)
        )
    if results["deeptime"] == "not installed":
        lines.append("\ndeeptime: not installed (its comparison was skipped)")
    lines += [
        "",
        "| n | snapshots | update median (ms) | p95 (ms) | max (ms) | floor median (ms) "
        "| update / floor | today's median (ms) | ARI vs today min / mean / final "
        "| today vs today on float32-rounded positions: ARI min / at the worst above "
        "| max abs err rho^2 vs today | peak MiB (abs) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---:|---:|",
    ]
    for s in (results["scale"], results.get("large")):
        if s is None:
            continue
        lines.append(
            f"| {s['n']:,} | {s['snapshots']} | {s['update_ms_median']:.1f} "
            f"| {s['update_ms_p95']:.1f} | {s['update_ms_max']:.1f} | {s['floor_ms_median']:.1f} "
            f"| {s['floor_ratio']:.2f} | {s['today_update_ms_median']:.1f} "
            f"| {s['ari_vs_today_min']:.4f} / {s['ari_vs_today_mean']:.4f} / "
            f"{s['ari_vs_today_final']:.4f} "
            f"| {s['ari_today_rounded_min']:.4f} / {s['ari_today_rounded_at_worst']:.4f} "
            f"| {s['eig_err_vs_today']:.1e} "
            f"| {s['peak_abs_mb']:,.0f} |"
        )
    lines += [
        "",
        "| target | bound | measured | met |",
        "|---|---:|---:|---|",
    ]
    for name, t in results["targets"].items():
        lines.append(
            f"| {name} | {t['op']} {t['target']:g} | {t['measured']:.4g} "
            f"| {'yes' if t['met'] else 'NO'} |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small sizes (n = 300, 600; scale n = 2,000 over 21 snapshots): well under 1 min",
    )
    parser.add_argument("--seed", type=int, default=0, help="particles, landmarks, k-means")
    parser.add_argument(
        "--scale-only",
        action="store_true",
        help="only the paper's scale (n = 20,000, 200 updates, against today's solver): "
        "1-2 min, for other seeds",
    )
    parser.add_argument(
        "--deeptime-blas-threads",
        type=int,
        default=None,
        metavar="N",
        help="BLAS threads of the deeptime fit (default: as the estimator, "
        f"{DEFAULTS['blas_threads']}; 0: the library's default)",
    )


def run(args: argparse.Namespace) -> int:
    overrides = {"seed": args.seed}
    if args.deeptime_blas_threads is not None:
        overrides["deeptime_blas_threads"] = args.deeptime_blas_threads or None
    if args.scale_only:
        overrides.update(comparison_sizes=(), large_n=None)
    settings = Settings.quick(**overrides) if args.quick else Settings(**overrides)
    results = run_benchmark(settings)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    log.info("wrote %s (%.0f s)", args.out, results["elapsed_s"])
    for name, t in results["targets"].items():
        log.info(
            "target %s %s %g: measured %.4g, %s",
            name,
            t["op"],
            t["target"],
            t["measured"],
            "met" if t["met"] else "NOT met",
        )
    print(markdown(results))
    return 0
