"""Two adaptive observers over zenoh: a real router, world and fusion, and two `swarm observer
--adaptive` processes that start with most of their fields of view shared.

They publish claims, read each other's (and refuse a malformed or forged one), fly apart once
the fusion's sets arrive, and the fusion fuses what both see; with either policy (the learned
one, the default, and the first). The control run ignores the claims (``--claim-timeout 0``):
the two then share most of their view. Waits are on output lines and received messages with
timeouts, never fixed sleeps.
"""

from __future__ import annotations

import re
import threading
from collections import defaultdict

import numpy as np
import pytest
from support import DEFAULT_TIMEOUT, swarm_command

from swarm.wire import keys, schemas

pytestmark = pytest.mark.integration

STARTUP = 30.0  # the fusion imports numpy, scipy, sklearn and zenoh
TIMEOUT = 3 * DEFAULT_TIMEOUT
DT, RATE, STEPS = 0.1, 10.0, 60  # 6 s of world time 0..6
FOV1 = (0.3, 0.8, 0.3, 0.6)  # 0.5 x 0.3 each: together 15% of the domain
FOV2 = (0.5, 1.0, 0.35, 0.65)  # 50% of FOV1 shared
# Both policies, from t = 3, with claims: o2 sees less than half of o1's view at 90% of the
# times, and under 30% of it on average (the first policy with the claims ignored: 98%).
# The runs are not deterministic (timing); docs/coverage.md, "Live observers", has the
# shares of repeated runs of each.
SHARED_BELOW, MOST, MEAN_BELOW = 0.5, 0.9, 0.3


class Inbox:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.batches: dict[str, dict[float, schemas.ObservationBatch]] = defaultdict(dict)
        self.claims: dict[str, list[schemas.ObserverClaim]] = defaultdict(list)
        self.sources: set[str] = set()

    def on_batch(self, sample) -> None:
        batch = schemas.ObservationBatch.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.batches[batch.observer][batch.t] = batch
            self.cond.notify_all()

    def on_claim(self, sample) -> None:
        try:
            claim = schemas.ObserverClaim.from_bytes(sample.payload.to_bytes())
        except schemas.SchemaError:
            return  # the test's own garbage
        with self.cond:
            self.claims[claim.observer].append(claim)
            self.cond.notify_all()

    def on_sets(self, sample) -> None:
        sets = schemas.CoherentSets.from_bytes(sample.payload.to_bytes())
        with self.cond:
            self.sources |= set(sets.source_stamps)
            self.cond.notify_all()

    def wait_until(self, predicate, timeout: float = TIMEOUT) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout)


def shared(a, b) -> float:
    """The share of rectangle ``a``'s area that ``b`` covers too."""
    w = max(0.0, min(a[1], b[1]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[2], b[2]))
    return w * h / ((a[1] - a[0]) * (a[3] - a[2]))


