"""Coherent sets of the double gyre with the estimator API (README, "The estimator").

    .venv/bin/python examples/coherent_sets.py                 # 1,000 particles, t = 0..10
    .venv/bin/python examples/coherent_sets.py --particles 300 --steps 20

Particles are advected by the flow (robots.flows); OnlineCoherentSets takes one snapshot
at a time (the first is the reference), and then labels every particle and any point.
"""

from __future__ import annotations

import argparse

import numpy as np

from estimator import OnlineCoherentSets
from robots.flows import DoubleGyre, advect, uniform_particles

# The centres of the two gyres (the separatrix sways about x = 1) and a point near the wall.
PROBES = np.array([[0.5, 0.5], [1.5, 0.5], [1.0, 0.05]])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=1000, help="(default: 1000)")
    parser.add_argument("--steps", type=int, default=50, help="snapshots after t = 0")
    parser.add_argument("--horizon", type=float, default=10.0, help="last time (default: 10)")
    args = parser.parse_args(argv)

    flow = DoubleGyre()
    x0 = uniform_particles(flow, args.particles, np.random.default_rng(0))
    times = np.linspace(0.0, args.horizon, args.steps + 1)
    trajectory = advect(flow, x0, times)  # (snapshots, particles, 2)

    est = OnlineCoherentSets(n_sets=3, kernel="gaussian", sigma=0.75, eps=1e-5, random_state=0)
    for snapshot in trajectory:  # as a live feed would give them; est.fit(trajectory) is the same
        est.partial_fit(snapshot)

    sizes = np.bincount(est.labels_, minlength=est.n_sets)
    print(f"{args.particles} particles, {len(times)} snapshots, t = 0..{args.horizon:g}")
    print("eigenvalues rho^2: " + ", ".join(f"{v:.3f}" for v in est.eigenvalues_))
    print("particles per set: " + ", ".join(str(int(n)) for n in sizes))
    labels = est.predict(PROBES)
    print("set of the left gyre, the right gyre, the wall: " + ", ".join(map(str, labels)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
