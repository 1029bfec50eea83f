"""MAVProxy as a third-party ground station for a signed `swarm boat`.

The boat's key file holds a passphrase; MAVProxy derives the same key from it (SHA-256)
when it finds it in ``~/.mavproxy/signing.keys`` ("HOST:PORT PASSPHRASE" lines, read when
its link opens, so it signs from its first frame), or from ``signing key PASSPHRASE``
typed at its prompt. With the right passphrase a mission goes up and comes back; with a
wrong one the boat refuses MAVProxy's frames, and MAVProxy the boat's once told
``set allow_unsigned 0`` (by default it lets unverifiable frames in). MAVProxy runs
headless, driven through its stdin, as in test_mavproxy.py.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from pathlib import Path

import pytest
from support import pick_free_udp_port, swarm_command
from test_mavproxy import (  # noqa: F401 (mavproxy: a fixture, used by signed_mavproxy)
    TIMEOUT,
    GroundStation,
    around_origin,
    assert_same_items,
    mavproxy,
    upload_and_download,
)

from planner.mission_files import write_mission
from swarm.wire import signing

pytestmark = pytest.mark.integration

PASSPHRASE = "boat-1-mavproxy-passphrase"


@pytest.fixture
def signed_mavproxy(mavproxy) -> Callable[[str, str | None], GroundStation]:  # noqa: F811
    """``signed_mavproxy(master_url, passphrase) -> GroundStation``: MAVProxy with the
    signing module, the passphrase (if any) in its signing.keys for that link."""
    return lambda master, passphrase: mavproxy(master, "wp,signing", passphrase)


def start_boat(start_process, key_file: Path, port: int):
    return start_process(
        swarm_command(
            "boat", "--id", "1", "--no-zenoh", "--signing-key", str(key_file),
            "--mavlink", f"udpout:127.0.0.1:{port}",
        ),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )  # fmt: skip


def test_mavproxy_with_the_boats_passphrase_uploads_and_downloads(
    start_process, signed_mavproxy, tmp_path
):
    key_file = tmp_path / "boat.key"
    signing.write_key_file(key_file, PASSPHRASE)
    port = pick_free_udp_port()
    ground = signed_mavproxy(f"udpin:127.0.0.1:{port}", PASSPHRASE)
    ground.wait_for_line(r"Waiting for heartbeat", TIMEOUT)
    boat = start_boat(start_process, key_file, port)
    ground.wait_for_line(r"online system 1\b", TIMEOUT)

    assert_same_items(upload_and_download(ground, boat, tmp_path), around_origin())

    ground.close_input()
    assert ground.wait(TIMEOUT) in (0, 1), ground.output  # MAVProxy exits 1 even on success
    assert boat.stop(signal.SIGINT, TIMEOUT) == 0
    # Every frame MAVProxy sent was signed with the key: the boat refused none.
    assert "1 uploads; bad frames 0; rejected {}" in boat.output


def test_mavproxy_with_a_wrong_passphrase_is_refused(start_process, signed_mavproxy, tmp_path):
    key_file = tmp_path / "boat.key"
    signing.write_key_file(key_file, PASSPHRASE)
    port = pick_free_udp_port()
    ground = signed_mavproxy(f"udpin:127.0.0.1:{port}", "not-the-boats-passphrase")
    ground.wait_for_line(r"Waiting for heartbeat", TIMEOUT)
    # MAVProxy's allow_unsigned defaults to 1, and pymavlink asks that same callback about
    # badly signed frames: by default MAVProxy believes frames it cannot verify.
    ground.type("set allow_unsigned 0")
    boat = start_boat(start_process, key_file, port)
    # MAVProxy's own frames (its heartbeat) are signed with the wrong key: refused.
    boat.wait_for_line(r"rejected MAVLink message \(bad signature, 1 so far\)", TIMEOUT)
    source = tmp_path / "up.waypoints"
    write_mission(source, around_origin())
    ground.type(f"wp load {source}")
    ground.wait_for_line(r"Loaded 4 waypoints", TIMEOUT)  # and its MISSION_COUNT is sent
    ground.close_input()
    assert ground.wait(TIMEOUT) in (0, 1), ground.output
    assert "online system 1" not in ground.output  # nor did MAVProxy believe the boat
    assert boat.stop(signal.SIGINT, TIMEOUT) == 0
    assert "upload of 4 items" not in boat.output
    assert "0 uploads" in boat.output
