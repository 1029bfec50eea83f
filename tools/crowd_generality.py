"""`swarm crowd` on copies of a recording it has never seen: each format, and perturbed.

For a recording (default: the hotel sequence that ships in data/), the script writes
copies to ``--work`` as a user would hand them over (each main file with its groups and
destinations beside it): the recording converted to every format, then with 2% of its
frames dropped, its ids renumbered, one irregular gap (0.3 of a step: 3 frames of hotel),
and time reversed
(swarm.wire.tracks.perturb). It runs `swarm crowd --no-online` on the original and on each
copy, and reports per copy: the clock it read, the window, the kinds of the sets and how
far the sets are from the original's (adjusted Rand index over the pedestrians both
track). Reversed time is not expected to give the same sets, since the estimator's sets
are those of the window's first bin, now the other end (docs/crowd.md); for it the table
says how often each pedestrian's entry became an exit and the reverse.

    python tools/crowd_generality.py [--data DIR] [--work DIR] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np
from sklearn.metrics import adjusted_rand_score

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimator.crowd import CrowdSettings  # noqa: E402
from estimator.crowd.protocol import choose  # noqa: E402
from estimator.crowd.report import window_motion  # noqa: E402
from estimator.crowd.validation import mirrored_motion  # noqa: E402
from swarm.cli import main as swarm  # noqa: E402
from swarm.wire.tracks import load_tracks, perturb, write  # noqa: E402

log = logging.getLogger("crowd_generality")
WRITERS = {"biwi": (write.write_obsmat, "obsmat.txt"), "plain": (write.write_plain, "tracks.txt"),
           "csv": (write.write_csv, "tracks.csv")}  # fmt: skip


def copies(tracks, rng: np.random.Generator):
    """``(name, format, tracks, id map back to the original's or None)`` of every copy."""
    mapping = perturb.renumbering(tracks, np.random.default_rng(0))
    renumbered = perturb.renumber(tracks, np.random.default_rng(0))  # the same map
    shift_at = tracks.duration / 2
    return [
        ("as biwi", "biwi", tracks, None),
        ("as plain", "plain", tracks, None),
        ("as csv", "csv", tracks, None),
        ("2% frames dropped", "plain", perturb.drop_instants(tracks, 0.02, rng), None),
        ("ids renumbered", "csv", renumbered, {new: old for old, new in mapping.items()}),
        ("irregular gap", "plain", perturb.irregular_gap(tracks, shift_at, 3 * tracks.dt / 10),
         None),
        ("time reversed", "csv", perturb.reverse_time(tracks), None),
    ]  # fmt: skip


def run_crowd(folder: Path, out: Path) -> dict:
    code = swarm(["crowd", "--data", str(folder), "--out", str(out), "--no-online",
                  "--chance-draws", "200"])  # fmt: skip
    if code != 0:
        raise SystemExit(f"swarm crowd failed on {folder} (exit {code}); see the log above")
    return json.loads(out.read_text())


def labels_of(result: dict, back: dict | None) -> dict[int, int]:
    back = back or {}
    return {back.get(m, m): s["label"] for s in result["sets"] for m in s["members"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "eth_biwi" / "hotel")
    parser.add_argument("--work", type=Path, help="where the copies go (default: a temp dir)")
    parser.add_argument("--out", type=Path, help="the table as JSON")
    parser.add_argument("--seed", type=int, default=0, help="frames dropped (0)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    log.setLevel(logging.INFO)
    original = load_tracks(args.data)
    with tempfile.TemporaryDirectory() as scratch:
        work = args.work or Path(scratch)
        work.mkdir(parents=True, exist_ok=True)
        base = run_crowd(args.data, work / "original.json")
        rows = [{"copy": "original", "format": base["format"], "ari": 1.0, **_row(base)}]
        cases = copies(original, np.random.default_rng(args.seed))
        for k, (name, fmt, tracks, back) in enumerate(cases, start=1):
            log.info("%d/%d: %s", k, len(cases), name)
            folder = work / name.replace(" ", "_").replace("%", "pc")
            folder.mkdir(exist_ok=True)
            writer, filename = WRITERS[fmt]
            writer(tracks, folder / filename)
            write.write_annotations(tracks, folder)
            result = run_crowd(folder, folder / "crowd.json")
            a, b = labels_of(base, None), labels_of(result, back)
            common = sorted(set(a) & set(b))
            row = {"copy": name, "format": fmt, **_row(result),
                   "ari": adjusted_rand_score([a[m] for m in common], [b[m] for m in common]),
                   "common": len(common)}  # fmt: skip
            if name == "time reversed":
                back_tracks = load_tracks(folder)
                row.update(mirrored_motion(
                    window_motion(original, choose(original, CrowdSettings(), "auto")),
                    window_motion(back_tracks, choose(back_tracks, CrowdSettings(), "auto")),
                ))  # fmt: skip
            rows.append(row)
    _print(rows)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"data": str(args.data), "rows": rows}, indent=1) + "\n")
        log.info("wrote %s", args.out)
    return 0


def _row(result: dict) -> dict:
    w = result["window"]
    return {
        "dt": result["timing"]["dt"],
        "how": result["timing"]["how"],
        "window_s": [round(w["start_s"], 3), round(w["end_s"], 3)],
        "bin_s": round(w["bin_seconds"], 3),
        "pedestrians": result["pedestrians"],
        "kinds": sorted(f"{s['kind']} {s['size']}" for s in result["sets"]),
    }


def _print(rows: list[dict]) -> None:
    print(f"{'copy':<20} {'format':<6} {'dt':>5} {'window (s)':>15} {'bin':>4} {'n':>4}  "
          f"{'ARI':>5}  kinds")  # fmt: skip
    for r in rows:
        window = f"{r['window_s'][0]:g}-{r['window_s'][1]:g}"
        print(f"{r['copy']:<20} {r['format']:<6} {r['dt']:>5g} {window:>15} {r['bin_s']:>4g} "
              f"{r['pedestrians']:>4}  {r['ari']:>5.3f}  {', '.join(r['kinds'])}")  # fmt: skip
        if "entry_became_exit" in r:
            print(f"{'':<20} each pedestrian's entry became an exit: {r['entry_became_exit']:.3f}"
                  f", exit became an entry: {r['exit_became_entry']:.3f}")  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
