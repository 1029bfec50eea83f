"""One adaptive observer, a real router, and the test playing the world, the fusion, the
planner and a second observer: the observer is drawn to a boat's goal (MissionStatus), keeps
off it while the other observer claims it, and goes there once that observer's presence
token is gone (its claims then stop counting at once, well before --claim-timeout).

The test steps the world itself, one truth at a time, each after the observer's batch of the
one before (lockstep): no fixed sleeps, and the observer sees every message the test sent
before a truth when it senses that truth, as far as zenoh keeps one session's order.
"""

from __future__ import annotations

import math
import queue
import re

import numpy as np
import pytest
from support import DEFAULT_TIMEOUT, swarm_command

from swarm.wire import keys, schemas
from swarm.wire.presence import declare_presence

pytestmark = pytest.mark.integration

GOAL = (1.6, 0.75)
FOV = (0.25, 0.75, 0.15, 0.45)  # 0.5 x 0.3, centred (0.5, 0.3): 1.2 from the goal
DT = 0.1
GRID = np.stack(
    np.meshgrid(np.linspace(0.02, 1.98, 40), np.linspace(0.02, 0.98, 20), indexing="ij"), axis=-1
).reshape(-1, 2)
IDS = np.arange(len(GRID))


def centre(fov) -> tuple[float, float]:
    return ((fov[0] + fov[1]) / 2, (fov[2] + fov[3]) / 2)


def test_the_goal_draws_it_a_claim_keeps_it_off_and_a_gone_observer_claims_nothing(
    router, open_client, start_process
):
    zenoh_flags = ("-e", router.endpoint, "--no-shm")
    client = open_client(router.endpoint)
    batches: queue.Queue[schemas.ObservationBatch] = queue.Queue()
    subscriber = client.declare_subscriber(
        keys.observations_key("o1"),
        lambda s: batches.put(schemas.ObservationBatch.from_bytes(s.payload.to_bytes())),
    )
    token = declare_presence(client, "observer", "p2")  # the other observer, played here
    observer = start_process(
        swarm_command(
            "observer", "--id", "o1", "--fov", *map(str, FOV), "--flow", "double_gyre",
            "--adaptive", "--max-speed", "1.0", "--weights", "0", "0", "0", "1",
            "--goal-radius", "0.15", "--claim-timeout", "60", *zenoh_flags,
        ),
        ready="observer o1 ready",
        timeout=3 * DEFAULT_TIMEOUT,
        name="o1",
    )  # fmt: skip
    put = {
        key: client.declare_publisher(key, encoding=schemas.ENCODING)
        for key in (
            keys.WORLD_TRUTH_KEY,
            keys.FUSION_SETS_KEY,
            keys.mission_status_key("1"),
            keys.observer_claim_key("p2"),
        )
    }
    status = schemas.MissionStatus(
        boat="1", planner="coherent", state="running", t=0.0, stamp=0.0, start=(0.1, 0.1),
        goal=GOAL, waypoints=np.zeros((0, 2)), track=np.zeros((0, 2)), time_s=0.0,
        effort=0.0, motor_s=0.0,
    )  # fmt: skip
    claim_box = (GOAL[0] - 0.25, GOAL[0] + 0.25, GOAL[1] - 0.15, GOAL[1] + 0.15)

    def step(k: int, claim: bool) -> schemas.ObservationBatch:
        t = round(k * DT, 6)
        sets = schemas.CoherentSets(
            t=t, step=k, ids=IDS, labels=np.zeros(len(IDS), dtype=np.int64), eigenvalues=[1.0],
            n_sets=1, n_observed=len(IDS), stamp=0.0, positions=GRID,
        )  # fmt: skip
        put[keys.FUSION_SETS_KEY].put(sets.to_bytes())
        put[keys.mission_status_key("1")].put(status.to_bytes())
        if claim:
            message = schemas.ObserverClaim(
                observer="p2", seq=k, t=t, stamp=0.0, target=GOAL, rectangle=claim_box
            )
            put[keys.observer_claim_key("p2")].put(message.to_bytes())
        truth = schemas.WorldTruth(t=t, step=k, ids=IDS, positions=GRID)
        put[keys.WORLD_TRUTH_KEY].put(truth.to_bytes())
        while True:  # the observer's batch of this truth (a lost truth fails the test)
            batch = batches.get(timeout=DEFAULT_TIMEOUT)
            if batch.t == t:
                return batch

    # The other observer claims the goal: o1 flies towards it (straight, at its top speed)
    # but stays off the middle of the claimed rectangle (its penalty, 1 - overlap, against
    # the need, which is all at the goal).
    held_off = [math.dist(centre(step(k, claim=True).field_of_view), GOAL) for k in range(40)]
    assert held_off[0] > 1.0  # it started far away
    assert np.abs(np.diff(held_off)).max() <= 1.0 * DT + 1e-9  # within --max-speed
    assert 0.1 < min(held_off[20:]) and max(held_off[20:]) < 0.3, np.round(held_off, 2)

    # It leaves: no more claims, its token undeclared; its last claim, 60 s valid by the
    # timeout, stops counting at once.
    token.undeclare()
    arrived = [math.dist(centre(step(k, claim=False).field_of_view), GOAL) for k in range(40, 70)]
    assert min(arrived) < 0.06, np.round(arrived, 2)  # the grid's cell is 0.05
    print(  # docs/coverage.md quotes this line (pytest -s)
        f"\nfrom the goal: {min(held_off[20:]):.2f}..{max(held_off[20:]):.2f} while claimed, "
        f"{min(arrived):.2f} at the closest after the claimer left"
    )

    # The mission ends: nothing is needed anywhere any more, so o1 holds where it is.
    status = schemas.MissionStatus(**{**status.__dict__, "state": "reached"})
    for k in (70, 71):  # the news may reach it a truth late
        step(k, claim=False)
    held = centre(step(72, claim=False).field_of_view)
    assert {centre(step(k, claim=False).field_of_view) for k in range(73, 78)} == {held}

    subscriber.undeclare()
    assert observer.stop() == 0, observer.output
    # Claims are taken newest first, so two that came between truths count as one.
    heard = re.search(r"claims heard \{'p2': (\d+)\}", observer.output)
    assert heard and 30 <= int(heard.group(1)) <= 40, observer.output
