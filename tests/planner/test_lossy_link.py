"""Mission upload and download over a link that drops 30% of the messages each way.

The ground station (planner.ground.GroundStation, with its default timeouts and retries)
talks to the vehicle (robots.mavlink_vehicle, its defaults) through real MAVLink 2 bytes
on a simulated clock: ``Wire`` carries frames with a latency and runs the vehicle (its
timers every 50 ms, its telemetry too) whenever the ground station waits. Loss is
injected by the test transports: ``LossyLink`` (tests/support) around the ground's link
drops what the ground sends, ``LossyVehicle`` around the vehicle drops what the vehicle
sends, each with probability 0.3 from a seeded numpy Generator.

Each seeded trial must end, within the bound the protocol promises ((n + 1) steps of
at most (retries + 1) timeouts), either done or with MissionTimeout; the boat's mission
must be, at every instant, the complete old one or the complete new one. The summary
(completion rate, mean and worst simulated time) is logged; see it with

    .venv/bin/python -m pytest tests/planner/test_lossy_link.py -o log_cli=true \\
        --log-cli-level=INFO -k "trials or old_retries"
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from support.lossy_link import LossyLink

from planner import ground
from robots.boat import BoatState
from robots.mavlink_vehicle import MavlinkVehicle, VehicleConfig
from swarm.wire.links import Codec
from swarm.wire.mavlink import Message, MissionItem, mavlink

log = logging.getLogger(__name__)

LOSS = 0.3
TRIALS = 50
LATENCY = 0.02  # s, one way
VEHICLE_PERIOD = 0.05  # s between the vehicle's timer runs (the boat node polls as often)


class SimClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class LossyVehicle:
    """The vehicle with its inbound and outbound messages dropped at random; it also
    checks, after everything the vehicle does, that its mission is whole (``old`` or a
    complete ``new``)."""

    def __init__(
        self,
        vehicle: MavlinkVehicle,
        rng: np.random.Generator,
        *,
        inbound_loss: float = 0.0,
        outbound_loss: float = 0.0,
    ):
        self.vehicle, self.rng = vehicle, rng
        self.inbound_loss, self.outbound_loss = inbound_loss, outbound_loss
        self.dropped = 0
        self.old = vehicle.mission
        self.new: tuple[MissionItem, ...] | None = None
        self.partial_seen = 0
        self._checked: tuple[MissionItem, ...] | None = None

    def _keep(self, probability: float) -> bool:
        if self.rng.random() < probability:
            self.dropped += 1
            return False
        return True

    def _out(self, outbound) -> list[Message]:
        self._check()
        return [o.message for o in outbound if self._keep(self.outbound_loss)]

    def _check(self) -> None:
        mission = self.vehicle.mission
        if mission is self.old or mission is self._checked:
            return
        self._checked = mission
        whole = self.new is not None and len(mission) == len(self.new)
        if not (whole and all(a.close_to(b) for a, b in zip(mission, self.new, strict=True))):
            self.partial_seen += 1

    def handle(self, msg: Message, now: float) -> list[Message]:
        if not self._keep(self.inbound_loss):
            return []
        return self._out(self.vehicle.handle(msg, now, "radio"))

    def run_timers(self, now: float, state: BoatState) -> list[Message]:
        _, telemetry = self.vehicle.update(now, state)
        return self._out([*self.vehicle.poll(now), *telemetry])


@dataclass(order=True)
class _Frame:
    due: float
    order: int
    to_vehicle: bool = field(compare=False)
    data: bytes = field(compare=False)


class Wire:
    """A ground-side Link to a simulated vehicle: frames as bytes, a one-way latency, the
    vehicle run on a simulated clock while the ground station waits in ``receive``."""

    def __init__(self, boat: LossyVehicle, clock: SimClock, latency: float = LATENCY):
        self.boat, self.clock, self.latency = boat, clock, latency
        self.ids = (255, 190)
        self.ground_codec, self.ground_decoder = Codec(*self.ids), Codec(*self.ids)
        vehicle_ids = (boat.vehicle.config.system_id, boat.vehicle.config.component_id)
        self.vehicle_codec, self.vehicle_decoder = Codec(*vehicle_ids), Codec(*vehicle_ids)
        self.state = BoatState(1.0, 1.0)
        self._queue: list[_Frame] = []
        self._order = itertools.count()
        self._next_timers = 0.0
        self._inbox: list[Message] = []

    def _post(self, data: bytes, to_vehicle: bool) -> None:
        frame = _Frame(self.clock.now + self.latency, next(self._order), to_vehicle, data)
        heapq.heappush(self._queue, frame)

    def _from_vehicle(self, messages: list[Message]) -> None:
        for msg in messages:
            self._post(self.vehicle_codec.encode(msg), to_vehicle=False)

    def send(self, msg: Message) -> None:
        self._post(self.ground_codec.encode(msg), to_vehicle=True)

    def receive(self, timeout: float) -> Message | None:
        end = self.clock.now + max(timeout, 0.0)
        while not self._inbox:
            due = self._queue[0].due if self._queue else math.inf
            if min(due, self._next_timers) > end:
                self.clock.now = end
                return None
            if due <= self._next_timers:
                frame = heapq.heappop(self._queue)
                self.clock.now = max(self.clock.now, frame.due)
                if frame.to_vehicle:
                    for msg in self.vehicle_decoder.decode(frame.data):
                        self._from_vehicle(self.boat.handle(msg, self.clock.now))
                else:
                    self._inbox.extend(self.ground_decoder.decode(frame.data))
            else:
                self.clock.now = max(self.clock.now, self._next_timers)
                self._next_timers += VEHICLE_PERIOD
                self._from_vehicle(self.boat.run_timers(self.clock.now, self.state))
        return self._inbox.pop(0)

    def run_until(self, when: float) -> None:
        """Let the vehicle run (the ground station silent) until ``when``."""
        while self.clock.now < when:
            self.receive(when - self.clock.now)

    def close(self) -> None:
        pass


def realistic_mission(n: int = 16) -> list[MissionItem]:
    """What the planner sends a boat: a speed, waypoints in frame 3, drift legs."""
    lat, lon = 39.9522, -75.1932
    items = [MissionItem(0, 2, mavlink.MAV_CMD_DO_CHANGE_SPEED, (1, 0.12, -1, 0))]
    for i in range(1, n):
        command = mavlink.MAV_CMD_NAV_LOITER_TIME if i % 3 == 0 else mavlink.MAV_CMD_NAV_WAYPOINT
        params = (6.0, 0, 0.2, 0) if i % 3 == 0 else (0, 0.15, 0, 0)
        x, y = lat + 1.3e-6 * i, lon + 2.1e-6 * (i % 5)
        items.append(MissionItem(i, 3, command, params, round(x, 7), round(y, 7), 0))
    return items


def old_mission() -> tuple[MissionItem, ...]:
    return tuple(MissionItem(i, 1, 16, (0, 0, 0, 0), 0.5, 0.5 + 0.5 * i) for i in range(5))


def bound(n_items: int, timeout: float, retries: int) -> float:
    """The longest an upload or download of n items may take: n + 1 steps, each given up
    after retries + 1 timeouts, plus the wire's round trip and a vehicle period."""
    return (n_items + 1) * (retries + 1) * timeout + 2 * LATENCY + VEHICLE_PERIOD


