"""The boat's autopilot as MAVLink sees it: a state machine from messages to messages.

Nothing here touches a socket or zenoh: ``MavlinkVehicle.handle(msg, now, link)`` takes one
decoded pymavlink message and returns what to send back, ``poll(now)`` runs the protocol's
timers, and ``update(now, state)`` runs the mission (robots.mission_runner) on the boat's
state and returns the motor command plus the periodic telemetry. The process
(robots.boat_node) only moves bytes. Each reply is an ``Outbound(message, link)``: ``link``
is the opaque name of the link the request came in on (replies go back there), None for
telemetry sent on every link. The protocol, signing and telemetry: docs/vehicle.md.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import ClassVar

from robots.boat import BoatState, Command
from robots.mission_runner import MissionRunner, Phase, RunnerConfig, check_item
from swarm.wire.mavlink import Message, MissionItem, addressed_to, mavlink, mission_result_name
from swarm.wire.rejects import RejectCounter
from swarm.wire.signing import SigningKey, Verifier

log = logging.getLogger(__name__)

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
ALL_TYPES = mavlink.MAV_MISSION_TYPE_ALL


@dataclass(frozen=True)
class Outbound:
    """A message to send: on ``link`` (the one a request came in on), or on every link."""

    message: Message
    link: Hashable | None = None


@dataclass(frozen=True, kw_only=True)
class VehicleConfig(RunnerConfig):
    """Identity and protocol timing of the vehicle, and how it runs its missions."""

    system_id: int = 1
    component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    item_timeout: float = 1.0
    """Seconds before an upload item is requested again."""
    max_retries: int = 15
    """Re-requests of one item before the upload is given up."""
    max_items: int = 1000
    heartbeat_period: float = 1.0
    mission_current_period: float = 1.0
    position_period: float = 0.25
    ack_memory: float = 60.0
    """Seconds after an upload during which a repeat of its last item gets the ACK again
    (longer than the ground side's whole budget for that ACK: 16 tries of 1 s)."""
    download_memory: float = 60.0
    signing_key: SigningKey | None = field(default=None, repr=False)
    """With a key, only MAVLink 2 frames signed with it are obeyed (swarm.wire.signing);
    None (the default) accepts every frame, as before."""

    POSITIVE_FIELDS: ClassVar[tuple[str, ...]] = (
        *RunnerConfig.POSITIVE_FIELDS,
        "item_timeout",
        "heartbeat_period",
        "mission_current_period",
        "position_period",
        "ack_memory",
        "download_memory",
    )

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
                raise ValueError(f"{name} must be an integer in [1, 255], got {value!r}")
        super().__post_init__()
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"max_retries must be a non-negative integer, got {self.max_retries}")
        if not isinstance(self.max_items, int) or not 1 <= self.max_items <= 65535:
            raise ValueError(f"max_items must be an integer in [1, 65535], got {self.max_items}")
        if self.signing_key is not None and not isinstance(self.signing_key, SigningKey):
            raise TypeError(f"signing_key must be a SigningKey, got {self.signing_key!r}")


@dataclass
class _Upload:
    """An upload under way: who sends it, on which link, and what has come so far."""

    partner: tuple[int, int]
    link: Hashable | None
    count: int
    started: float
    deadline: float
    items: list[MissionItem] = field(default_factory=list)
    retries: int = 0
    heard: float = -math.inf  # the last item (new or repeated) from the partner

    def __post_init__(self) -> None:
        self.heard = max(self.heard, self.started)


@dataclass
class _Snapshot:
    """The mission as it was when a ground station asked for the list (its download)."""

    mission: tuple[MissionItem, ...]
    taken: float


class _Every:
    """Due once per ``period`` s of ``now``; missed periods are skipped, not bunched."""

    def __init__(self, period: float):
        self.period = period
        self.next: float | None = None

    def due(self, now: float) -> bool:
        if self.next is None or now >= self.next:
            if self.next is None or now - self.next > self.period:
                self.next = now + self.period
            else:
                self.next += self.period
            return True
        return False


