"""How long a UDP junk flood blinds `swarm boat`, and what it does to its size.

::

    .venv/bin/python tools/udp_flood.py                       # 1 s of 8 KB datagrams of 0xFD
    .venv/bin/python tools/udp_flood.py --size 65000 --count 1
    .venv/bin/python tools/udp_flood.py --repo OTHER_CHECKOUT  # another version's boat

Starts a boat on ``udpin:127.0.0.1:<free port>`` (from ``--repo``), makes itself its ground
station (MISSION_REQUEST_LIST until MISSION_COUNT), floods the port from another socket
for ``--seconds`` (or ``--count`` datagrams), then asks again every 0.5 s: prints how many
datagrams went, the seconds until the boat answered after the flood, and its RSS before,
at the end of the flood and after the answer. Loopback only.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from swarm.wire.links import Codec
from swarm.wire.mavlink import mavlink

log = logging.getLogger("udp_flood")
REPO = Path(__file__).resolve().parents[1]
GCS = (255, 190)


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def seconds_to_answer(sock: socket.socket, port: int, timeout: float) -> float | None:
    """Seconds until MISSION_COUNT answers a MISSION_REQUEST_LIST sent every 0.5 s."""
    codec = Codec(*GCS)
    request = codec.encode(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    start = next_send = time.monotonic()
    while time.monotonic() - start < timeout:
        if time.monotonic() >= next_send:
            sock.sendto(request, ("127.0.0.1", port))
            next_send += 0.5
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            continue
        if any(m.get_type() == "MISSION_COUNT" for m in codec.decode_sample(data)):
            return time.monotonic() - start
    return None


def flood(port: int, size: int, seconds: float, count: int) -> int:
    junk, sent = b"\xfd" * size, 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        deadline = time.monotonic() + seconds
        while sent < count and time.monotonic() < deadline:
            try:
                sock.sendto(junk, ("127.0.0.1", port))
            except OSError:  # ENOBUFS: the loopback is full, the flood goes on
                continue
            sent += 1
    return sent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repo", type=Path, default=REPO, help="checkout whose boat runs")
    parser.add_argument("--size", type=int, default=8192, help="bytes per datagram")
    parser.add_argument("--seconds", type=float, default=1.0, help="flood length")
    parser.add_argument("--count", type=int, default=10**6, help="most datagrams sent")
    parser.add_argument("--timeout", type=float, default=120.0, help="longest wait for an answer")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    port = free_udp_port()
    env = {**os.environ, "PYTHONPATH": str(args.repo), "PYTHONUNBUFFERED": "1"}
    argv_boat = [sys.executable, "-m", "swarm.cli", "boat", "--id", "1", "--no-zenoh"]
    boat = subprocess.Popen(
        [*argv_boat, "--mavlink", f"udpin:127.0.0.1:{port}"],
        env=env,
        cwd=args.repo,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
            gcs.bind(("127.0.0.1", 0))
            gcs.settimeout(0.2)
            if seconds_to_answer(gcs, port, 30.0) is None:
                log.error("the boat never answered before the flood")
                return 1
            before = rss_mib(boat.pid)
            sent = flood(port, args.size, args.seconds, args.count)
            peak = rss_mib(boat.pid)
            blind = seconds_to_answer(gcs, port, args.timeout)
            log.info(
                "%d datagrams of %d B; answered %s s after the flood; RSS %.0f -> %.0f MiB "
                "at its end, %.0f MiB after",
                sent,
                args.size,
                "never" if blind is None else f"{blind:.2f}",
                before,
                peak,
                rss_mib(boat.pid),
            )
    finally:
        boat.kill()
        boat.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
