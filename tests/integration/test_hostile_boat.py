"""`swarm boat` under a hostile world, as a real process on loopback: megabytes of junk on
its zenoh key, a flood of junk UDP datagrams, and a stranger's single byte. Each time the
boat must keep its heartbeat, answer its ground station within seconds of the junk
stopping, stay within a bounded size, and tell the stranger nothing. Every flood is
bounded in time and in count; nothing leaves 127.0.0.1."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
from support import DEFAULT_TIMEOUT, pick_free_udp_port, swarm_command

from swarm.wire import keys, signing
from swarm.wire.links import Codec
from swarm.wire.mavlink import mavlink

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT  # process start-up on a loaded 2-core machine
ANSWER_WITHIN = 5.0  # seconds after the junk stops: the old boat took 25-57 s
GCS = (255, 190)


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for pid {pid}")


def request_list() -> bytes:
    return Codec(*GCS).encode(mavlink.MAVLink_mission_request_list_message(1, 1, 0))


def heartbeat() -> bytes:
    return Codec(*GCS).encode(
        mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
        )
    )


class UdpGroundStation:
    """A ground station on its own UDP socket: speaks to the boat, decodes its datagrams."""

    def __init__(self, boat_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.boat = ("127.0.0.1", boat_port)
        self.decoder = Codec(*GCS)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.boat)

    def wait_for(self, kind: str, timeout: float, resend: bytes | None = None) -> float | None:
        """Seconds until a ``kind`` message came (re-sending ``resend`` every 0.5 s)."""
        start = time.monotonic()
        next_send = start
        while (elapsed := time.monotonic() - start) < timeout:
            if resend is not None and time.monotonic() >= next_send:
                self.send(resend)
                next_send += 0.5
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            if any(m.get_type() == kind for m in self.decoder.decode_sample(data)):
                return elapsed
        return None

    def close(self) -> None:
        self.sock.close()


def flood_udp(port: int, datagram: bytes, seconds: float, limit: int) -> int:
    """Send ``datagram`` to ``port`` for ``seconds`` or ``limit`` times; how many went."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        deadline, sent = time.monotonic() + seconds, 0
        while sent < limit and time.monotonic() < deadline:
            try:
                sock.sendto(datagram, ("127.0.0.1", port))
            except OSError:  # ENOBUFS on a full loopback: the flood goes on
                continue
            sent += 1
    return sent


@pytest.fixture
def udp_boat(start_process):
    port = pick_free_udp_port()
    boat = start_process(
        swarm_command("boat", "--id", "1", "--no-zenoh", "--mavlink", f"udpin:127.0.0.1:{port}"),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )
    gcs = UdpGroundStation(port)
    yield boat, gcs, port
    gcs.close()


def test_a_udp_junk_flood_does_not_blind_the_command_link(udp_boat):
    boat, gcs, port = udp_boat
    assert gcs.wait_for("HEARTBEAT", TIMEOUT, resend=heartbeat()) is not None, boat.output
    before = rss_mib(boat.pid)

    sent = flood_udp(port, b"\xfd" * 8192, seconds=1.0, limit=200_000)
    answered = gcs.wait_for("MISSION_COUNT", ANSWER_WITHIN, resend=request_list())
    after = rss_mib(boat.pid)
    print(
        f"\n{sent} datagrams of 8 KB: answered after {answered} s, "
        f"RSS {before:.0f} -> {after:.0f} MiB"
    )
    assert answered is not None, f"no MISSION_COUNT within {ANSWER_WITHIN} s of the flood"
    assert after - before < 30, f"RSS grew {before:.0f} -> {after:.0f} MiB"

    # One datagram of 65 KB of junk costs nothing either.
    flood_udp(port, b"\xfd" * 65_000, seconds=1.0, limit=1)
    assert gcs.wait_for("MISSION_COUNT", ANSWER_WITHIN, resend=request_list()) is not None


def test_a_stranger_s_junk_byte_earns_it_nothing(udp_boat):
    boat, gcs, _ = udp_boat
    assert gcs.wait_for("HEARTBEAT", TIMEOUT, resend=heartbeat()) is not None, boat.output
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        stranger.settimeout(0.2)
        stranger.sendto(b"\x00", gcs.boat)
        # The ground station's request and the boat's telemetry must go to it alone.
        assert gcs.wait_for("MISSION_COUNT", ANSWER_WITHIN, resend=request_list()) is not None
        assert gcs.wait_for("HEARTBEAT", 3.0) is not None
        heard = []
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            try:
                heard.append(stranger.recvfrom(65535)[0])
            except TimeoutError:
                pass
        assert heard == [], f"the boat sent a stranger {len(heard)} datagrams"


