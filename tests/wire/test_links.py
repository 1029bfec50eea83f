"""``Codec.decode_sample``, the bounded MAVLink parser of one datagram or zenoh sample, on
real pymavlink frames: every frame of a sample taken, junk dropped with it, samples over
the cap refused unread, junk parsed in a bounded time."""

from __future__ import annotations

import os
import time

from swarm.wire.links import MAX_SAMPLE_BYTES, Codec
from swarm.wire.mavlink import mavlink

GCS = (255, 190)


def frames(n: int) -> bytes:
    codec = Codec(*GCS)
    return b"".join(
        codec.encode(mavlink.MAVLink_mission_request_int_message(1, 1, i, 0)) for i in range(n)
    )


def test_every_frame_of_a_sample_is_taken_and_the_junk_between_them_dropped():
    decoder = Codec(1, 1)
    one = frames(1)
    sample = b"\xfd\xfe" + one + b"\x00junk" + frames(3) + b"\xfd\x09"
    assert [m.seq for m in decoder.decode_sample(sample)] == [0, 0, 1, 2]
    assert decoder.bad_frames == 3  # one per run of junk: before, between, after
    assert [m.seq for m in decoder.decode_sample(one)] == [0]  # nothing carried over


def test_a_sample_over_the_cap_is_refused_whole():
    decoder = Codec(1, 1)
    big = frames(1) * (MAX_SAMPLE_BYTES // len(frames(1)) + 1)
    assert len(big) > MAX_SAMPLE_BYTES
    assert decoder.decode_sample(big) == []
    assert decoder.oversized == 1 and decoder.bad_frames == 1
    assert len(decoder.decode_sample(big[:MAX_SAMPLE_BYTES])) >= 15


def test_junk_costs_microseconds_per_byte_not_a_crc_per_start_byte():
    decoder = Codec(1, 1)
    worst = 0.0
    for junk in (
        b"\xfe" * MAX_SAMPLE_BYTES,
        b"\xfd" * MAX_SAMPLE_BYTES,
        os.urandom(MAX_SAMPLE_BYTES),
    ):
        started = time.perf_counter()
        assert decoder.decode_sample(junk) == []
        worst = max(worst, (time.perf_counter() - started) / len(junk))
    assert worst < 5e-6, f"{worst * 1e6:.2f} us per byte"  # measured 0.04-0.5; the old parser 5-10
