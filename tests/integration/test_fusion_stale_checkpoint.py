"""A checkpoint from a finished run, and the world restarted: the fusion must not run on
fusing nothing. Started with that checkpoint it exits 1 with one line saying why (the
file left as it was); with ``--fresh`` it sets the file aside and fuses the new run.

Real processes: a router and `swarm fusion`; the test plays two observers itself
(tests/integration/test_fusion.py's helpers) and restarts "the world" by sending t = 0
again. Waits are on output lines and received sets, with timeouts.
"""

from __future__ import annotations

import numpy as np
import pytest
from support.resilience import TIMEOUT
from test_fusion import (
    STARTUP_TIMEOUT,
    SetsListener,
    Source,
    observe_both,
    start_fusion,
    stop_fusion,
    wait_matched,
)

from estimator import checkpoint as ck
from robots.flows import DoubleGyre, advect, uniform_particles

pytestmark = pytest.mark.integration

TIMES = np.arange(21) * 0.5  # one run of the world: t = 0 .. 10


@pytest.fixture(scope="module")
def trajectory():
    flow = DoubleGyre()
    return advect(flow, uniform_particles(flow, 150, np.random.default_rng(7)), TIMES)


def run_world(left, right, listener, trajectory, count=None):
    """The world from t = 0, in lockstep with the fusion's sets (as test_fusion does)."""
    count = len(TIMES) if count is None else count
    for k, (t, positions) in enumerate(zip(TIMES[:count], trajectory[:count], strict=True)):
        observe_both(left, right, float(t), positions)
        if k:
            listener.wait_for(lambda s, t=t: s.t == t)


def test_a_checkpoint_of_a_finished_run_is_refused_or_set_aside_with_fresh(
    router, open_client, start_process, tmp_path, trajectory
):
    path = tmp_path / "fusion.ckpt"
    session = open_client(router.endpoint)
    listener = SetsListener(session)

    # A whole run, checkpointed at its end (t = 10).
    fusion, stats = start_fusion(start_process, router, tmp_path, "--checkpoint", str(path))
    left = Source(open_client, router, "observer", "left")
    right = Source(open_client, router, "observer", "right")
    fusion.wait_for_lines([r"observer left joined", r"observer right joined"])
    run_world(left, right, listener, trajectory)
    stop_fusion(fusion, stats)
    assert ck.load(path).t == TIMES[-1]
    saved = path.read_bytes()

    # The world starts again from t = 0: the old checkpoint does not belong to it.
    argv = ["--checkpoint", str(path), "--history-wait", "0.5"]
    fusion, _ = start_fusion(start_process, router, tmp_path, *argv)
    wait_matched(left.publisher), wait_matched(right.publisher)
    for t, positions in zip(TIMES[:12], trajectory[:12], strict=True):
        observe_both(left, right, float(t), positions)
    line = fusion.wait_for_line(r"checkpoint .* not resuming from it", TIMEOUT)
    assert "t=10" in line.string and "earlier run" in line.string, line.string
    assert "--fresh" in line.string
    assert fusion.wait(TIMEOUT) == 1, fusion.output
    assert path.read_bytes() == saved  # left alone for the operator

    # With --fresh: set aside, and the new run is fused from its start.
    fusion, stats = start_fusion(start_process, router, tmp_path, *argv, "--fresh")
    wait_matched(left.publisher), wait_matched(right.publisher)
    for t, positions in zip(TIMES[:12], trajectory[:12], strict=True):
        observe_both(left, right, float(t), positions)
    fusion.wait_for_line(r"set aside as .*fusion\.ckpt\.stale-\d+, starting afresh", TIMEOUT)
    joined = [r"observer left joined", r"observer right joined"]
    fusion.wait_for_lines(["fusion ready", *joined], STARTUP_TIMEOUT)
    wait_matched(left.publisher), wait_matched(right.publisher)
    listener.received.clear()
    run_world(left, right, listener, trajectory, count=6)
    counters = stop_fusion(fusion, stats)
    assert counters["updates_published"] == 5 and counters["resumed"] is None
    (aside,) = tmp_path.glob("fusion.ckpt.stale-*")
    assert aside.read_bytes() == saved
    assert ck.load(path).t == TIMES[5]
