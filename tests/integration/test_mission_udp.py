"""`swarm boat` and `swarm mission` as real processes: a mission file goes up and comes
back over MAVLink 2 on loopback UDP (both directions of udpin/udpout) and over zenoh
through a router. Waits are on output lines and exit codes with timeouts, never sleeps."""

from __future__ import annotations

import math
import signal

import pytest
from support import DEFAULT_TIMEOUT, pick_free_port, pick_free_udp_port, swarm_command

from planner.mission_files import Mission, format_wpl, read_mission, write_mission
from swarm.wire.mavlink import MissionItem

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT  # process start-up on a loaded 2-core machine


def tank_mission() -> Mission:
    """Frames 3 and 6 around the boat's default origin, local NED, a drift leg."""
    return Mission(
        (
            MissionItem(0, 3, 16, (0, 0.15, 0, math.nan), 39.9522090, -75.1931765, 0),
            MissionItem(1, 6, 19, (8, 0, 0.2, 0), 39.9522180, -75.1931650, 0),
            MissionItem(2, 1, 16, (1.5, 0.1, 0, 0), 2.25, 3.5, 0),
            MissionItem(3, 2, 178, (1, 0.12, -1, 0), 0, 0, 0),
        )
    )


def run_mission_cli(start_process, *args: str) -> tuple[int, str]:
    process = start_process(swarm_command("mission", *args), name=f"mission {args[0]}")
    code = process.wait(TIMEOUT)
    return code, process.output


def test_upload_and_download_round_trip_a_file_over_udp(start_process, tmp_path):
    out_port, in_port = pick_free_udp_port(), pick_free_udp_port()
    unreachable = pick_free_port()  # no zenoh router there: the boat must carry on
    boat = start_process(
        swarm_command(
            "boat", "--id", "1",
            "--mavlink", f"udpout:127.0.0.1:{out_port}",
            "--mavlink", f"udpin:127.0.0.1:{in_port}",
            "-e", f"tcp/127.0.0.1:{unreachable}",
        ),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )  # fmt: skip
    assert "no zenoh router reachable, serving MAVLink only" in boat.output

    source = tmp_path / "tank.waypoints"
    source.write_text(format_wpl(tank_mission()))
    # The boat sends to out_port: the ground station listens there.
    code, output = run_mission_cli(
        start_process, "upload", f"udpin:127.0.0.1:{out_port}", str(source)
    )
    assert code == 0, output
    assert "uploaded 4 items" in output
    boat.wait_for_line(r"mission of 4 items uploaded by system 255", TIMEOUT)

    # The boat listens on in_port: the ground station speaks first (its heartbeat).
    plan = tmp_path / "back.plan"
    code, output = run_mission_cli(
        start_process, "download", f"udpout:127.0.0.1:{in_port}", str(plan), "--system-id", "1"
    )
    assert code == 0, output
    back = read_mission(plan)
    assert back.home == pytest.approx((39.9522, -75.1932, 0.0))
    assert all(a.close_to(b) for a, b in zip(back.items, tank_mission().items, strict=True))

    # And the plain-text file comes back byte for byte.
    text = tmp_path / "back.waypoints"
    code, output = run_mission_cli(
        start_process, "download", f"udpin:127.0.0.1:{out_port}", str(text)
    )
    assert code == 0, output
    assert text.read_text() == source.read_text()

    assert boat.stop(signal.SIGTERM, TIMEOUT) == 0
    assert "1 uploads; bad frames 0" in boat.output


def test_mission_over_zenoh(start_process, router, tmp_path):
    boat = start_process(
        swarm_command("boat", "--id", "7", "-e", router.endpoint, "--no-shm"),
        ready=r"boat 7 ready .*zenoh fleet/boat/7/mavlink/in",
        timeout=TIMEOUT,
        name="boat 7",
    )
    source = tmp_path / "tank.plan"
    write_mission(source, tank_mission())
    zenoh_flags = ("-e", router.endpoint, "--no-shm")
    code, output = run_mission_cli(start_process, "upload", "zenoh:7", str(source), *zenoh_flags)
    assert code == 0, output
    back = tmp_path / "back.waypoints"
    code, output = run_mission_cli(start_process, "download", "zenoh:7", str(back), *zenoh_flags)
    assert code == 0, output
    assert all(
        a.close_to(b) for a, b in zip(read_mission(back).items, tank_mission().items, strict=True)
    )
    code, output = run_mission_cli(start_process, "clear", "zenoh:7", *zenoh_flags)
    assert code == 0, output
    boat.wait_for_line(r"mission cleared by system 255", TIMEOUT)
    assert boat.stop(signal.SIGINT, TIMEOUT) == 0


def test_no_vehicle_is_a_clear_error(start_process, tmp_path):
    source = tmp_path / "m.waypoints"
    source.write_text(format_wpl(tank_mission()))
    code, output = run_mission_cli(
        start_process,
        "upload",
        f"udpin:127.0.0.1:{pick_free_udp_port()}",
        str(source),
        "--wait",
        "1",
    )
    assert code == 1
    assert "no HEARTBEAT from any vehicle within 1 s" in output
    code, output = run_mission_cli(
        start_process, "upload", "udpin:127.0.0.1:1", str(tmp_path / "missing.plan")
    )
    assert code == 2 and "cannot read mission file" in output