@dataclass
class Trial:
    ok: bool
    seconds: float
    error: str = ""


def lossy_setup(seed: int, loss: float = LOSS, **station):
    rng = np.random.default_rng(seed)
    clock = SimClock()
    vehicle = MavlinkVehicle(VehicleConfig())
    vehicle.runner.load(old_mission())
    boat = LossyVehicle(vehicle, rng, outbound_loss=loss)
    wire = Wire(boat, clock)
    link = LossyLink(wire, rng, send_loss=loss)
    station = ground.GroundStation(link, target_system=1, clock=clock, **station)
    return clock, boat, wire, link, station


def upload_trial(seed: int, items: list[MissionItem], loss: float = LOSS, **station) -> Trial:
    clock, boat, wire, _, gcs = lossy_setup(seed, loss, **station)
    boat.new = tuple(items)
    try:
        gcs.upload(items)
        trial = Trial(True, clock.now)
    except ground.MissionTimeout as exc:
        trial = Trial(False, clock.now, str(exc))
    # Whatever the ground side thought, the vehicle ends its side too: let it run out.
    vehicle = boat.vehicle
    patience = (vehicle.config.max_retries + 2) * vehicle.config.item_timeout
    end = clock.now + patience
    while vehicle.uploading and clock.now < end:
        wire.run_until(clock.now + vehicle.config.item_timeout)
    assert not vehicle.uploading, f"seed {seed}: the vehicle is still uploading"
    assert boat.partial_seen == 0, f"seed {seed}: a partial mission was on the boat"
    final = vehicle.mission
    if trial.ok:
        assert len(final) == len(items) and all(
            a.close_to(b) for a, b in zip(final, items, strict=True)
        ), f"seed {seed}: the upload succeeded but the boat has another mission"
    else:
        assert final is boat.old or len(final) == len(items), f"seed {seed}: {trial.error}"
    return trial


def download_trial(seed: int, items: list[MissionItem], loss: float = LOSS, **station) -> Trial:
    clock, boat, _, _, gcs = lossy_setup(seed, loss, **station)
    boat.vehicle.runner.load(tuple(items))
    boat.old = boat.vehicle.mission
    try:
        got = gcs.download()
    except ground.MissionTimeout as exc:
        return Trial(False, clock.now, str(exc))
    assert len(got) == len(items) and all(a.close_to(b) for a, b in zip(got, items, strict=True))
    return Trial(True, clock.now)


def summary(name: str, trials: list[Trial]) -> str:
    times = [t.seconds for t in trials if t.ok]
    done = len(times)
    return (
        f"{name}: {done}/{len(trials)} completed at {LOSS:.0%} loss each way; "
        f"mean {np.mean(times):.1f} s, worst {max(times):.1f} s (simulated)"
    )