class MavlinkVehicle:
    """The vehicle side of MAVLink for one boat (docs/vehicle.md).

    ``now`` is any monotonic clock in seconds (the node passes time.monotonic()); the
    mission itself runs on the boat's simulated time (``BoatState.t``).
    """

    def __init__(self, config: VehicleConfig | None = None, *, boot_time: float = 0.0):
        self.config = config if config is not None else VehicleConfig()
        self.boot_time = boot_time
        self.runner = MissionRunner(self.config)
        self.rejections = RejectCounter(log, "rejected MAVLink message")
        self.uploads_completed = 0
        self._upload: _Upload | None = None
        self._completed: tuple[tuple[int, int], int, float] | None = None  # partner, count, t
        self._snapshots: dict[tuple[int, int], _Snapshot] = {}
        self._heartbeat = _Every(self.config.heartbeat_period)
        self._mission_current = _Every(self.config.mission_current_period)
        self._position = _Every(self.config.position_period)
        self._announce_current = False
        self.verifier: Verifier | None = None
        if self.config.signing_key is not None:
            self.verifier = Verifier(self.config.signing_key)

    # ----------------------------------------------------------------------------------
    # State.

    @property
    def mission(self) -> tuple[MissionItem, ...]:
        """The mission held and run (never a partial upload)."""
        return self.runner.mission

    @property
    def current(self) -> int:
        return self.runner.current

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # ----------------------------------------------------------------------------------
    # Incoming.

    def handle(self, msg: Message, now: float, link: Hashable | None = None) -> list[Outbound]:
        """React to one decoded message that came in on ``link``: ``admit`` it, then
        ``handle_admitted``."""
        return self.handle_admitted(msg, now, link) if self.admit(msg) else []

    def admit(self, msg: Message) -> bool:
        """Whether ``msg`` is to be obeyed: always without a signing key; with one, only if
        its frame is signed with it and is no replay (else it is counted in ``rejections``
        under the reason, swarm.wire.signing.REASONS). A link hands its session to the
        sender of an admitted message only (robots.boat_links)."""
        if self.verifier is None:
            return True
        try:
            reason = self.verifier.check(msg)
        except Exception as exc:  # a message without its frame: it cannot be checked
            reason = f"unverifiable ({exc.__class__.__name__})"
        if reason is not None:
            self.rejections.reject(
                reason, f"{msg.get_type()} from {msg.get_srcSystem()}/{msg.get_srcComponent()}"
            )
            return False
        return True

    def handle_admitted(
        self, msg: Message, now: float, link: Hashable | None = None
    ) -> list[Outbound]:
        """React to a message ``admit`` has let through (it is not checked again)."""
        kind = msg.get_type()
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return []
        if not self._for_me(msg):
            return []
        try:
            return handler(self, msg, now, link)
        except Exception as exc:  # a message no check foresaw must not stop the boat
            log.debug("handling %s failed", kind, exc_info=True)
            self.rejections.reject("error", f"{kind}: {exc!r}")
            return []

    def _for_me(self, msg: Message) -> bool:
        return addressed_to(msg, self.config.system_id, self.config.component_id)

    @staticmethod
    def _partner(msg: Message) -> tuple[int, int]:
        return (msg.get_srcSystem(), msg.get_srcComponent())

    def _ack(
        self, partner: tuple[int, int], link: Hashable | None, result: int, mission_type: int
    ) -> Outbound:
        return Outbound(
            mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, mission_type),
            link,
        )

    def _request(self, upload: _Upload) -> Outbound:
        seq = len(upload.items)
        return Outbound(
            mavlink.MAVLink_mission_request_int_message(
                upload.partner[0], upload.partner[1], seq, MISSION
            ),
            upload.link,
        )

    def _on_count(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type != MISSION:
            self.rejections.reject("mission type", f"upload of mission type {mission_type}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if self._upload is not None and self._upload.partner != partner:
            self.rejections.reject(
                "busy", f"upload from {partner} during one from {self._upload.partner}"
            )
            return [self._ack(partner, link, mavlink.MAV_MISSION_DENIED, MISSION)]
        if self._upload is not None:
            log.info("upload restarted by %s with %d items", partner, msg.count)
        self._upload = None
        if msg.count > self.config.max_items:
            self.rejections.reject("no space", f"{msg.count} items > {self.config.max_items}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_NO_SPACE, MISSION)]
        if msg.count == 0:
            self._commit((), partner, now)
            return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, MISSION)]
        self._upload = _Upload(partner, link, msg.count, now, now + self.config.item_timeout)
        log.info("upload of %d items from system %d started", msg.count, partner[0])
        return [self._request(self._upload)]

    def _on_item(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        if getattr(msg, "mission_type", MISSION) != MISSION:
            self.rejections.reject("mission type", f"item of mission type {msg.mission_type}")
            return []
        upload = self._upload
        if upload is None or upload.partner != partner:
            done = self._completed
            if (
                done is not None
                and done[0] == partner
                and msg.seq == done[1] - 1
                and now - done[2] <= self.config.ack_memory
            ):
                # Our final ACK was lost and the ground station sent its last item again.
                return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, MISSION)]
            self.rejections.reject("unexpected item", f"item {msg.seq} outside an upload")
            return []
        expected = len(upload.items)
        if msg.seq != expected:
            why = "repeated item" if msg.seq < expected else "out-of-sequence item"
            self.rejections.reject(why, f"item {msg.seq} while expecting {expected}")
            upload.deadline = now + self.config.item_timeout
            upload.heard = now
            return [self._request(upload)]
        try:
            item = MissionItem.from_message(msg)
        except ValueError as exc:
            result = mavlink.MAV_MISSION_INVALID
            reason = str(exc)
        else:
            result = check_item(item)
            reason = mission_result_name(result)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self.rejections.reject("invalid item", f"item {msg.seq}: {reason}")
            self._upload = None
            log.warning(
                "upload from system %d refused at item %d (%s); the old mission stays",
                partner[0],
                msg.seq,
                reason,
            )
            return [self._ack(partner, link, result, MISSION)]
        upload.items.append(item)
        upload.retries = 0
        upload.deadline = now + self.config.item_timeout
        upload.heard = now
        if len(upload.items) < upload.count:
            return [self._request(upload)]
        self._upload = None
        self._commit(tuple(upload.items), partner, now)
        log.info(
            "mission of %d items uploaded by system %d in %.2f s",
            upload.count,
            partner[0],
            now - upload.started,
        )
        return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, MISSION)]

    def _commit(self, items: tuple[MissionItem, ...], partner: tuple[int, int], now: float) -> None:
        self.runner.load(items)
        self._completed = (partner, len(items), now)
        self.uploads_completed += 1
        self._announce_current = True

    def _on_request_list(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        count = 0
        if mission_type == MISSION:
            self._snapshots[partner] = _Snapshot(self.mission, now)
            count = len(self.mission)
        self._forget_snapshots(now)
        return [
            Outbound(
                mavlink.MAVLink_mission_count_message(partner[0], partner[1], count, mission_type),
                link,
            )
        ]

    def _forget_snapshots(self, now: float) -> None:
        for partner, snapshot in list(self._snapshots.items()):
            if now - snapshot.taken > self.config.download_memory:
                del self._snapshots[partner]

    def _on_request(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type != MISSION:
            self.rejections.reject("mission type", f"request of mission type {mission_type}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        snapshot = self._snapshots.get(partner)
        mission = snapshot.mission if snapshot is not None else self.mission
        if not 0 <= msg.seq < len(mission):
            self.rejections.reject("bad request", f"item {msg.seq} of {len(mission)}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_INVALID_SEQUENCE, MISSION)]
        item = mission[msg.seq]
        if msg.get_type() == "MISSION_REQUEST_INT":
            reply = item.to_message_int(partner[0], partner[1])
        else:
            reply = item.to_message_float(partner[0], partner[1])
        return [Outbound(reply, link)]

    def _on_ack(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        upload = self._upload
        if upload is not None and upload.partner == partner:
            log.warning(
                "upload cancelled by system %d (%s); the old mission stays",
                partner[0],
                mission_result_name(msg.type),
            )
            self._upload = None
        else:
            self._snapshots.pop(partner, None)  # the end of a download
        return []

    def _on_clear_all(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type in (MISSION, ALL_TYPES):
            if self._upload is not None:
                log.info(
                    "upload from system %d abandoned: mission cleared", self._upload.partner[0]
                )
                self._upload = None
            self.runner.load(())
            self._completed = None
            self._announce_current = True
            log.info("mission cleared by system %d", partner[0])
        return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, mission_type)]

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.mission):
            return False
        self.runner.jump(seq)
        self._announce_current = True
        log.info("current mission item set to %d", seq)
        return True

    def _on_set_current(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        if self._set_current(msg.seq):
            return [Outbound(self._mission_current_message(), None)]
        self.rejections.reject("bad set current", f"seq {msg.seq} of {len(self.mission)}")
        text = f"set current {msg.seq}: mission has {len(self.mission)} items"
        return [
            Outbound(
                mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_ERROR, text.encode()),
                link,
            ),
            Outbound(self._mission_current_message(), link),
        ]

    def _on_command(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if msg.command in (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_MISSION_START):
            seq = msg.param1
            if msg.command == mavlink.MAV_CMD_MISSION_START and not seq:
                seq = 0
            ok = math.isfinite(seq) and seq == int(seq) and self._set_current(int(seq))
            result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
        ack = mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, partner[0], partner[1])
        return [Outbound(ack, link)]

    _HANDLERS: ClassVar[dict[str, Callable[..., list[Outbound]]]] = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_ACK": _on_ack,
        "MISSION_CLEAR_ALL": _on_clear_all,
        "MISSION_SET_CURRENT": _on_set_current,
        "COMMAND_LONG": _on_command,
    }

    # ----------------------------------------------------------------------------------
    # Timers.

    def poll(self, now: float) -> list[Outbound]:
        """Re-request an unanswered upload item, or give the upload up: after max_retries
        re-requests, or after (max_retries + 1) * item_timeout s without any item from the
        ground station (however few times ``poll`` ran meanwhile, e.g. after a stall)."""
        upload = self._upload
        if upload is None:
            return []
        patience = (self.config.max_retries + 1) * self.config.item_timeout
        silent_too_long = now - upload.heard >= patience
        if now < upload.deadline and not silent_too_long:
            return []
        seq = len(upload.items)
        if upload.retries >= self.config.max_retries or silent_too_long:
            self._upload = None
            self.rejections.reject(
                "upload timeout",
                f"no item {seq} from system {upload.partner[0]} after "
                f"{upload.retries + 1} requests and {now - upload.heard:.1f} s",
            )
            log.warning(
                "upload from system %d given up at item %d of %d; the old mission stays",
                upload.partner[0],
                seq,
                upload.count,
            )
            return [
                self._ack(
                    upload.partner, upload.link, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION
                )
            ]
        upload.retries += 1
        upload.deadline = now + self.config.item_timeout
        log.debug("re-requesting item %d (retry %d)", seq, upload.retries)
        return [self._request(upload)]

    # ----------------------------------------------------------------------------------
    # Running and reporting.

    def time_boot_ms(self, now: float) -> int:
        """MAVLink's time_boot_ms at monotonic time ``now`` (wraps at 2^32)."""
        return max(0, int((now - self.boot_time) * 1000)) & 0xFFFFFFFF

    def _mission_current_message(self) -> Message:
        return mavlink.MAVLink_mission_current_message(
            self.runner.current, len(self.mission), self.runner.mission_state, 0
        )

    def heartbeat(self) -> Message:
        running = self.runner.motors_on
        base_mode = mavlink.MAV_MODE_FLAG_AUTO_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if running else 0
        )
        status = mavlink.MAV_STATE_ACTIVE if running else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_GENERIC, base_mode, 0, status, 3
        )

    def home_position(self) -> Message:
        origin = self.config.origin
        return mavlink.MAVLink_home_position_message(
            round(origin.lat * 1e7),
            round(origin.lon * 1e7),
            round(origin.alt * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def positions(self, now: float, state: BoatState) -> list[Message]:
        """LOCAL_POSITION_NED and GLOBAL_POSITION_INT of ``state``."""
        ms = self.time_boot_ms(now)
        origin = self.config.origin
        lat, lon = origin.to_global(state.x, state.y)
        yaw = math.degrees(math.pi / 2 - state.heading) % 360.0  # compass: clockwise from north
        hdg = round(yaw * 100) % 36000

        def cm(v: float) -> int:
            return max(-32768, min(32767, round(v * 100)))

        return [
            mavlink.MAVLink_local_position_ned_message(
                ms, state.y, state.x, 0.0, state.vy, state.vx, 0.0
            ),
            mavlink.MAVLink_global_position_int_message(
                ms,
                round(lat * 1e7),
                round(lon * 1e7),
                round(origin.alt * 1000),
                0,
                cm(state.vy),
                cm(state.vx),
                0,
                hdg,
            ),
        ]

    def update(self, now: float, state: BoatState) -> tuple[Command, list[Outbound]]:
        """Run the mission on ``state``: the motor command, and the telemetry due now."""
        before = self.runner.current, self.runner.phase
        command, reached = self.runner.update(state)
        out = [Outbound(mavlink.MAVLink_mission_item_reached_message(seq), None) for seq in reached]
        for seq in reached:
            log.info("mission item %d reached at (%.2f, %.2f)", seq, state.x, state.y)
        completed = self.runner.phase is Phase.COMPLETE and before[1] is not Phase.COMPLETE
        changed = completed or self.runner.current != before[0]
        if completed:
            log.info("mission complete: motors off")
        if self._heartbeat.due(now):
            out.append(Outbound(self.heartbeat(), None))
            out.append(Outbound(self.home_position(), None))
        if self._mission_current.due(now) or changed or self._announce_current:
            self._announce_current = False
            out.append(Outbound(self._mission_current_message(), None))
        if self._position.due(now):
            out.extend(Outbound(m, None) for m in self.positions(now, state))
        return command, out
