"""The boat's UDP port (robots.boat_links.UdpPort) on real loopback sockets: a udpout link
hears only its configured ground station; a udpin link answers only the sender it was
told holds the session; a burst is read in bounded slices."""

from __future__ import annotations

import socket
import time

import pytest

from robots.boat_links import MAX_DATAGRAMS, UdpPort
from swarm.wire.links import Codec
from swarm.wire.mavlink import mavlink

GCS = (255, 190)


def beat() -> bytes:
    return Codec(*GCS).encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))


@pytest.fixture
def gcs():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    yield sock
    sock.close()


def receive(port: UdpPort, count: int, timeout: float = 2.0) -> list:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < count and time.monotonic() < deadline:
        got += port.receive()
        time.sleep(0.01)
    return got


def test_udpout_hears_only_its_ground_station(gcs):
    port = UdpPort(f"udpout:127.0.0.1:{gcs.getsockname()[1]}", 1, 1)
    try:
        port.send(mavlink.MAVLink_heartbeat_message(11, 0, 0, 0, 3, 3))
        _, boat_address = gcs.recvfrom(65535)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            stranger.sendto(beat(), boat_address)
            gcs.sendto(beat(), boat_address)
            got = receive(port, 1)
        assert [(m.get_type(), sender) for m, sender in got] == [("HEARTBEAT", gcs.getsockname())]
        assert port.dropped == 1
    finally:
        port.close()


def test_udpin_sends_nothing_until_a_sender_is_held_and_then_only_to_it(gcs):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        address = probe.getsockname()
    port = UdpPort(f"udpin:127.0.0.1:{address[1]}", 1, 1)
    try:
        gcs.sendto(b"\x00" + beat(), address)  # junk, then a frame: both in one datagram
        ((msg, sender),) = receive(port, 1)
        assert msg.get_type() == "HEARTBEAT" and port.bad == 1
        assert port.peer is None  # decoded is not admitted: the node decides
        port.hold(sender)
        port.send(mavlink.MAVLink_heartbeat_message(11, 0, 0, 0, 3, 3))
        data, _ = gcs.recvfrom(65535)
        assert Codec(*GCS).decode_sample(data)[0].get_type() == "HEARTBEAT"
    finally:
        port.close()


def test_a_burst_is_read_in_bounded_slices(gcs):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        address = probe.getsockname()
    port = UdpPort(f"udpin:127.0.0.1:{address[1]}", 1, 1)
    try:
        for _ in range(3 * MAX_DATAGRAMS):
            gcs.sendto(beat(), address)
        time.sleep(0.2)
        assert len(port.receive()) == MAX_DATAGRAMS
    finally:
        port.close()