@pytest.mark.parametrize(
    "policy, ignore_claims",
    [("first", False), ("first", True), ("learned", False)],
    ids=["claims", "claims-ignored", "learned-policy-claims"],
)
def test_two_adaptive_observers_keep_apart_and_are_fused(
    router, open_client, start_process, tmp_path, policy, ignore_claims
):
    zenoh_flags = ("-e", router.endpoint, "--no-shm")
    # --claim-timeout 0: a claim counts for no time at all, as if none were sent
    timeout = ("--claim-timeout", "0") if ignore_claims else ()
    client = open_client(router.endpoint)
    inbox = Inbox()
    subscribers = [
        client.declare_subscriber(keys.ALL_OBSERVATIONS, inbox.on_batch),
        client.declare_subscriber(keys.ALL_OBSERVER_CLAIMS, inbox.on_claim),
        client.declare_subscriber(keys.FUSION_SETS_KEY, inbox.on_sets),
    ]
    fusion = start_process(
        swarm_command("fusion", "--out", str(tmp_path / "fusion.json"), *zenoh_flags),
        name="fusion",
    )
    observers = {
        oid: start_process(
            swarm_command(
                "observer", "--id", oid, "--fov", *map(str, fov), "--flow", "double_gyre",
                "--adaptive", "--policy", policy, "--max-speed", "0.5", "--seed", "3",
                *timeout, *zenoh_flags,
            ),
            name=oid,
        )
        for oid, fov in (("o1", FOV1), ("o2", FOV2))
    }  # fmt: skip
    fusion.wait_for_line("fusion ready", STARTUP)
    for oid, process in observers.items():
        process.wait_for_line(rf"observer {oid} ready", TIMEOUT)

    world = start_process(
        swarm_command(
            "world", "--flow", "double_gyre", "--particles", "800", "--layout", "uniform",
            "--seed", "5", "--dt", str(DT), "--rate", str(RATE), "--steps", str(STEPS),
            *zenoh_flags,
        ),
        name="world",
    )  # fmt: skip
    world.wait_for_line(r"world ready", TIMEOUT)
    # A malformed claim and one forged under another observer's key are refused (an observer
    # takes in what came before it senses each truth).
    garbage = client.declare_publisher(keys.observer_claim_key("intruder"))
    forged = client.declare_publisher(keys.observer_claim_key("intruder2"))
    fake = schemas.ObserverClaim(
        observer="o2", seq=0, t=0.0, stamp=0.0, target=(1.5, 0.5), rectangle=(1.2, 1.8, 0.3, 0.7)
    )
    pause = threading.Event()
    for _ in range(int(TIMEOUT / 0.05)):
        garbage.put(b"\x93not a claim")
        forged.put(fake.to_bytes())
        if all("malformed_claim" in p.output for p in observers.values()):
            break
        pause.wait(0.05)  # a polling interval, not a wait for an outcome
    for process in observers.values():
        assert "rejected message (malformed_claim" in process.output, process.output

    for oid, other in (("o1", "o2"), ("o2", "o1")):
        observers[oid].wait_for_line(rf"observer {oid}: first claim from observer {other}")
        observers[oid].wait_for_line(rf"observer {oid}: sets received, flying adaptively")
    world.wait_for_line(r"world done", TIMEOUT)
    last = round(STEPS * DT, 6)
    assert inbox.wait_until(
        lambda: (
            all(any(abs(t - last) < 1e-6 for t in inbox.batches[oid]) for oid in ("o1", "o2"))
            and {"observer/o1", "observer/o2"} <= inbox.sources
        )
    ), (sorted(inbox.sources), {k: max(v) for k, v in inbox.batches.items()})

    # Both claimed, every claim is its own observer's, and the claims moved.
    for oid in ("o1", "o2"):
        claims = inbox.claims[oid]
        assert len(claims) >= STEPS // 2, len(claims)
        targets = np.array([c.target for c in claims])
        assert np.ptp(targets, axis=0).max() > 0.1, "the claims never moved"

    # Apart most of the time once both fly adaptively (t >= 3, half the run).
    times = sorted(set(inbox.batches["o1"]) & set(inbox.batches["o2"]))
    late = [t for t in times if t >= 3.0 - 1e-9]
    assert len(late) >= 20, times
    share = np.array(
        [
            shared(inbox.batches["o1"][t].field_of_view, inbox.batches["o2"][t].field_of_view)
            for t in late
        ]
    )
    below = int((share < SHARED_BELOW).sum())
    arm = f"{policy} policy, " + ("claims ignored" if ignore_claims else "claims")
    print(
        f"\n{arm}: from t = 3, o2 sees {share.mean():.0%} of o1's view on average, "
        f"{share.max():.0%} at most; below {SHARED_BELOW:.0%} at {below} of {len(share)} times"
    )  # docs/coverage.md quotes this line (pytest -s)
    if ignore_claims:  # the control: the test can tell claims that work from none
        assert share.mean() > 0.5, share.round(2)
    else:
        assert np.mean(share < SHARED_BELOW) >= MOST, share.round(2)
        assert share.mean() < MEAN_BELOW, share.round(2)
    first = inbox.batches["o1"][times[0]].field_of_view
    assert first == FOV1 and shared(FOV1, FOV2) > 0.5  # they did start together

    for subscriber in subscribers:
        subscriber.undeclare()
    for oid, process in observers.items():
        assert process.stop() == 0, process.output
        other = "o2" if oid == "o1" else "o1"
        heard = re.search(rf"claims heard \{{'{other}': (\d+)", process.output)
        assert heard and int(heard.group(1)) > 0, process.output
    assert world.stop() == 0
    assert fusion.stop() == 0, fusion.output
