"""`swarm bench schemas`: encode and decode time of every wire message, at realistic sizes.

Each case builds one seeded message with the public constructors (so any version of
swarm/wire/schemas.py runs the same cases), then times ``to_bytes()`` and
``from_bytes()``: a run repeats one call for at least ``--min-run-ms`` (the count is
calibrated once per case), and the figure is the median per call over ``--repeats`` runs.
The large cases are the swarm's scale (20,000 particles, as ``swarm bench swarm``); the
small ones show the fixed cost of a message.

``--schemas FILE`` times another copy of the module (the one before a change, say) and
``--baseline FILE.json`` adds the ratio to an earlier run's figures. The table goes to
stdout, the JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import math
import platform
import statistics
import sys
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from swarm.wire.jsonio import write_json

LARGE = 20_000  # particles: the swarm's scale
SMALL = 100


def _ids(rng: np.random.Generator, n: int, shuffled: bool = False) -> np.ndarray:
    """Particle ids as the world numbers them (sorted, with gaps where some are unseen)."""
    ids = np.sort(rng.choice(2 * n, size=n, replace=False))
    return rng.permutation(ids) if shuffled else ids


def _truth(S: ModuleType, rng: np.random.Generator, n: int) -> Any:
    return S.WorldTruth(t=12.5, step=125, ids=np.arange(n), positions=rng.uniform(0, 2, (n, 2)))


def _batch(S: ModuleType, rng: np.random.Generator, n: int, shuffled: bool = False) -> Any:
    return S.ObservationBatch(
        observer="o1",
        seq=125,
        t=12.5,
        stamp=1_700_000_000.5,
        ids=_ids(rng, n, shuffled),
        positions=rng.uniform(0, 2, (n, 2)),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    )


def _sets(S: ModuleType, rng: np.random.Generator, n: int, positions: bool = True) -> Any:
    xy = rng.uniform(0, 2, (n, 2))
    xy[rng.random(n) < 0.1] = np.nan  # particles no one saw lately
    return S.CoherentSets(
        t=12.5,
        step=125,
        ids=_ids(rng, n),
        labels=rng.integers(0, 8, n),
        eigenvalues=np.linspace(1.0, 0.5, 20),
        n_sets=8,
        n_observed=n * 3 // 4,
        stamp=1_700_000_000.25,
        source_stamps={f"observer/o{i}": 1_700_000_000.1 for i in range(4)}
        | {"glider/g1": 1_700_000_000.0, "glider/g2": 1_700_000_000.0},
        positions=xy if positions else None,
    )


def _glider_fix(S: ModuleType, rng: np.random.Generator) -> Any:
    return S.GliderFix(
        glider="g1", seq=125, t=12.5, stamp=1.0, position=(1.0, 0.5), velocity=(0.1, -0.2)
    )


def _mission(S: ModuleType, rng: np.random.Generator) -> Any:
    return S.MissionStatus(
        boat="1",
        planner="coherent",
        state="running",
        t=120.0,
        stamp=1_700_000_001.0,
        start=(0.5, 0.3),
        goal=(4.0, 0.3),
        waypoints=rng.uniform(0, 4, (20, 2)),
        track=rng.uniform(0, 4, (2000, 2)),
        time_s=119.5,
        effort=0.021,
        motor_s=17.0,
        detail="drifting",
    )


def _crowd(S: ModuleType, rng: np.random.Generator) -> Any:
    n, n_sets = 300, 6
    regions = tuple(
        S.CrowdRegion(label=k, kind="entry", size=n // n_sets, polygon=rng.uniform(0, 5, (40, 2)))
        for k in range(n_sets)
    )
    return S.CrowdRegions(
        source="hotel",
        seq=3,
        t=20.4,
        window_start=0.0,
        step=51,
        stamp=1_700_000_002.0,
        n_sets=n_sets,
        ids=_ids(rng, n),
        labels=rng.integers(0, n_sets, n),
        eigenvalues=np.linspace(1.0, 0.6, n_sets),
        regions=regions,
    )


Builder = Callable[[ModuleType, np.random.Generator], Any]

# name -> (particles or points it holds, builder).
CASES: dict[str, tuple[int, Builder]] = {
    "world_truth": (LARGE, lambda S, rng: _truth(S, rng, LARGE)),
    "observation_batch": (LARGE, lambda S, rng: _batch(S, rng, LARGE)),
    "observation_batch_shuffled": (LARGE, lambda S, rng: _batch(S, rng, LARGE, shuffled=True)),
    "coherent_sets": (LARGE, lambda S, rng: _sets(S, rng, LARGE)),
    # the same sets without positions: what publishing labels alone would cost
    "coherent_sets_labels_only": (LARGE, lambda S, rng: _sets(S, rng, LARGE, positions=False)),
    "sets_reply": (
        LARGE,
        lambda S, rng: S.SetsReply(sets=_sets(S, rng, LARGE), labels=rng.integers(0, 8, 256)),
    ),
    "world_truth_small": (SMALL, lambda S, rng: _truth(S, rng, SMALL)),
    "observation_batch_small": (SMALL, lambda S, rng: _batch(S, rng, SMALL)),
    "coherent_sets_small": (SMALL, lambda S, rng: _sets(S, rng, SMALL)),
    "glider_fix": (1, _glider_fix),
    "sets_query": (256, lambda S, rng: S.SetsQuery(points=rng.uniform(0, 2, (256, 2)))),
    "sets_query_empty": (0, lambda S, rng: S.SetsQuery()),
    "mission_status": (2020, _mission),
    "crowd_regions": (300, _crowd),
}


def load_schemas(path: Path | None) -> ModuleType:
    """swarm.wire.schemas, or the copy of it at ``path``."""
    if path is None:
        from swarm.wire import schemas

        return schemas
    name = f"_bench_schemas_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"swarm bench schemas: cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses looks the module up to read its annotations
    spec.loader.exec_module(module)
    return module


def per_call_us(call: Callable[[], object], repeats: int, min_run_s: float) -> list[float]:
    """Microseconds per call, one figure per run; each run lasts at least ``min_run_s``."""
    timer = timeit.Timer(call)  # garbage collection off while timing, as timeit does
    once = timer.timeit(1)
    number = max(1, math.ceil(min_run_s / max(once, 1e-9)))
    return [timer.timeit(number) / number * 1e6 for _ in range(repeats)]


def measure(S: ModuleType, repeats: int, min_run_s: float, only: list[str]) -> dict[str, Any]:
    # Every message is built and round-tripped before anything is timed, so that no case
    # pays for the allocator growing its heap to the largest payload.
    messages = {name: CASES[name][1](S, np.random.default_rng(0)) for name in only}
    payloads = {name: message.to_bytes() for name, message in messages.items()}
    for name, message in messages.items():
        assert type(message).from_bytes(payloads[name]) == message, f"{name}: no round trip"
    out = {}
    for name, message in messages.items():
        cls, payload = type(message), payloads[name]
        encode = per_call_us(message.to_bytes, repeats, min_run_s)
        decode = per_call_us(lambda cls=cls, payload=payload: cls.from_bytes(payload),
                             repeats, min_run_s)  # fmt: skip
        out[name] = {
            "size": CASES[name][0],
            "bytes": len(payload),
            "encode_us": statistics.median(encode),
            "decode_us": statistics.median(decode),
            "encode_us_runs": encode,
            "decode_us_runs": decode,
        }
    return out


def table(cases: dict[str, Any], baseline: dict[str, Any] | None) -> str:
    head = f"{'message':<28} {'size':>6} {'bytes':>9} {'encode us':>10} {'decode us':>10}"
    if baseline:
        head += f" {'enc/base':>9} {'dec/base':>9}"
    lines = [head]
    for name, c in cases.items():
        line = (
            f"{name:<28} {c['size']:>6} {c['bytes']:>9} "
            f"{c['encode_us']:>10.1f} {c['decode_us']:>10.1f}"
        )
        if baseline and name in baseline:
            base = baseline[name]
            line += f" {c['encode_us'] / base['encode_us']:>9.2f}"
            line += f" {c['decode_us'] / base['decode_us']:>9.2f}"
        lines.append(line)
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write")
    parser.add_argument(
        "--repeats", type=int, default=15, help="timed runs per figure (median; default: 15)"
    )
    parser.add_argument(
        "--min-run-ms", type=float, default=20.0, help="shortest timed run (default: 20 ms)"
    )
    parser.add_argument(
        "--schemas",
        type=Path,
        default=None,
        metavar="FILE.py",
        help="time this copy of swarm/wire/schemas.py instead (an older one, to compare)",
    )
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        metavar="FILE.json",
        help="an earlier run's JSON: print each figure's ratio to it",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        choices=list(CASES),
        default=None,
        metavar="CASE",
        help="time these only",
    )


def run(args: argparse.Namespace) -> int:
    S = load_schemas(args.schemas)
    cases = measure(S, args.repeats, args.min_run_ms / 1e3, args.only or list(CASES))
    baseline = None
    if args.baseline is not None:
        baseline = json.loads(args.baseline.read_text(encoding="utf-8"))["cases"]
    print(table(cases, baseline))
    if args.out is not None:
        write_json(
            args.out,
            {
                "benchmark": "schemas",
                "schemas": str(args.schemas or Path(S.__file__)),
                "repeats": args.repeats,
                "min_run_ms": args.min_run_ms,
                "python": platform.python_version(),
                "numpy": np.__version__,
                "msgpack": importlib.metadata.version("msgpack"),
                "machine": platform.machine(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "cases": cases,
            },
        )
    return 0
