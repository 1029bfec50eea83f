"""Checkpoints of the fusion's state (estimator.checkpoint): a round trip resumes exactly,
and a torn, corrupt, foreign or mismatched file is refused with a message naming it,
before anything is used. Also the fusion's checkpoint writer and the resumed assembler.
No zenoh."""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import struct

import msgpack
import numpy as np
import pytest

from estimator import OnlineCoherentSets
from estimator import checkpoint as ck
from estimator.assembly import Rejected, SnapshotAssembler, source_name
from estimator.fuser import Fuser
from estimator.services import fusion as fusion_module
from estimator.services.checkpoints import CheckpointWriter
from estimator.services.fusion import FusionService
from estimator.services.fusion_cli import add_arguments, make_estimator, run
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire.schemas import CoherentSets, ObservationBatch

N = 120


@pytest.fixture(scope="module")
def gyre():
    """120 double-gyre particles at 9 times, 15 of them unobserved in snapshot 3."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, N, np.random.default_rng(3))
    trajectory = advect(flow, x0, np.linspace(0.0, 16.0, 9))
    trajectory[3, :15] = np.nan
    trajectory.flags.writeable = False
    return trajectory


def make(**params):
    return OnlineCoherentSets(**{"n_sets": 3, "sigma": 0.75, "random_state": 0, **params})


def fitted(trajectory, upto, **params):
    est = make(**params)
    for snapshot in trajectory[:upto]:
        est.partial_fit(snapshot)
    return est


def sets_of(est, t=1.0):
    return CoherentSets(
        t=t,
        step=est.n_snapshots_ + 1,
        ids=np.arange(N),
        labels=est.labels_,
        eigenvalues=est.eigenvalues_,
        n_sets=est.n_sets,
        n_observed=est.n_observed_,
        stamp=5.0,
    )


def capture(est, t=4.0, latest=None):
    return ck.FusionCheckpoint.capture(
        est, t=t, tracked_ids=np.arange(N) * 3, index=5, fused=5, latest=latest
    )


@pytest.fixture
def saved(gyre, tmp_path):
    """A checkpoint file of an estimator that absorbed 5 snapshots."""
    est = fitted(gyre, 5)
    path = tmp_path / "fusion.ckpt"
    ck.save(path, capture(est, latest=sets_of(est)))
    return path


def refused(path, *patterns):
    with pytest.raises(ck.CheckpointError) as info:
        ck.load(path).build_estimator(path)
    message = str(info.value)
    assert str(path) in message
    for pattern in patterns:
        assert pattern in message, message
    return message


# --------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"solver": "exact"},
        {"decay": 0.9, "n_features": 30},
        {"period": (2.0, None)},
        {"n_sets": "auto", "max_sets": 6, "count_patience": 2},
    ],
    ids=["nystrom", "exact", "decay", "periodic", "auto"],
)
def test_a_resumed_estimator_goes_on_exactly_as_the_original(gyre, tmp_path, params):
    original = fitted(gyre, 5, **params)
    path = tmp_path / "c.ckpt"
    ck.save(path, capture(original))
    loaded = ck.load(path)
    resumed = loaded.build_estimator(path)
    assert np.array_equal(resumed.labels_, original.labels_)
    assert np.array_equal(resumed.predict(gyre[0]), original.predict(gyre[0]))
    for snapshot in gyre[5:]:
        original.partial_fit(snapshot)
        resumed.partial_fit(snapshot)
        # Bit for bit: the same running mean, eigenpairs and k-means random numbers.
        assert np.array_equal(resumed.accumulator_.total, original.accumulator_.total)
        assert np.array_equal(resumed.eigenvalues_, original.eigenvalues_)
        assert np.array_equal(resumed.labels_, original.labels_)
        assert resumed.n_sets_ == original.n_sets_
    assert resumed.n_snapshots_ == original.n_snapshots_
    assert resumed.get_params() == original.get_params()


def test_the_service_fields_round_trip(gyre, saved):
    loaded = ck.load(saved)
    assert loaded.t == 4.0 and loaded.index == 5 and loaded.fused == 5
    assert np.array_equal(loaded.tracked_ids, np.arange(N) * 3)
    assert loaded.latest is not None and loaded.latest.t == 1.0
    assert np.array_equal(loaded.latest.labels, fitted(gyre, 5).labels_)


def test_a_checkpoint_right_after_the_reference_resumes(gyre, tmp_path):
    original = fitted(gyre, 1)  # the reference only: no labels yet
    path = tmp_path / "ref.ckpt"
    ck.save(path, capture(original))
    resumed = ck.load(path).build_estimator(path)
    assert not hasattr(resumed, "labels_")
    for snapshot in gyre[1:4]:
        original.partial_fit(snapshot)
        resumed.partial_fit(snapshot)
    assert np.array_equal(resumed.labels_, original.labels_)


def test_capture_is_not_changed_by_later_updates(gyre):
    est = fitted(gyre, 4)
    state = capture(est)
    before = ck.encode(state)
    est.partial_fit(gyre[4])
    est.partial_fit(gyre[5])
    assert ck.encode(state) == before


def test_a_random_state_that_is_a_generator_cannot_be_checkpointed(gyre):
    est = make(random_state=np.random.default_rng(0))
    est.partial_fit(gyre[0])
    with pytest.raises(ValueError, match="seeded with an int"):
        capture(est)


def test_the_file_starts_with_the_documented_header(saved):
    data = saved.read_bytes()
    magic, version, length, digest = struct.unpack(">8sIQ32s", data[:52])
    assert (magic, version, length) == (b"FLOWSWCK", 1, len(data) - 52)
    assert digest == hashlib.sha256(data[52:]).digest()


# --------------------------------------------------------------------------------------
# Refusals


@pytest.mark.parametrize("keep", [0, 30, 52, 53, -1, -1000])
def test_a_truncated_file_is_refused(saved, keep):
    data = saved.read_bytes()
    saved.write_bytes(data[:keep] if keep >= 0 else data[: len(data) + keep])
    refused(saved, "truncated")


def test_trailing_bytes_are_refused(saved):
    saved.write_bytes(saved.read_bytes() + b"\0")
    refused(saved, "1 bytes after")


@pytest.mark.parametrize("where", [52, 200, -1], ids=["first", "middle", "last"])
def test_a_flipped_byte_in_the_state_is_refused(saved, where):
    data = bytearray(saved.read_bytes())
    data[where] ^= 0x01
    saved.write_bytes(bytes(data))
    refused(saved, "checksum mismatch", "corrupt")


def test_a_flipped_byte_in_the_checksum_is_refused(saved):
    data = bytearray(saved.read_bytes())
    data[30] ^= 0x80
    saved.write_bytes(bytes(data))
    refused(saved, "checksum mismatch")


def test_another_file_is_refused(saved):
    saved.write_bytes(b'{"not": "a checkpoint"}' + b" " * 60)
    refused(saved, "not a fusion checkpoint")


def test_another_format_version_is_refused(saved):
    data = bytearray(saved.read_bytes())
    data[8:12] = struct.pack(">I", 2)
    saved.write_bytes(bytes(data))
    refused(saved, "format version 2", "reads version 1")


def test_a_missing_file_is_refused_with_its_name(tmp_path):
    refused(tmp_path / "nope.ckpt", "cannot read")


def rewrite(path, change):
    """Re-sign a changed state: the checksum passes, the content must still be checked."""
    data = path.read_bytes()
    state = msgpack.unpackb(data[52:], raw=False)
    change(state)
    body = msgpack.packb(state, use_bin_type=True)
    path.write_bytes(
        struct.pack(">8sIQ32s", b"FLOWSWCK", 1, len(body), hashlib.sha256(body).digest()) + body
    )


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (lambda s: s.pop("t"), "field state.t is missing"),
        (lambda s: s.update(kind="something else"), "field state.kind"),
        (lambda s: s.update(t=float("nan")), "field state.t must be a finite number"),
        (lambda s: s.update(t=1e300), "field state.t must be within +-1e+12, got 1e+300"),
        (lambda s: s["tracked_ids"].update(shape=[N + 1]), "field state.tracked_ids"),
        (lambda s: s["estimator"]["fitted"]["labels_"].update(dtype="|O"), "labels_ has dtype"),
        (lambda s: s["estimator"].update(rng_state="{"), "rng_state is not JSON"),
        (lambda s: s["estimator"]["params"].update(sigma=-1.0), "sigma"),
        (lambda s: s["estimator"]["params"].update(bogus=1), "parameters do not fit"),
        (lambda s: s.update(latest=b"junk"), "field state.latest is not a CoherentSets"),
    ],
    ids=["missing", "kind", "nan", "huge-t", "ids", "dtype", "rng", "param", "unknown", "latest"],
)
def test_content_that_does_not_fit_is_refused(saved, change, pattern):
    rewrite(saved, change)
    refused(saved, pattern)


def test_a_checkpoint_of_other_parameters_is_refused(saved):
    loaded = ck.load(saved)
    ck.check_compatible(loaded, make(blas_threads=None), saved)  # changes no result
    with pytest.raises(ck.CheckpointError, match=r"sigma=0\.75 \(now 0\.5\)"):
        ck.check_compatible(loaded, make(sigma=0.5), saved)


def fusion_args(tmp_path, *extra):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    # No router on this port: a refused checkpoint must stop the service before it connects.
    return parser.parse_args(["-e", "tcp/127.0.0.1:9", *extra])


def test_the_service_refuses_a_corrupt_checkpoint_and_leaves_it_alone(saved, tmp_path, caplog):
    data = bytearray(saved.read_bytes())
    data[-5] ^= 0xFF
    saved.write_bytes(bytes(data))
    assert run(fusion_args(tmp_path, "--checkpoint", str(saved))) == 1
    assert saved.read_bytes() == bytes(data)
    assert f"checkpoint {saved}: checksum mismatch" in caplog.text
    assert "not resuming" in caplog.text


def test_with_fresh_a_refused_checkpoint_is_set_aside_and_the_service_starts(
    saved, tmp_path, caplog
):
    saved.write_bytes(saved.read_bytes()[:-5])  # torn
    torn = saved.read_bytes()
    assert run(fusion_args(tmp_path, "--checkpoint", str(saved), "--fresh")) == 1
    assert "truncated" in caplog.text and "starting afresh (--fresh)" in caplog.text
    assert "no zenoh router answers" in caplog.text  # (none here): it went on to start
    (aside,) = tmp_path.glob("fusion.ckpt.stale-*")
    assert aside.read_bytes() == torn and not saved.exists()


def test_the_service_resumes_only_from_a_checkpoint_of_its_own_flags(gyre, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="estimator.services.fusion_cli")
    path = tmp_path / "own.ckpt"
    args = fusion_args(tmp_path, "--checkpoint", str(path))
    est = make_estimator(args)
    for snapshot in gyre[:3]:
        est.partial_fit(snapshot)
    ck.save(path, capture(est))
    assert run(fusion_args(tmp_path, "--checkpoint", str(path), "--sigma", "0.5")) == 1
    assert "sigma=0.75 (now 0.5)" in caplog.text
    assert "resuming from checkpoint" not in caplog.text
    caplog.clear()
    assert run(args) == 1  # no router: but it got as far as resuming
    assert "resuming from checkpoint" in caplog.text
    assert "no zenoh router answers at" in caplog.text


def test_save_is_atomic_when_the_rename_fails(saved, gyre, monkeypatch):
    before = saved.read_bytes()

    def broken(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError):
        ck.save(saved, capture(fitted(gyre, 6), t=9.0))
    assert saved.read_bytes() == before
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]


# --------------------------------------------------------------------------------------
# The service side: the writer, the fuser, the resumed assembler


def test_the_writer_writes_the_newest_and_a_last_one_at_close(gyre, tmp_path):
    path = tmp_path / "w.ckpt"
    (tmp_path / ".w.ckpt.999.tmp").write_bytes(b"torn")  # left by a killed writer
    writer = CheckpointWriter(path, every=3)
    assert not (tmp_path / ".w.ckpt.999.tmp").exists()
    est = fitted(gyre, 5)
    writer.offer(capture(est, t=1.0))
    writer.close(capture(est, t=2.0))
    assert ck.load(path).t == 2.0
    stats = writer.stats()
    assert stats["failed"] == 0 and stats["last_t"] == 2.0
    assert 1 <= stats["written"] <= 2


def test_a_failing_writer_counts_and_goes_on(gyre, tmp_path):
    writer = CheckpointWriter(tmp_path / "missing-folder" / "w.ckpt", every=1)
    writer.close(capture(fitted(gyre, 2)))
    assert writer.failed == 1 and writer.written == 0


def test_the_last_write_at_exit_is_always_logged_when_it_fails(gyre, tmp_path, caplog):
    writer = CheckpointWriter(tmp_path / "missing-folder" / "w.ckpt", every=1)
    est = fitted(gyre, 2)
    for k in range(8):  # failures before it, so many that the writer stops logging each
        writer.offer(capture(est, t=float(k)))
        writer._thread.join(timeout=0.2)  # (not stopping: lets the write happen)
    caplog.clear()
    writer.close(capture(est, t=9.0))
    assert "cannot write the last checkpoint" in caplog.text and "t=9" in caplog.text
    assert writer.final_failed  # and the command exits 1


def test_a_world_behind_the_checkpoint_is_another_run(gyre, tmp_path):
    check = ck.WorldCheck(capture(fitted(gyre, 2), t=4.0), stale_after=3)
    ids = np.arange(N) * 3  # the tracked ids of capture()
    assert check.see(0.1, ids) is None and check.see(0.2, ids) is None
    problem = check.see(0.3, ids)
    assert problem is not None and "t=4" in problem and "t=0.3" in problem
    assert check.decided and check.see(0.4, ids) is None  # said once


def test_a_world_of_other_particles_is_another_world(gyre):
    check = ck.WorldCheck(capture(fitted(gyre, 2), t=4.0), stale_after=2)
    assert check.see(5.0, np.array([1, 2])) is None  # later, but none of them tracked
    assert "none of the 120 particles" in (check.see(5.1, np.array([4, 5])) or "")


def test_a_world_that_goes_on_fits_after_a_lagging_message(gyre):
    check = ck.WorldCheck(capture(fitted(gyre, 2), t=4.0), stale_after=2)
    assert check.see(3.9, np.array([3])) is None  # one lagging sensor
    assert check.see(4.1, None) is None  # a glider's fix, later: the world goes on
    assert check.decided and check.problem is None
    assert check.see(0.0, np.array([1])) is None


def observation(observer, t, ids, positions):
    return ObservationBatch(
        observer=observer,
        seq=0,
        t=t,
        stamp=1.0,
        ids=np.asarray(ids, dtype=np.int64),
        positions=np.asarray(positions, dtype=float),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    )


def test_a_resumed_fuser_and_assembler_go_on_as_the_uninterrupted_ones(gyre):
    """The whole service state: fusing snapshots 0..8 in one go equals fusing 0..4,
    checkpointing, and fusing 5..8 with a fresh Fuser and assembler restored from it."""
    ids = np.arange(N) * 3 + 7  # world particle ids, in the rows' order

    def messages(step):
        positions = gyre[step]
        seen = ~np.isnan(positions).any(axis=1)
        return [observation("a", step * 0.5, ids[seen], positions[seen])]

    def run_through(fuser, assembler, steps):
        out = []
        for step in steps:
            for message in messages(step):
                for snapshot in assembler.add(message) + assembler.flush():
                    sets = fuser.fuse(snapshot)
                    out.append((snapshot, sets))
        return out

    whole_fuser, whole_assembler = Fuser(make()), SnapshotAssembler(min_observed=10)
    whole = run_through(whole_fuser, whole_assembler, range(9))

    first_fuser, first_assembler = Fuser(make()), SnapshotAssembler(min_observed=10)
    first = run_through(first_fuser, first_assembler, range(5))
    checkpoint = ck.decode(ck.encode(first_fuser.checkpoint(first[-1][0])))
    fuser, assembler = Fuser(make()), SnapshotAssembler(min_observed=10)
    fuser.restore(checkpoint, checkpoint.build_estimator())
    ck.restore_assembler(assembler, checkpoint)
    assert fuser.latest is not None and fuser.latest.t == first[-1][1].t
    with pytest.raises(Rejected, match="late"):  # times up to the checkpoint are done
        assembler.add(messages(4)[0])
    rest = run_through(fuser, assembler, range(5, 9))

    assert len(rest) == 4
    for (want_snapshot, want), (got_snapshot, got) in zip(whole[5:], rest, strict=True):
        assert got_snapshot.index == want_snapshot.index
        assert np.array_equal(got_snapshot.ids, want_snapshot.ids)
        assert np.array_equal(got_snapshot.positions, want_snapshot.positions, equal_nan=True)
        assert got.step == want.step
        assert np.array_equal(got.labels, want.labels)
        assert np.array_equal(got.eigenvalues, want.eigenvalues)


def test_restore_assembler_needs_a_fresh_assembler(saved):
    assembler = SnapshotAssembler(min_observed=1)
    assembler.add(observation("a", 0.0, [1, 2], [[0, 0], [1, 1]]))
    with pytest.raises(ValueError, match="fresh"):
        ck.restore_assembler(assembler, ck.load(saved))


def _sent_by_two_observers(gyre):
    """``sent(step, name)``: the message observer "a" or "b" sends at a step (two
    overlapping halves of the particles)."""
    ids = np.arange(N)
    halves = {"a": ids < 70, "b": ids >= 50}

    def sent(step, name):
        positions = gyre[step][halves[name]]
        seen = ~np.isnan(positions).any(axis=1)
        return observation(name, step * 0.5, ids[halves[name]][seen], positions[seen])

    return sent


def _uninterrupted(sent) -> list:
    """The snapshots of steps 0..8 a live assembler makes of both observers' messages."""
    live = SnapshotAssembler(min_observed=10)
    live.set_live({"observer/a", "observer/b"})
    whole = [s for step in range(9) for name in "ab" for s in live.add(sent(step, name))]
    assert [s.index for s in whole] == list(range(9))
    return whole


