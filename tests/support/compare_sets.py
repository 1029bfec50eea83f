"""Prints how far apart two fusions' coherent sets are, world time by world time: the single
fuser's (with positions) against a sharded fusion's reducer's (without), as both publish
on fleet/fusion/sets through the router at 127.0.0.1:PORT (tests/integration/
test_sharded_netns.py runs it on its hub host)."""

from __future__ import annotations

import sys


def main(port: int) -> int:
    """The comparer on the hub: pairs the single fuser's sets (with positions) with the
    reducer's (without) by world time and prints how far apart they are."""
    import threading

    import numpy as np
    import zenoh
    from sklearn.metrics import adjusted_rand_score

    from swarm.wire import keys, schemas
    from swarm.wire.config import make_config
    from swarm.wire.session import StopSignal

    lock = threading.Lock()
    pending: dict[float, dict[bool, schemas.CoherentSets]] = {}

    def on_sets(sample) -> None:
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with lock:
            pair = pending.setdefault(sets.t, {})
            pair[sets.positions is None] = sets
            if len(pair) < 2:
                return
            del pending[sets.t]
        one, sharded = pair[False], pair[True]
        diff = float(np.abs(one.eigenvalues - sharded.eigenvalues).max())
        ari = adjusted_rand_score(one.labels, sharded.labels)
        same = bool(np.array_equal(one.ids, sharded.ids) and one.step == sharded.step)
        print(f"compare t={sets.t:g} drho2={diff:.3e} ari={ari} same_step={same} "
              f"n={one.ids.size} bytes={len(sample.payload.to_bytes())}", flush=True)  # fmt: skip

    config = make_config("client", connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False)
    with StopSignal() as stop, zenoh.open(config) as session:
        subscriber = session.declare_subscriber(keys.FUSION_SETS_KEY, on_sets)
        print("comparing", flush=True)
        stop.wait()
        subscriber.undeclare()
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} PORT")
    sys.exit(main(int(sys.argv[1])))
