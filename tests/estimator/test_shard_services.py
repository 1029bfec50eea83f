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


def as_reference(snapshot: Snapshot) -> Snapshot:
    """The reference a service takes at ``snapshot``'s time: its observed particles."""
    seen = ~np.isnan(snapshot.positions[:, 0])
    return Snapshot(snapshot.t, snapshot.ids[seen], snapshot.positions[seen], int(seen.sum()),
                    {}, True, 0, 2, "window")  # fmt: skip


def tracked(snapshot: Snapshot, reference: Snapshot, index: int) -> Snapshot:
    """``snapshot`` as a service tracking ``reference``'s particles assembles it."""
    rows = np.searchsorted(snapshot.ids, reference.ids)
    positions = snapshot.positions[rows]
    seen = int((~np.isnan(positions[:, 0])).sum())
    return Snapshot(snapshot.t, reference.ids, positions, seen, {}, False, index, 2, "window")


class Service:
    """What a shard's fusion service does when its host asks (FusionService.retrack_from,
    catch_up), over a list of snapshots standing for the sensors' history: later, when
    ``run`` is called, as the service's assembler thread would."""

    def __init__(self, host: ShardHost, history: list[Snapshot]):
        self.host, self.history = host, history
        self.asked: list[float] = []
        self.catch_ups = 0
        self.catch_up_gives: list[Snapshot] = []
        self._todo: list = []
        host.on_retrack, host.on_catch_up = self.retrack_from, self.catch_up

    def retrack_from(self, t, failed) -> None:
        self.asked.append(t)
        self._todo.append(lambda: self._retrack(t, failed))

    def catch_up(self) -> None:
        self.catch_ups += 1
        self._todo.append(lambda: [self.host.offer(s) for s in self.catch_up_gives])

    def _retrack(self, t, failed) -> None:
        at = [i for i, s in enumerate(self.history) if s.t == t]
        if not at:
            failed(f"the sensors' history holds nothing at t={t:g}")
            return
        reference = as_reference(self.history[at[0]])
        self.host.offer(reference)
        for i, s in enumerate(self.history[at[0] + 1 :]):
            self.host.offer(tracked(s, reference, i + 1))

    def run(self) -> None:
        todo, self._todo = self._todo, []
        for task in todo:
            task()


def shards_and_reducer(n_shards: int = 2, **loop):
    hosts = [ShardHost(OnlineCoherentSets(**PARAMS), i, n_shards) for i in range(n_shards)]
    remotes = [RemoteShard(i, through_bytes(h, {"bytes": 0}), 3) for i, h in enumerate(hosts)]
    return hosts, ReducerLoop(OnlineCoherentSets(**PARAMS), remotes, **loop)


def single_fuser(stream: list[Snapshot]) -> list:
    single = Fuser(OnlineCoherentSets(**PARAMS))
    return [single.fuse(s) for s in stream][1:]


def assert_equal_sets(got: list, expected: list) -> None:
    assert [s.t for s in got] == [s.t for s in expected]
    for mine, theirs in zip(got, expected, strict=True):
        assert np.array_equal(mine.ids, theirs.ids)
        assert np.abs(mine.eigenvalues - theirs.eigenvalues).max() < 1e-9
        assert np.array_equal(mine.labels, theirs.labels)
        assert (mine.step, mine.n_observed) == (theirs.step, theirs.n_observed)


def test_a_shard_that_missed_the_first_snapshot_tracks_again_from_the_agreed_one():
    """Shard 1 missed the world's first snapshot and took the second as its reference
    (other particles: those seen then). The reducer agrees on the earliest reference any
    shard took, asks shard 1 alone to assemble the history again from it, and the sets
    are the single fuser's that got every snapshot, from the first on. (Before, every
    shard was asked for a later common reference: the sets were not the single fuser's.)"""
    stream = snapshots(steps=7)
    hosts, loop = shards_and_reducer()
    services = [Service(host, stream) for host in hosts]
    late = as_reference(stream[1])
    hosts[0].offer(stream[0])
    hosts[1].offer(late)
    for s in stream[1:3]:
        hosts[0].offer(s)
    hosts[1].offer(tracked(stream[2], late, 1))
    assert loop.poll() is None and "disagree" in loop.waiting
    assert services[0].asked == [] and services[1].asked == [0.0]
    assert loop.poll() is None and services[1].asked == [0.0]  # retracking: asked once
    services[1].history = stream[:3]  # what the sensors' history holds by now
    services[1].run()
    got = []
    for s in stream[3:]:
        for host in hosts:
            host.offer(s)
        got.extend(iter(loop.poll, None))
    assert loop.counts["references"] == 1 and loop.counts["retracks"] == 1
    assert_equal_sets(got, single_fuser(stream))
    assert loop.reference_t == 0.0