def _resumed(whole, replay, live_messages):
    """FusionService's catch-up without zenoh: resumed from a checkpoint after ``whole[3]``,
    it replays the history ``replay`` and then takes ``live_messages`` in its assembler
    thread; the service and the snapshots it sent to its estimator."""
    fuser = Fuser(make())
    for snapshot in whole[:4]:
        fuser.fuse(snapshot)
    checkpoint = ck.decode(ck.encode(fuser.checkpoint(whole[3])))
    service = FusionService(None, Fuser(make()), SnapshotAssembler(min_observed=10))
    service.resume_from(checkpoint, checkpoint.build_estimator())
    service._replay = [(source_name(m), m) for m in replay]
    service._live = {"observer/a": None, "observer/b": None}
    for message in live_messages:
        service._inbox.put((source_name(message), message))
    service._inbox.put(fusion_module._STOP)
    service._assemble_loop()
    resumed = []
    while not service._work.empty():
        resumed.append(service._work.get_nowait())
    return service, resumed


def test_the_replay_assembles_the_history_by_world_time_as_the_live_run_did(gyre):
    """The snapshots after a checkpoint, assembled from the history (up to the newest time
    every source sent, then the live messages that complete the rest; live duplicates of
    the history skipped), are the snapshots a live assembler made from the same messages."""
    sent = _sent_by_two_observers(gyre)
    whole = _uninterrupted(sent)
    # History: a's up to step 8, b's up to step 6 (it answered first); then live: b's
    # steps 6 (already in its history), 7 and 8.
    replay = [sent(step, "a") for step in range(4, 9)] + [sent(step, "b") for step in range(4, 7)]
    service, resumed = _resumed(whole, replay, [sent(step, "b") for step in (6, 7, 8)])

    assert [s.index for s in resumed] == [4, 5, 6, 7, 8]
    for want, got in zip(whole[4:], resumed, strict=True):
        assert got.t == want.t
        assert np.array_equal(got.positions, want.positions, equal_nan=True)
        assert dict(got.source_stamps) == dict(want.source_stamps)
    assert service.stats()["resumed"]["live_duplicates"] == 1
    assert service.stats()["resumed"]["replayed_snapshots"] == 3  # steps 4..6; 7, 8 live


def test_after_the_replay_the_first_live_time_waits_for_every_source_the_history_had(gyre):
    """A resumed service has heard every replayed source: its first live world time waits
    for all of them, as the uninterrupted run's does, and is not released with the message
    that happened to come first (the others then dropped as late)."""
    sent = _sent_by_two_observers(gyre)
    whole = _uninterrupted(sent)
    replay = [sent(step, name) for step in range(4, 7) for name in "ab"]
    # Live: a's message of each later time comes first.
    service, resumed = _resumed(
        whole, replay, [sent(step, name) for step in (7, 8) for name in "ab"]
    )

    assert [s.index for s in resumed] == [4, 5, 6, 7, 8]
    for want, got in zip(whole[4:], resumed, strict=True):
        assert dict(got.source_stamps) == dict(want.source_stamps), got.t
    assert service.stats()["late_dropped"] == 0
