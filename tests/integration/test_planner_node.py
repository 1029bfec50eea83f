"""`swarm planner` over zenoh with real boat processes: a boat that dies mid-mission is
marked lost and sent nothing until it returns; then the planner plans again from where
the boat is, uploads, and follows it to the goal."""

import json
import threading
import time

import pytest
from support import swarm_command

from swarm.wire import keys, schemas

pytestmark = pytest.mark.integration

GOAL = (3.8, 2.7)  # along the top wall, with its current
BOAT = ["boat", "--id", "7", "--start", "0.8", "2.7", "0.0", "--moored"]


def start_boat(start_process, router, time_scale: str):
    return start_process(
        swarm_command(*BOAT, "--time-scale", time_scale, "-e", router.endpoint),
        ready="boat 7 ready",
        name="boat 7",
    )


def test_lost_boat_gets_nothing_until_it_returns_then_reaches_the_goal(
    router, start_process, open_client, tmp_path
):
    session = open_client(router.endpoint)
    sent_to_boat: list[float] = []  # arrival times of frames on the boat's inbound key
    statuses: list[schemas.MissionStatus] = []
    lock = threading.Lock()

    def on_inbound(sample):
        with lock:
            sent_to_boat.append(time.monotonic())

    def on_status(sample):
        with lock:
            statuses.append(schemas.MissionStatus.from_bytes(sample.payload))

    session.declare_subscriber(keys.boat_mavlink_in_key("7"), on_inbound)
    session.declare_subscriber(keys.mission_status_key("7"), on_status)

    boat = start_boat(start_process, router, time_scale="1")
    report = tmp_path / "report.json"
    planner = start_process(
        swarm_command(
            "planner",
            "--goal",
            *map(str, GOAL),
            "--boat",
            "7:unaware",
            "--deadline",
            "200",
            "--out",
            str(report),
            "-e",
            router.endpoint,
        ),
        ready="planner ready",
        name="planner",
    )
    planner.wait_for_line(r"boat 7 \(unaware\): unaware mission of 1 items uploaded")
    boat.wait_for_line("mission item|upload of 1 items")  # the boat has it
    boat.kill()
    planner.wait_for_line(r"boat 7 \(unaware\) is gone")
    gone_at = time.monotonic()
    time.sleep(1.5)  # a window in which nothing may be sent to the dead boat
    with lock:
        assert not [t for t in sent_to_boat if t > gone_at + 0.2]
        assert any(s.state == "lost" for s in statuses)

    start_boat(start_process, router, time_scale="10")
    planner.wait_for_line(r"boat 7 \(unaware\): unaware mission of 1 items uploaded", 30)
    planner.wait_for_line(r"boat 7 \(unaware\) reached", 60)
    assert planner.wait(30) == 0
    outcome = json.loads(report.read_text())["boats"]["7"]
    assert outcome["outcome"] == "reached"
    assert outcome["time_s"] > 0 and outcome["motor_on_s"] > 0
    with lock:
        final = [s for s in statuses if s.final]
    assert final and final[-1].state == "reached"


def test_signed_missions_reach_a_boat_with_the_key_and_not_one_without(
    router, start_process, tmp_path
):
    from swarm.wire.signing import write_key_file

    keys_dir = tmp_path / "keys"
    keys_dir.mkdir()
    write_key_file(keys_dir / "7.key")
    write_key_file(tmp_path / "other.key")

    def planner(boat_id: str, report):
        return start_process(
            swarm_command(
                "planner", "--goal", *map(str, GOAL), "--boat", f"{boat_id}:unaware",
                "--deadline", "100", "--signing-keys", str(keys_dir), "--out", str(report),
                "-e", router.endpoint,
            ),
            ready="planner ready",
            name=f"planner {boat_id}",
        )  # fmt: skip

    signed = [*BOAT, "--time-scale", "10", "--signing-key", str(keys_dir / "7.key")]
    boat = start_process(swarm_command(*signed, "-e", router.endpoint), ready="boat 7 ready")
    report = tmp_path / "signed.json"
    first = planner("7", report)
    first.wait_for_line(r"boat 7 \(unaware\) reached", 60)
    assert first.wait(30) == 0
    assert json.loads(report.read_text())["boats"]["7"]["outcome"] == "reached"
    boat.stop()

    # The same boat with another key: the planner takes none of its frames (no telemetry,
    # so no mission), and the boat none of the planner's.
    wrong = [*BOAT, "--time-scale", "10", "--signing-key", str(tmp_path / "other.key")]
    impostor = start_process(swarm_command(*wrong, "-e", router.endpoint), ready="boat 7 ready")
    second = planner("7", tmp_path / "wrong.json")
    second.wait_for_line(r"rejected MAVLink frame \(bad signature", 30)
    second.wait_for_line(r"boat 7 \(unaware\): no telemetry within", 30)
    assert second.stop() == 0
    assert "upload of" not in impostor.output
    outcome = json.loads((tmp_path / "wrong.json").read_text())["boats"]["7"]
    assert outcome["outcome"] == "failed" and outcome["detail"] == "planner stopped"
