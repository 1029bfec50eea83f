"""The sharded fusion's service logic without zenoh: shards (ShardHost) fed the snapshots a
fusion service assembles, a reducer (ReducerLoop) calling them through the wire messages'
bytes, against the single fuser (Fuser) on the same snapshots; and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator import OnlineCoherentSets
from estimator.assembly import Snapshot
from estimator.fuser import Fuser
from estimator.services.shards import (
    ReducerLoop,
    RemoteShard,
    ShardError,
    ShardHost,
    ShardProgress,
    parse_shard,
)
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire.schemas import SchemaError, ShardAnswer, ShardCall

PARAMS = {"n_sets": 3, "sigma": 0.3, "n_features": 50, "precision": "double", "random_state": 4}


def snapshots(n: int = 500, steps: int = 6) -> list[Snapshot]:
    flow = DoubleGyre()
    rng = np.random.default_rng(21)
    trajectory = advect(flow, uniform_particles(flow, n, rng), np.arange(steps) * 0.5)
    ids = np.sort(rng.choice(10 * n, n, replace=False))  # ids are not row numbers
    out = []
    for i, positions in enumerate(trajectory):
        positions = positions.copy()
        if i:
            positions[rng.choice(n, n // 8, replace=False)] = np.nan
        seen = int((~np.isnan(positions[:, 0])).sum())
        out.append(Snapshot(i * 0.5, ids, positions, seen, {}, i == 0, i, 1, "window"))
    return out


def through_bytes(host: ShardHost, counter: dict):
    """A caller that sends the call and the answer as the wire carries them."""

    def call(request: ShardCall) -> ShardAnswer:
        data = request.to_bytes()
        answer = host.answer(ShardCall.from_bytes(data)).to_bytes()
        counter["bytes"] += len(data) + len(answer)
        return ShardAnswer.from_bytes(answer)

    return call


@pytest.mark.parametrize("n_shards", [1, 2, 3])
def test_reducer_over_shard_hosts_equals_the_single_fuser(n_shards):
    stream = snapshots()
    single = Fuser(OnlineCoherentSets(**PARAMS))
    expected = [single.fuse(s) for s in stream][1:]
    hosts = [ShardHost(OnlineCoherentSets(**PARAMS), i, n_shards) for i in range(n_shards)]
    counter = {"bytes": 0}
    remotes = [RemoteShard(i, through_bytes(h, counter), 3) for i, h in enumerate(hosts)]
    loop = ReducerLoop(OnlineCoherentSets(**PARAMS), remotes, clock=lambda: 1.0)
    got = []
    for snapshot in stream:
        for host in hosts:
            host.offer(snapshot)
        got.extend(iter(loop.poll, None))  # the reference starts the reducer, fusing none
    assert [s.t for s in got] == [s.t for s in expected]
    for mine, theirs in zip(got, expected, strict=True):
        assert np.array_equal(mine.ids, theirs.ids)
        assert np.abs(mine.eigenvalues - theirs.eigenvalues).max() < 1e-9
        assert adjusted_rand_score(mine.labels, theirs.labels) == 1.0
        assert np.array_equal(mine.labels, theirs.labels)
        assert (mine.step, mine.n_observed) == (theirs.step, theirs.n_observed)
    assert counter["bytes"] > 0


def test_a_restarted_shard_is_restored_and_no_update_is_lost(tmp_path):
    """Shard 1 stops after the second update; a new one starts from its saved state, is
    given the snapshots it missed (the service replays them from the sensors' history),
    the reducer restores it, and every update equals the single fuser's."""
    stream = snapshots(steps=7)
    single = Fuser(OnlineCoherentSets(**PARAMS))
    expected = [single.fuse(s) for s in stream][1:]
    hosts = [ShardHost(OnlineCoherentSets(**PARAMS), i, 2) for i in range(2)]
    progress = ShardProgress(tmp_path / "shard1.npz")
    hosts[1].on_reference, hosts[1].on_commit = progress.save_reference, progress.save_progress
    calls = [through_bytes(h, {"bytes": 0}) for h in hosts]
    remotes = [RemoteShard(i, lambda c, i=i: calls[i](c), 3) for i in range(2)]
    loop = ReducerLoop(OnlineCoherentSets(**PARAMS), remotes)
    got = []
    for snapshot in stream[:3]:
        for host in hosts:
            host.offer(snapshot)
        got.extend(iter(loop.poll, None))
    assert len(got) == 2
    for snapshot in stream[3:5]:  # shard 1 is down: the reducer waits
        hosts[0].offer(snapshot)
    calls[1] = lambda call: (_ for _ in ()).throw(ShardError("no answer"))
    assert loop.poll() is None and "does not answer" in loop.waiting
    saved = progress.load()
    assert saved is not None
    reference, checkpoint = saved
    assert checkpoint.t == stream[2].t and reference.t == stream[0].t
    hosts[1] = ShardHost(OnlineCoherentSets(**PARAMS), 1, 2)
    hosts[1].restore_from(reference)
    calls[1] = through_bytes(hosts[1], {"bytes": 0})
    for snapshot in stream[3:]:
        hosts[1].offer(snapshot)
        if snapshot.t > stream[4].t:
            hosts[0].offer(snapshot)
    got.extend(iter(loop.poll, None))  # the restore
    got.extend(iter(loop.poll, None))
    assert loop.counts["restores"] == 1
    assert [s.t for s in got] == [s.t for s in expected]
    for mine, theirs in zip(got, expected, strict=True):
        assert np.abs(mine.eigenvalues - theirs.eigenvalues).max() < 1e-9
        assert np.array_equal(mine.labels, theirs.labels)


@pytest.mark.parametrize("fails_at", ["assign", "commit"])
def test_an_update_that_fails_half_way_is_asked_again_and_equals_the_single_fuser(fails_at):
    """Shard 1 does not answer one call of the second update (lost, back at once): the
    update fails, the reducer is as before it (random numbers too), the same time is
    fused again, and every update equals the single fuser's."""
    stream = snapshots(steps=5)
    single = Fuser(OnlineCoherentSets(**PARAMS))
    expected = [single.fuse(s) for s in stream][1:]
    hosts = [ShardHost(OnlineCoherentSets(**PARAMS), i, 2) for i in range(2)]
    calls = [through_bytes(h, {"bytes": 0}) for h in hosts]
    seen = {"commit": 0, "assign": 0}

    def flaky(call: ShardCall) -> ShardAnswer:
        if call.op in seen and call.t == stream[2].t:
            seen[call.op] += 1
            if call.op == fails_at and seen[call.op] == 1:
                raise ShardError("no answer")
        return calls[1](call)

    remotes = [RemoteShard(0, calls[0], 3), RemoteShard(1, flaky, 3)]
    loop = ReducerLoop(OnlineCoherentSets(**PARAMS), remotes)
    got, failures = [], 0
    for snapshot in stream:
        for host in hosts:
            host.offer(snapshot)
        while True:
            try:
                sets = loop.poll()
            except ShardError:
                failures += 1
                continue
            if sets is None:
                break
            got.append(sets)
    assert failures == 1
    assert [s.t for s in got] == [s.t for s in expected]
    for mine, theirs in zip(got, expected, strict=True):
        assert np.abs(mine.eigenvalues - theirs.eigenvalues).max() < 1e-9
        assert np.array_equal(mine.labels, theirs.labels)


def test_shards_that_took_different_references_are_asked_for_a_later_common_one():
    """Shard 1 missed the first snapshot and took the second as its reference: the
    reducer asks every shard for a reference after all they hold; each service resets its
    tracking (here: the test makes the next snapshot a reference), references earlier than
    asked are refused again, and the sets then equal a single fuser's from that reference."""
    stream = snapshots(steps=8)
    as_reference = [
        Snapshot(
            s.t, s.ids, np.nan_to_num(s.positions, nan=0.5), s.ids.size, {}, True, 0, 2, "window"
        )
        for s in stream
    ]
    hosts = [ShardHost(OnlineCoherentSets(**PARAMS), i, 2) for i in range(2)]
    resets = [0, 0]
    for i, host in enumerate(hosts):
        host.on_retrack = lambda i=i: resets.__setitem__(i, resets[i] + 1)
    remotes = [RemoteShard(i, through_bytes(h, {"bytes": 0}), 3) for i, h in enumerate(hosts)]
    loop = ReducerLoop(OnlineCoherentSets(**PARAMS), remotes)
    hosts[0].offer(stream[0])
    hosts[1].offer(as_reference[1])
    for host in hosts:
        host.offer(stream[2])
    assert loop.poll() is None and "disagree" in loop.waiting
    assert resets == [1, 1] and loop.counts["retracks"] == 1
    assert loop.poll() is None and loop.counts["retracks"] == 1  # asked once
    hosts[0].offer(as_reference[2])  # too early (not after t=1.0): refused, reset again
    assert resets == [2, 1]
    for host in hosts:
        host.offer(as_reference[3])
    got = []
    for snapshot in stream[4:]:
        for host in hosts:
            host.offer(snapshot)
        got.extend(iter(loop.poll, None))
    assert loop.counts["references"] == 1
    single = Fuser(OnlineCoherentSets(**PARAMS))
    expected = [single.fuse(s) for s in [as_reference[3], *stream[4:]]][1:]
    assert [s.t for s in got] == [s.t for s in expected]
    for mine, theirs in zip(got, expected, strict=True):
        assert np.abs(mine.eigenvalues - theirs.eigenvalues).max() < 1e-9
        assert np.array_equal(mine.labels, theirs.labels)


def test_a_snapshot_one_shard_never_had_is_skipped():
    stream = snapshots(steps=4)
    hosts = [ShardHost(OnlineCoherentSets(**PARAMS), i, 2) for i in range(2)]
    counter = {"bytes": 0}
    remotes = [RemoteShard(i, through_bytes(h, counter), 3) for i, h in enumerate(hosts)]
    loop = ReducerLoop(OnlineCoherentSets(**PARAMS), remotes)
    for host in hosts:
        host.offer(stream[0])
    assert loop.poll() is None and loop.reducer is not None
    hosts[0].offer(stream[1])
    for snapshot in stream[2:]:
        for host in hosts:
            host.offer(snapshot)
    assert loop.poll() is None  # t = 0.5 is only on shard 0, which holds t = 1.0 too
    published = list(iter(loop.poll, None))
    assert loop.counts["skipped"] == 1
    assert [s.t for s in published] == [1.0, 1.5]


def test_refusals():
    with pytest.raises(ValueError, match="I/N"):
        parse_shard("3/3")
    with pytest.raises(ValueError, match="I/N"):
        parse_shard("one")
    host = ShardHost(OnlineCoherentSets(**PARAMS), 0, 2)
    call = ShardCall(op="candidates", t=0.0, reference_t=0.0, n_sets=3)
    assert host.answer(call).status == "not_ready"
    host.offer(snapshots(steps=1)[0])
    wrong = ShardCall(op="candidates", t=0.0, reference_t=5.0, n_sets=3)
    answer = host.answer(wrong)
    assert answer.status == "refused" and "reference" in answer.detail
    early = ShardCall(op="moments", t=0.0, reference_t=0.0, n_sets=3, coefficients=np.eye(2))
    assert host.answer(early).status == "refused"
    with pytest.raises(SchemaError, match="needs it"):
        ShardCall(op="scale", t=0.0, reference_t=0.0, n_sets=3)

    def lying(request: ShardCall) -> ShardAnswer:  # a shard that answers with a wrong shape
        return ShardAnswer(
            op=request.op, status="ok", shard=0, t=request.t, ranks=np.arange(3),
            positions=np.zeros((3, 3)), count=3,
        )  # fmt: skip

    remote = RemoteShard(0, lying, 3)
    remote.n = 10
    with pytest.raises(ShardError, match="positions has shape"):
        remote.candidates()
    other = {**PARAMS, "sigma": 0.4}
    hosts = [ShardHost(OnlineCoherentSets(**other), 0, 1)]
    hosts[0].offer(snapshots(steps=1)[0])
    loop = ReducerLoop(
        OnlineCoherentSets(**PARAMS), [RemoteShard(0, through_bytes(hosts[0], {"bytes": 0}), 3)]
    )
    with pytest.raises(ShardError, match="other estimator parameters"):
        loop.poll()
