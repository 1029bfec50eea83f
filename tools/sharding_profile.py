"""Where a sharded fusion's update goes: bytes and time per call, in one process.

N ShardHosts and a ReducerLoop (estimator.services.shards) talk through the wire
messages' bytes (ShardCall -> ShardAnswer, encoded and decoded as over zenoh, without a
network), on double-gyre snapshots of n particles with a few missing. Per update it
reports each call's count, bytes both ways and time (the shard's work plus encoding),
the reducer's own time (what is left), and the single fuser's update on the same
snapshots for comparison. docs/sharding.md uses its figures.

    .venv/bin/python tools/sharding_profile.py --particles 200000 --shards 4 --out FILE.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import numpy as np
from threadpoolctl import threadpool_limits

from estimator import OnlineCoherentSets
from estimator.assembly import Snapshot
from estimator.fuser import Fuser
from estimator.services.shards import ReducerLoop, RemoteShard, ShardHost
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire.schemas import ShardAnswer, ShardCall


def snapshots(n: int, steps: int, seed: int) -> list[Snapshot]:
    flow = DoubleGyre()
    rng = np.random.default_rng(seed)
    trajectory = advect(flow, uniform_particles(flow, n, rng), np.arange(steps + 1) * 0.5)
    ids = np.arange(n)
    out = []
    for i, positions in enumerate(trajectory):
        positions = positions.copy()
        if i:
            positions[rng.choice(n, n // 50, replace=False)] = np.nan
        seen = int((~np.isnan(positions[:, 0])).sum())
        out.append(Snapshot(i * 0.5, ids, positions, seen, {}, i == 0, i, 1, "profile"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--particles", type=int, default=20000, help="(default: 20000)")
    parser.add_argument("--shards", type=int, default=4, help="(default: 4)")
    parser.add_argument("--n-features", type=int, default=100, help="landmarks (default: 100)")
    parser.add_argument("--steps", type=int, default=4, help="updates (default: 4)")
    parser.add_argument("--precision", default="double", help="(default: double)")
    parser.add_argument("--out", metavar="FILE.json", help="write the figures here")
    args = parser.parse_args(argv)
    params = {
        "n_sets": 3, "sigma": 0.75, "eps": 1e-5, "n_features": args.n_features,
        "precision": args.precision, "random_state": 0,
    }  # fmt: skip
    stream = snapshots(args.particles, args.steps, seed=1)
    with threadpool_limits(1, user_api="blas"):
        single = Fuser(OnlineCoherentSets(**params))
        single_ms = []
        expected = []
        for snapshot in stream:
            started = time.perf_counter()
            sets = single.fuse(snapshot)
            if sets is not None:
                single_ms.append((time.perf_counter() - started) * 1e3)
                expected.append(sets)

        calls: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))

        def caller(host: ShardHost):
            def call(request: ShardCall) -> ShardAnswer:
                started = time.perf_counter()
                data = request.to_bytes()
                answer = host.answer(ShardCall.from_bytes(data)).to_bytes()
                decoded = ShardAnswer.from_bytes(answer)
                entry = calls[request.op]
                entry["count"] += 1
                entry["bytes_down"] += len(data)
                entry["bytes_up"] += len(answer)
                entry["ms"] += (time.perf_counter() - started) * 1e3
                return decoded

            return call

        hosts = [
            ShardHost(OnlineCoherentSets(**params), i, args.shards) for i in range(args.shards)
        ]
        remotes = [RemoteShard(i, caller(h), 3) for i, h in enumerate(hosts)]
        loop = ReducerLoop(OnlineCoherentSets(**params), remotes, parallel=False)
        got, update_ms = [], []
        for snapshot in stream:
            for host in hosts:
                host.offer(snapshot)
            started = time.perf_counter()
            fused = list(iter(loop.poll, None))
            if snapshot.reference:
                calls.clear()  # per update: the reference's calls are once per tracking
            else:
                update_ms.append((time.perf_counter() - started) * 1e3)
            got.extend(fused)
        loop.close()
    updates = len(got)
    worst = max(
        float(np.abs(a.eigenvalues - b.eigenvalues).max())
        for a, b in zip(got, expected, strict=True)
    )
    same = all(np.array_equal(a.labels, b.labels) for a, b in zip(got, expected, strict=True))
    per_op = {
        op: {
            "calls": round(c["count"] / updates, 1),
            "bytes_down": round(c["bytes_down"] / updates),
            "bytes_up": round(c["bytes_up"] / updates),
            "ms": round(c["ms"] / updates, 1),
        }
        for op, c in sorted(calls.items())
    }
    total_ms = float(np.mean(update_ms))
    shard_ms = sum(v["ms"] for v in per_op.values())
    out = {
        "particles": args.particles,
        "shards": args.shards,
        "n_features": args.n_features,
        "precision": args.precision,
        "updates": updates,
        "max_drho2_vs_single": worst,
        "labels_equal_single": same,
        "per_update": per_op,
        "bytes_per_update": sum(v["bytes_down"] + v["bytes_up"] for v in per_op.values()),
        "calls_per_update": round(sum(v["calls"] for v in per_op.values()), 1),
        "update_ms_sequential": round(total_ms, 1),
        "shard_calls_ms": round(shard_ms, 1),
        "reducer_own_ms": round(total_ms - shard_ms, 1),
        "single_update_ms": round(float(np.mean(single_ms)), 1),
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0 if (same and worst < 1e-9) or args.precision != "double" else 1


if __name__ == "__main__":
    sys.exit(main())