@pytest.mark.parametrize("kind", ["upload", "download"])
def test_trials_at_30_percent_loss_complete_within_the_bound(kind):
    items = realistic_mission(16)
    run = upload_trial if kind == "upload" else download_trial
    trials = [run(seed, items) for seed in range(TRIALS)]
    limit = bound(len(items), ground.DEFAULT_TIMEOUT, ground.DEFAULT_RETRIES)
    for seed, trial in enumerate(trials):
        assert trial.seconds <= limit, f"seed {seed}: {trial.seconds:.1f} s > {limit:.1f} s"
        if not trial.ok:
            assert trial.error.startswith(f"{kind}: no "), trial.error
    log.info("%s (bound %.0f s)", summary(kind, trials), limit)
    completed = sum(t.ok for t in trials)
    assert completed >= 0.96 * TRIALS, summary(kind, trials)


def test_the_old_retries_failed_too_often():
    """The defaults before this test existed (5 retries of 1.5 s) lost downloads at 30%:
    the reason DEFAULT_RETRIES is 15."""
    items = realistic_mission(16)
    trials = [download_trial(seed, items, timeout=1.5, retries=5) for seed in range(TRIALS)]
    log.info("with 5 retries of 1.5 s: %s", summary("download", trials))
    assert sum(not t.ok for t in trials) >= 0.1 * TRIALS, summary("download", trials)


def test_heavy_loss_fails_cleanly_and_leaves_a_whole_mission():
    """At 70% loss with few retries most uploads fail: each with MissionTimeout, within
    the bound, and the boat keeps a whole mission (checked inside upload_trial)."""
    items = realistic_mission(12)
    options = {"timeout": 0.5, "retries": 3}
    trials = [upload_trial(seed, items, loss=0.7, **options) for seed in range(15)]
    failed = [t for t in trials if not t.ok]
    assert len(failed) >= 10
    limit = bound(len(items), **options)
    assert all(t.seconds <= limit for t in trials)
    assert all(
        t.error.startswith("upload: no ") or "gave the upload up" in t.error for t in failed
    ), [t.error for t in failed]


def test_a_silent_vehicle_times_out_after_one_step_and_a_deaf_one_drops_the_upload():
    items = realistic_mission(10)
    options = {"timeout": 0.4, "retries": 4}
    # Nothing gets through either way: the first step's budget, then MissionTimeout.
    trial = upload_trial(0, items, loss=1.0, **options)
    assert not trial.ok and trial.seconds <= bound(0, **options)
    assert trial.error == (
        "upload: no MISSION_REQUEST_INT for item 0 from system 1 after 5 tries (0.4 s each)"
    )
    # The vehicle hears the ground but is never heard: the ground gives up and its
    # MISSION_ACK CANCELLED makes the vehicle drop the partial upload at once.
    clock, boat, wire, link, gcs = lossy_setup(1, 0.0, **options)
    boat.outbound_loss = 1.0
    with pytest.raises(ground.MissionTimeout, match="item 0"):
        gcs.upload(items)
    wire.run_until(clock.now + 2 * LATENCY)
    vehicle = boat.vehicle
    assert not vehicle.uploading and vehicle.mission is boat.old
    assert "upload timeout" not in vehicle.rejections.counts  # not its own timeout
    assert link.dropped_sent == 0 and boat.dropped > 0


def test_a_lost_final_ack_leaves_the_new_mission_and_says_so():
    items = realistic_mission(4)
    _, boat, _, _, gcs = lossy_setup(2, 0.0, timeout=0.3, retries=2)
    boat.new = tuple(items)
    real = boat.handle

    def drop_acks(msg, now):
        replies = real(msg, now)
        return [m for m in replies if m.get_type() != "MISSION_ACK"]

    boat.handle = drop_acks
    with pytest.raises(ground.MissionTimeout) as info:
        gcs.upload(items)
    assert "no MISSION_ACK" in str(info.value)
    assert "the vehicle may hold the new mission all the same: download it" in str(info.value)
    assert len(boat.vehicle.mission) == 4 and boat.partial_seen == 0


def test_lossy_link_drops_at_its_rates():
    class Echo:
        def __init__(self):
            self.got = []

        def send(self, msg):
            self.got.append(msg)

        def receive(self, timeout):
            return self.got.pop(0) if self.got else None

        def close(self):
            pass

    echo = Echo()
    link = LossyLink(echo, np.random.default_rng(5), send_loss=0.3, receive_loss=0.5)
    msg = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    for _ in range(2000):
        link.send(msg)
        link.receive(0.0)
    assert link.dropped_sent == pytest.approx(600, abs=70)
    assert link.dropped_received == pytest.approx(0.5 * link.sent, abs=70)
    with pytest.raises(ValueError, match="send_loss must be a probability"):
        LossyLink(echo, np.random.default_rng(0), send_loss=1.5)
