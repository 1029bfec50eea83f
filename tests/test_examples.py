"""The files in examples/ work: the mission files read alike and a boat accepts them, and the
estimator script runs. Real processes, so the examples cannot rot."""

import subprocess
import sys

import pytest
from support import DEFAULT_TIMEOUT, REPO_ROOT, pick_free_port, pick_free_udp_port, swarm_command

from planner.mission_files import read_mission
from planner.strategy import NAV_LOITER_TIME

EXAMPLES = REPO_ROOT / "examples"
TIMEOUT = 3 * DEFAULT_TIMEOUT  # process start-up on a loaded 2-core machine


def test_the_waypoints_and_the_plan_hold_the_same_drift_mission():
    wpl = read_mission(EXAMPLES / "tank_coherent.waypoints")
    plan = read_mission(EXAMPLES / "tank_coherent.plan")
    assert len(wpl.items) == 3
    assert all(a.close_to(b) for a, b in zip(wpl.items, plan.items, strict=True))
    assert [item.command for item in wpl.items].count(NAV_LOITER_TIME) == 1  # the drift


@pytest.mark.integration
@pytest.mark.parametrize("name", ["tank_coherent.waypoints", "tank_coherent.plan"])
def test_a_boat_accepts_each_mission_file(start_process, name):
    out_port = pick_free_udp_port()
    boat = start_process(
        swarm_command(
            "boat", "--id", "1", "--mavlink", f"udpout:127.0.0.1:{out_port}",
            "-e", f"tcp/127.0.0.1:{pick_free_port()}",  # no router: MAVLink only
        ),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
    )  # fmt: skip
    upload = start_process(
        swarm_command("mission", "upload", f"udpin:127.0.0.1:{out_port}", str(EXAMPLES / name))
    )
    assert upload.wait(TIMEOUT) == 0, upload.output
    boat.wait_for_line(r"mission of 3 items uploaded by system 255", TIMEOUT)


def test_the_estimator_script_finds_both_gyres():
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / "coherent_sets.py"), "--particles", "300", "--steps", "10"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "300 particles, 11 snapshots, t = 0..10"
    sizes = [int(n) for n in lines[2].removeprefix("particles per set: ").split(", ")]
    assert len(sizes) == 3 and sum(sizes) == 300
    left, right, _ = lines[3].rsplit(": ", 1)[1].split(", ")
    assert left != right  # the two gyres are different sets