def test_when_the_history_no_longer_holds_the_earliest_reference_the_latest_is_agreed():
    stream = snapshots(steps=7)
    hosts, loop = shards_and_reducer()
    services = [Service(host, stream) for host in hosts]
    services[1].history = stream[1:]  # evicted the first
    late = as_reference(stream[1])
    hosts[0].offer(stream[0])
    hosts[1].offer(late)
    assert loop.poll() is None and services[1].asked == [0.0]
    services[1].run()  # refused: holds nothing at t=0
    assert (
        "cannot track again"
        in hosts[1].answer(ShardCall(op="status", t=0.0, reference_t=0.0, n_sets=3)).detail
    )
    assert loop.poll() is None and services[0].asked == [0.5]
    services[0].history = stream[:2]  # what the sensors' history holds by now
    services[0].run()  # shard 0 comes over to shard 1's reference
    got = []
    for s in stream[2:]:
        for host in hosts:
            host.offer(tracked(s, late, 0))
        got.extend(iter(loop.poll, None))
    assert loop.counts["retracks"] == 2 and loop.counts["retracks_failed"] == 1
    expected = single_fuser([late, *(tracked(s, late, 0) for s in stream[2:])])
    assert_equal_sets(got, expected)


def test_shards_at_one_time_with_other_particles_all_track_again_from_the_history():
    """Both references are at t=0 but shard 1's lacks particles (taken although a source
    was missing): times agree, digests do not, and both assemble t=0 from the history."""
    stream = snapshots(steps=5)
    hosts, loop = shards_and_reducer()
    services = [Service(host, stream) for host in hosts]
    partial = stream[0].positions.copy()
    partial[::7] = np.nan
    hosts[0].offer(stream[0])
    hosts[1].offer(as_reference(Snapshot(0.0, stream[0].ids, partial, 0, {}, True, 0, 1, "w")))
    assert loop.poll() is None and services[0].asked == [0.0] == services[1].asked
    for service in services:
        service.run()
    assert loop.poll() is None and loop.reference_t == 0.0  # agreed: the reducer starts
    got = list(iter(loop.poll, None))
    assert_equal_sets(got, single_fuser(stream))


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.mark.parametrize("caught_up", [True, False], ids=["caught-up", "skipped"])
def test_a_time_one_shard_never_gets_is_fetched_or_skipped_for_all_never_waited_forever(
    caught_up,
):
    """t=1.0 reaches shard 0 but not shard 1, and nothing later comes (the world's last
    batch, lost on the way): the reducer asks shard 1 to catch up after ``catch_up_after``
    s without its progress, and skips t=1.0 for every shard after ``skip_after`` s
    (counted). Before, it waited for shard 1 forever."""
    stream = snapshots(steps=5)
    clock = Clock()
    hosts, loop = shards_and_reducer(catch_up_after=5.0, skip_after=30.0, monotonic=clock)
    services = [Service(host, stream) for host in hosts]
    got = []
    for s in stream[:2]:
        for host in hosts:
            host.offer(s)
        got.extend(iter(loop.poll, None))
    hosts[0].offer(stream[2])
    assert loop.poll() is None and "not on shards [1]" in loop.waiting
    clock.now = 4.9
    assert loop.poll() is None and services[1].catch_ups == 0
    clock.now = 5.0
    assert loop.poll() is None and services[1].catch_ups == 1
    if caught_up:
        services[1].catch_up_gives = [stream[2]]
    services[1].run()
    clock.now = 29.9
    got.extend(iter(loop.poll, None))
    if caught_up:
        assert [s.t for s in got] == [0.5, 1.0] and loop.counts["skipped"] == 0
        assert_equal_sets(got, single_fuser(stream[:3]))
        return
    assert [s.t for s in got] == [0.5] and loop.counts["skipped"] == 0
    clock.now = 30.0
    assert loop.poll() is None
    assert loop.counts["skipped"] == 1 == loop.counts["skipped_stalled"]
    assert services[1].catch_ups == 1  # asked once
    for host in hosts:
        host.offer(stream[3])
    got.extend(iter(loop.poll, None))
    assert_equal_sets(got, single_fuser([*stream[:2], stream[3]]))


def test_a_lagging_shard_that_makes_progress_is_waited_for():
    """A shard that lacks a time but is handed snapshots meanwhile (a restarted shard
    replaying its history) is not asked to catch up, nor skipped: the stall counts from
    its last progress."""
    stream = snapshots(steps=4)
    clock = Clock()
    hosts, loop = shards_and_reducer(catch_up_after=5.0, skip_after=6.0, monotonic=clock)
    services = [Service(host, stream) for host in hosts]
    for host in hosts:
        host.offer(stream[0])
    assert loop.poll() is None
    hosts[0].offer(stream[1])
    assert loop.poll() is None
    for step in range(1, 4):
        clock.now = 4.0 * step
        hosts[1].offered += 1  # progress (what it was handed is not asked for yet)
        assert loop.poll() is None
    assert services[1].catch_ups == 0 and loop.counts["skipped"] == 0
    hosts[1].offer(stream[1])
    assert [s.t for s in iter(loop.poll, None)] == [0.5]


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
