"""A real `swarm boat` (signed) and the ground station (planner.ground) over loopback
UDP with 30% of the messages dropped each way by LossyLink (tests/support) on the ground
side: a mission goes up and comes back whole, and signing holds (re-sent frames are
fresh frames, never taken for replays). The ground station waits 0.15 s per answer
(loopback answers in milliseconds) with generous retries, so the test stays short."""

from __future__ import annotations

import logging
import signal
import time

import numpy as np
import pytest
from support import DEFAULT_TIMEOUT, pick_free_udp_port, swarm_command
from support.lossy_link import LossyLink

from planner import ground
from planner.links import MavutilLink
from swarm.wire import signing
from swarm.wire.mavlink import MissionItem

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT
LOSS = 0.3
ANSWER_TIMEOUT = 0.15
RETRIES = 60

log = logging.getLogger(__name__)


def mission(n: int = 8) -> list[MissionItem]:
    return [
        MissionItem(i, 3, 16, (0, 0.15, 0, 0), round(39.95221 + 1e-6 * i, 7), -75.19317, 0)
        for i in range(n)
    ]


def test_a_signed_mission_survives_30_percent_loss_over_udp(start_process, tmp_path):
    key_file = tmp_path / "boat.key"
    key = signing.write_key_file(key_file)
    port = pick_free_udp_port()
    link = LossyLink(
        MavutilLink(f"udpin:127.0.0.1:{port}", signing_key=key),
        np.random.default_rng(2024),
        send_loss=LOSS,
        receive_loss=LOSS,
    )
    boat = start_process(
        swarm_command(
            "boat", "--id", "1", "--no-zenoh", "--signing-key", str(key_file),
            "--mavlink", f"udpout:127.0.0.1:{port}",
        ),
        ready=r"boat 1 ready",
        timeout=TIMEOUT,
        name="boat 1",
    )  # fmt: skip
    try:
        # Straight to the transfer (finding the vehicle is not what is tested here): the
        # first MISSION_COUNT may go nowhere until the boat has been heard, like a loss.
        station = ground.GroundStation(
            link, target_system=1, timeout=ANSWER_TIMEOUT, retries=RETRIES
        )
        items = mission()
        started = time.monotonic()
        assert station.upload(items) == len(items)
        up = time.monotonic() - started
        started = time.monotonic()
        got = station.download()
        down = time.monotonic() - started
    finally:
        link.close()
    assert all(a.close_to(b) for a, b in zip(got, items, strict=True)) and len(got) == len(items)
    assert link.dropped_sent > 0 and link.dropped_received > 0
    assert link.rejections == {}  # every frame from the boat was signed with the key
    log.info(
        "%d items at %.0f%% loss each way over UDP: upload %.2f s, download %.2f s "
        "(%d sent and %d received messages dropped)",
        len(items), 100 * LOSS, up, down, link.dropped_sent, link.dropped_received,
    )  # fmt: skip
    bound = (len(items) + 1) * (RETRIES + 1) * ANSWER_TIMEOUT
    assert up < bound and down < bound
    assert boat.stop(signal.SIGINT, TIMEOUT) == 0
    assert "1 uploads; bad frames 0; rejected {" in boat.output
    final = boat.output.rsplit("rejected ", 1)[-1]
    assert "replayed" not in final and "signature" not in final, final
