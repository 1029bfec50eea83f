"""A third-party ground station, MAVProxy, uploads a QGC WPL 110 mission to `swarm boat`
over MAVLink 2 on loopback UDP and downloads it back.

MAVProxy runs headless as a subprocess (no --map/--console, no DISPLAY, its own HOME and
cwd in tmp_path, --no-state so it writes no logs), driven through its stdin the way
shared/notes/mavlink.md says: wait for "online system N", ``wp load FILE`` (wait for the
MISSION_ACK ... ACCEPTED line), ``wp save OUT`` (wait for "Saved N waypoints"), then end
its input. Waits are on output lines with timeouts, never sleeps.

MAVProxy sends coordinates as int(degrees x 1e7), truncating, and ``wp save`` writes six
decimals (pymavlink's mavwp), so the mission's coordinates are on a 1e-6 degree grid and
are compared within 1e-7 degree.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from support import DEFAULT_TIMEOUT, RunningProcess, pick_free_udp_port, swarm_command

from planner.mission_files import Mission, read_mission, write_mission
from swarm.wire.mavlink import MissionItem

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT  # MAVProxy imports a lot; a loaded 2-core machine is slow
DEGREE_TOLERANCE = 1e-7

pytest.importorskip(
    "MAVProxy", reason="MAVProxy is not installed (it is in the dev extra: pip install -e .[dev])"
)


def around_origin() -> Mission:
    """Waypoints a few metres from the boat's default origin (39.9522, -75.1932), a loiter
    in frame 3 (GLOBAL_RELATIVE_ALT, what MAVProxy sends) and a speed change (frame 2)."""
    return Mission(
        (
            MissionItem(0, 3, 16, (0, 0.15, 0, 0), 39.952209, -75.193176, 0),
            MissionItem(1, 3, 16, (0, 0.15, 0, 0), 39.952218, -75.193165, 0),
            MissionItem(2, 2, 178, (1, 0.12, -1, 0), 0, 0, 0),
            MissionItem(3, 3, 19, (8, 0, 0.2, 0), 39.952213, -75.193151, 0),
        )
    )


class GroundStation(RunningProcess):
    """A RunningProcess whose stdin is a pipe, for typing MAVProxy commands."""

    def __init__(self, argv: list[str], *, env: dict[str, str], cwd: Path):
        super().__init__(argv, env=env, cwd=cwd, name="mavproxy", stdin=subprocess.PIPE)

    def type(self, command: str) -> None:
        assert self.popen.stdin is not None
        self.popen.stdin.write(command + "\n")
        self.popen.stdin.flush()

    def close_input(self) -> None:
        """End of input: MAVProxy stops (its ``exit`` is refused unless ``requireexit``)."""
        assert self.popen.stdin is not None
        self.popen.stdin.close()


@pytest.fixture
def mavproxy(tmp_path) -> Iterator[Callable[..., GroundStation]]:
    """``mavproxy(master, modules="wp", passphrase=None) -> GroundStation``, headless (with
    the passphrase, if any, in its signing.keys for that link); killed at teardown."""
    started: list[GroundStation] = []
    home = tmp_path / "mavproxy-home"
    home.mkdir()

    def start(master: str, modules: str = "wp", passphrase: str | None = None) -> GroundStation:
        if passphrase is not None:  # signing.keys: "HOST:PORT PASSPHRASE", read at link open
            (home / ".mavproxy").mkdir(exist_ok=True)
            host_port = master.split(":", 1)[1]
            (home / ".mavproxy" / "signing.keys").write_text(f"{host_port} {passphrase}\n")
        # Headless: no display to find, its settings and logs under the test's own home.
        env = {
            "DISPLAY": "",
            "WAYLAND_DISPLAY": "",
            "HOME": str(home),
            "MPLBACKEND": "Agg",
            "QT_QPA_PLATFORM": "offscreen",
        }
        argv = [
            sys.executable,
            "-m",
            "MAVProxy.mavproxy",
            f"--master={master}",
            "--no-state",
            f"--default-modules={modules}",
        ]
        process = GroundStation(argv, env=env, cwd=home)
        started.append(process)
        return process

    yield start
    for process in started:
        if process.returncode is None:
            process.popen.kill()
            process.popen.wait()


def assert_same_items(got: Mission, want: Mission) -> None:
    assert len(got) == len(want), f"{len(got)} items back, {len(want)} sent"
    for a, b in zip(got.items, want.items, strict=True):
        assert (a.seq, a.frame, a.command, a.current, a.autocontinue) == (
            b.seq, b.frame, b.command, b.current, b.autocontinue,
        ), (a, b)  # fmt: skip
        assert a.params == pytest.approx(b.params, abs=1e-6, nan_ok=True), (a, b)
        assert abs(a.x - b.x) <= DEGREE_TOLERANCE and abs(a.y - b.y) <= DEGREE_TOLERANCE, (a, b)
        assert math.isclose(a.z, b.z, abs_tol=1e-6), (a, b)


def upload_and_download(ground: GroundStation, boat: RunningProcess, directory: Path) -> Mission:
    """``wp load`` of around_origin() (up.waypoints) through MAVProxy, then ``wp save``
    (back.waypoints): the mission read back."""
    source = directory / "up.waypoints"
    write_mission(source, around_origin())
    ground.type(f"wp load {source}")
    ground.wait_for_line(r"MISSION_ACK.*ACCEPTED", TIMEOUT)
    boat.wait_for_line(r"mission of 4 items uploaded by system 255", TIMEOUT)
    back = directory / "back.waypoints"
    ground.type(f"wp save {back}")
    ground.wait_for_line(r"Saved 4 waypoints", TIMEOUT)
    return read_mission(back)


def test_mavproxy_uploads_and_downloads_a_mission(start_process, mavproxy, tmp_path):
    port = pick_free_udp_port()
    # MAVProxy listens first (udpin), so no heartbeat of the boat's is lost before it binds.
    ground = mavproxy(f"udpin:127.0.0.1:{port}")
    ground.wait_for_line(r"Waiting for heartbeat", TIMEOUT)
    boat = start_process(
        swarm_command("boat", "--id", "1", "--mavlink", f"udpout:127.0.0.1:{port}", "--no-zenoh"),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )
    ground.wait_for_line(r"online system 1\b", TIMEOUT)

    assert_same_items(upload_and_download(ground, boat, tmp_path), around_origin())

    ground.close_input()
    code = ground.wait(TIMEOUT)  # MAVProxy exits 1 even on success: its code says nothing
    assert code in (0, 1), ground.output
    assert boat.stop(signal.SIGINT, TIMEOUT) == 0
    assert "1 uploads; bad frames 0" in boat.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "back.waypoints",
        "mavproxy-home",
        "up.waypoints",
    ]