def test_a_signed_boat_gives_its_session_only_to_a_signed_sender(start_process, tmp_path):
    """An unsigned but valid frame from a stranger makes it no peer of a signed boat; the
    ground station holding the key keeps the replies."""
    key_file = tmp_path / "boat.key"
    key = signing.write_key_file(key_file)
    port = pick_free_udp_port()
    boat = start_process(
        swarm_command(
            "boat", "--id", "1", "--no-zenoh", "--signing-key", str(key_file),
            "--mavlink", f"udpin:127.0.0.1:{port}",
        ),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )  # fmt: skip
    gcs = UdpGroundStation(port)
    signed = Codec(*GCS, signing_key=key)
    try:
        request = signed.encode(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
        assert gcs.wait_for("MISSION_COUNT", TIMEOUT, resend=request) is not None, boat.output
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            stranger.bind(("127.0.0.1", 0))
            stranger.settimeout(0.2)
            for _ in range(3):
                stranger.sendto(heartbeat(), gcs.boat)
                stranger.sendto(request_list(), gcs.boat)
            assert gcs.wait_for("HEARTBEAT", 3.0) is not None
            deadline, heard = time.monotonic() + 1.5, []
            while time.monotonic() < deadline:
                try:
                    heard.append(stranger.recvfrom(65535)[0])
                except TimeoutError:
                    pass
            assert heard == [], f"the boat sent an unsigned stranger {len(heard)} datagrams"
    finally:
        gcs.close()
    assert boat.stop() == 0
    assert "unsigned" in boat.output


def test_megabytes_on_the_zenoh_key_keep_the_heartbeat_and_the_replies(
    start_process, router, open_client
):
    boat = start_process(
        swarm_command("boat", "--id", "1", "-e", router.endpoint, "--no-shm"),
        ready=r"boat 1 ready .*zenoh fleet/boat/1",
        timeout=TIMEOUT,
        name="boat 1",
    )
    session = open_client(router.endpoint)
    decoder, lock = Codec(*GCS), threading.Lock()
    heard: list[tuple[float, str]] = []

    def on_sample(sample) -> None:
        with lock:
            now = time.monotonic()
            heard.extend(
                (now, m.get_type()) for m in decoder.decode_sample(sample.payload.to_bytes())
            )

    subscriber = session.declare_subscriber(keys.boat_mavlink_out_key("1"), on_sample)
    publisher = session.declare_publisher(keys.boat_mavlink_in_key("1"))
    try:
        deadline = time.monotonic() + TIMEOUT
        while not any(kind == "HEARTBEAT" for _, kind in heard) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any(kind == "HEARTBEAT" for _, kind in heard), boat.output
        before = rss_mib(boat.pid)

        flood_start = time.monotonic()
        for _ in range(3):
            publisher.put(b"\xfe" * 2**20)
        for _ in range(1000):  # 4 MB more in samples under the cap: the inbox holds 1 MiB
            publisher.put(b"\xfe" * 4096)
        # Heartbeats go on while the junk is there, and the ground station is answered.
        answered = None
        while time.monotonic() - flood_start < (3.0 if answered else ANSWER_WITHIN + 3):
            if answered is None:
                publisher.put(request_list())
            time.sleep(0.5)
            with lock:
                answered = next(
                    (t for t, k in heard if k == "MISSION_COUNT" and t > flood_start), None
                )
        with lock:
            beats = [t for t, k in heard if k == "HEARTBEAT" and t > flood_start]
        after = rss_mib(boat.pid)
        print(
            f"\n3 x 1 MB + 1000 x 4 KB: answered after "
            f"{None if answered is None else answered - flood_start} s, "
            f"{len(beats)} heartbeats, RSS {before:.0f} -> {after:.0f} MiB"
        )
        assert answered is not None and answered - flood_start < ANSWER_WITHIN
        assert beats and beats[0] - flood_start < 2.5, "no heartbeat while the junk was decoded"
        assert after - before < 50
    finally:
        subscriber.undeclare()
        publisher.undeclare()
    assert boat.stop() == 0
    assert "dropped MAVLink sample (oversized" in boat.output
