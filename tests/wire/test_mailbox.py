"""``PayloadQueue`` bounded in bytes as well as in count (the boat's zenoh inbox)."""

from __future__ import annotations

import pytest

from swarm.wire.mailbox import PayloadQueue


def test_the_oldest_go_when_the_bytes_would_overflow():
    q = PayloadQueue(100, max_bytes=10)
    for payload in (b"aaaa", b"bbbb", b"cccc"):
        q.put(payload)
    assert q.dropped == 1 and q.bytes_waiting == 8
    assert [q.take(0), q.take(0), q.take(0)] == [b"bbbb", b"cccc", None]
    assert q.bytes_waiting == 0


def test_a_payload_larger_than_the_whole_mailbox_is_dropped_itself():
    q = PayloadQueue(100, max_bytes=10)
    q.put(b"keep")
    q.put(b"x" * 11)
    assert q.dropped == 1 and q.take(0) == b"keep"


@pytest.mark.parametrize("max_bytes", [0, -1, 1.5, True])
def test_a_bad_byte_bound_is_refused(max_bytes):
    with pytest.raises(ValueError, match="max_bytes"):
        PayloadQueue(4, max_bytes=max_bytes)
