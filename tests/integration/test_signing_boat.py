"""`swarm boat --signing-key` and `swarm mission --signing-key` as real processes, over
loopback UDP and over zenoh: the right key uploads and downloads; no key, a wrong key
and a forged far-future frame are refused and counted, and none of them stops the
genuine ground station. Waits are on output lines and exit codes, never sleeps."""

from __future__ import annotations

import signal
import socket

import pytest
from support import DEFAULT_TIMEOUT, pick_free_udp_port, swarm_command

from planner.mission_files import Mission, format_wpl
from swarm.wire import signing
from swarm.wire.mavlink import MissionItem, mavlink

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT  # process start-up on a loaded 2-core machine


def tank_mission() -> Mission:
    return Mission(
        (
            MissionItem(0, 3, 16, (0, 0.15, 0, 0), 39.9522090, -75.1931765, 0),
            MissionItem(1, 3, 19, (8, 0, 0.2, 0), 39.9522180, -75.1931650, 0),
            MissionItem(2, 1, 16, (1.5, 0.1, 0, 0), 2.25, 3.5, 0),
            MissionItem(3, 2, 178, (1, 0.12, -1, 0), 0, 0, 0),
        )
    )


@pytest.fixture
def keys(tmp_path) -> tuple[str, str]:
    """(the boat's key file, another key file)."""
    right, wrong = tmp_path / "boat.key", tmp_path / "wrong.key"
    signing.write_key_file(right)
    signing.write_key_file(wrong)
    return str(right), str(wrong)


def forged_clear_all() -> bytes:
    """MISSION_CLEAR_ALL as the ground station's stream (link 0, system 255, component
    190) would send it, but with a guessed key and the last possible timestamp."""
    sink = []

    class Sink:
        def write(self, data):
            sink.append(bytes(data))

    mav = mavlink.MAVLink(Sink(), srcSystem=255, srcComponent=190)
    mav.signing.secret_key = signing.SigningKey.from_passphrase("a-guessed-passphrase").secret
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = 2**48 - 2
    mav.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    return sink[-1]


def run_mission_cli(start_process, *args: str) -> tuple[int, str]:
    process = start_process(swarm_command("mission", *args), name=f"mission {args[0]}")
    return process.wait(TIMEOUT), process.output


def test_only_the_boats_key_moves_its_mission_over_udp(start_process, keys, tmp_path):
    right, wrong = keys
    out_port, in_port = pick_free_udp_port(), pick_free_udp_port()
    fingerprint = signing.load_key(right).fingerprint
    boat = start_process(
        swarm_command(
            "boat", "--id", "1", "--signing-key", right, "--no-zenoh",
            "--mavlink", f"udpout:127.0.0.1:{out_port}",
            "--mavlink", f"udpin:127.0.0.1:{in_port}",
        ),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )  # fmt: skip
    assert f"MAVLink 2 signing on (key {fingerprint})" in boat.output

    # A forgery with a far-future timestamp on the ground station's stream, first.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(forged_clear_all(), ("127.0.0.1", in_port))
    boat.wait_for_line(r"rejected MAVLink message \(bad signature, 1 so far\): MISSION_CLEAR_ALL")

    source = tmp_path / "tank.waypoints"
    source.write_text(format_wpl(tank_mission()))
    code, output = run_mission_cli(
        start_process, "upload", f"udpin:127.0.0.1:{out_port}", str(source), "--signing-key", right
    )
    assert code == 0, output
    assert "uploaded 4 items" in output
    boat.wait_for_line(r"mission of 4 items uploaded by system 255", TIMEOUT)

    # No key: the boat's signed heartbeat is heard, the unsigned clear is not obeyed.
    code, output = run_mission_cli(
        start_process, "clear", f"udpin:127.0.0.1:{out_port}", "--timeout", "0.3", "--retries", "1"
    )
    assert code == 1, output
    assert "clear: no MISSION_ACK from system 1 after 2 tries" in output

    # A wrong key: nothing the boat sends is believed, and the error says why.
    code, output = run_mission_cli(
        start_process, "download", f"udpin:127.0.0.1:{out_port}", str(tmp_path / "x.plan"),
        "--signing-key", wrong, "--wait", "1.5",
    )  # fmt: skip
    assert code == 1, output
    assert "no HEARTBEAT from any vehicle within 1.5 s; the link refused frames (bad signature" in (
        output
    )
    assert "same signing key?" in output

    # The right key, through the port the forgery came in on: the mission is intact.
    back = tmp_path / "back.waypoints"
    code, output = run_mission_cli(
        start_process, "download", f"udpout:127.0.0.1:{in_port}", str(back),
        "--system-id", "1", "--signing-key", right,
    )  # fmt: skip
    assert code == 0, output
    assert back.read_text() == source.read_text()

    assert boat.stop(signal.SIGINT, TIMEOUT) == 0
    assert "1 uploads; bad frames 0" in boat.output
    final = boat.output.rsplit("rejected ", 1)[-1]
    assert "'unsigned':" in final and "'bad signature':" in final, final
    assert "'replayed'" not in final, final  # re-sends are fresh frames, never replays
    assert "new stream" not in boat.output  # pymavlink's per-frame log line is kept out


def test_signed_missions_over_zenoh(start_process, router, keys, tmp_path):
    right, wrong = keys
    boat = start_process(
        swarm_command(
            "boat", "--id", "7", "-e", router.endpoint, "--no-shm", "--signing-key", right
        ),
        ready=r"boat 7 ready .*zenoh fleet/boat/7/mavlink/in",
        timeout=TIMEOUT,
        name="boat 7",
    )
    source = tmp_path / "tank.waypoints"
    source.write_text(format_wpl(tank_mission()))
    zenoh_flags = ("-e", router.endpoint, "--no-shm")
    code, output = run_mission_cli(
        start_process, "upload", "zenoh:7", str(source), "--signing-key", right, *zenoh_flags
    )
    assert code == 0, output
    boat.wait_for_line(r"mission of 4 items uploaded by system 255", TIMEOUT)
    code, output = run_mission_cli(
        start_process, "clear", "zenoh:7", "--signing-key", wrong, "--wait", "1.5", *zenoh_flags
    )
    assert code == 1, output
    assert "the link refused frames (bad signature" in output
    assert boat.stop(signal.SIGINT, TIMEOUT) == 0
    assert "1 uploads" in boat.output
    assert "rejected MAVLink message (bad signature" in boat.output  # the wrong key's frames


def test_a_bad_key_file_is_a_clear_error(start_process, tmp_path):
    missing = str(tmp_path / "missing.key")
    weak = tmp_path / "weak.key"
    weak.write_text("passphrase: short\n")
    boat = start_process(
        swarm_command("boat", "--id", "1", "--no-zenoh", "--signing-key", missing),
        name="boat 1",
    )
    assert boat.wait(TIMEOUT) == 2
    assert f"cannot read signing key file {missing!r}" in boat.output
    code, output = run_mission_cli(
        start_process, "clear", "udpin:127.0.0.1:1", "--signing-key", str(weak)
    )
    assert code == 2
    assert f"{weak}:1: the passphrase has 5 characters; use at least 8" in output
