"""The ground side of the MAVLink mission protocol: upload, download, clear, set current.

Each operation is a small state machine (``Upload``, ``Download``, ``Clear``,
``SetCurrent``) with ``start(now)``, ``handle(msg, now)`` and ``poll(now)``, each returning
the messages to send; it ends with ``result`` or ``error`` set. They touch no transport, so
they can be tested against ``robots.mavlink_vehicle.MavlinkVehicle`` in memory.
``GroundStation`` drives them over a planner.links ``Link``, with timeouts, retries and its
own HEARTBEAT. The protocol, the retry budget and signing: docs/ground.md.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from planner.links import GCS_COMPONENT, GCS_SYSTEM, Link
from swarm.wire.mavlink import (
    Message,
    MissionItem,
    addressed_to,
    enum_name,
    mavlink,
    mission_result_name,
    renumber,
)

log = logging.getLogger(__name__)

MISSION = mavlink.MAV_MISSION_TYPE_MISSION

DEFAULT_TIMEOUT = 1.0
"""Seconds to wait for an answer before sending again (MAVProxy re-asks after ~2 s)."""
DEFAULT_RETRIES = 15
"""Re-sends per step before giving up. A step needs one message through each way; at 30%
loss each way a try succeeds with probability 0.49, so 16 tries all fail with
probability 0.51**16 = 2e-5: about 4e-4 for the 17 steps of a 16-item transfer.
tests/planner/test_lossy_link.py measures it, and that 5 retries of 1.5 s (the defaults
before) lose 15 of 50 such downloads."""


class MissionError(RuntimeError):
    """A mission operation that failed."""


class MissionTimeout(MissionError):
    """No answer after every retry; the message says what was awaited."""


class MissionRejected(MissionError):
    """The vehicle answered with an error (``result``: a MAV_MISSION_RESULT)."""

    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result


# --------------------------------------------------------------------------------------
# Operations (no transport).


class Operation:
    """One request/answer exchange with timeouts and retries.

    Subclasses set ``self._last`` (what to re-send), ``self._awaiting`` (what for, in
    words) and call ``_sent``/``_progress``; ``_finish``/``_fail`` end it.
    """

    name = "operation"

    def __init__(
        self,
        target_system: int,
        target_component: int,
        *,
        timeout: float = DEFAULT_TIMEOUT,
        retries: int = DEFAULT_RETRIES,
        own: tuple[int, int] = (GCS_SYSTEM, GCS_COMPONENT),
    ):
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout}")
        if not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
        self.target = (target_system, target_component)
        self.own = own  # this ground station's ids: what the vehicle's answers are addressed to
        self.timeout = timeout
        self.retries = retries
        self.done = False
        self.result: object = None
        self.error: MissionError | None = None
        self.deadline = math.inf
        self.sends = 0
        self.steps = 0
        self._tries = 0
        self._last: list[Message] = []
        self._awaiting = ""
        self._hint = ""

    # For subclasses.

    def _send(self, messages: list[Message], awaiting: str, now: float) -> list[Message]:
        """Send ``messages`` as the next step: a fresh budget of tries for its answer."""
        self._last, self._awaiting = messages, awaiting
        self._tries = 1
        self.deadline = now + self.timeout
        self.sends += len(messages)
        self.steps += 1
        return messages

    def _again(self, messages: list[Message]) -> list[Message]:
        """Answer a repeated request: sent at once, but the step's timer and tries go on."""
        self.sends += len(messages)
        return messages

    def _finish(self, result: object = None) -> list[Message]:
        self.done, self.result, self.deadline = True, result, math.inf
        return []

    def _fail(self, error: MissionError) -> list[Message]:
        self.done, self.error, self.deadline = True, error, math.inf
        return []

    def _from_target(self, msg: Message) -> bool:
        system, component = self.target
        if msg.get_srcSystem() != system:
            return False
        return not component or msg.get_srcComponent() == component

    # The interface.

    def start(self, now: float) -> list[Message]:
        raise NotImplementedError

    def react(self, msg: Message, now: float) -> list[Message]:
        raise NotImplementedError

    def handle(self, msg: Message, now: float) -> list[Message]:
        """Messages to send in answer to ``msg``: ignored unless it comes from the target and
        is addressed to this ground station (the vehicle also answers other ground stations
        on the same link: their acks are not ours)."""
        if self.done or not self._from_target(msg) or not addressed_to(msg, *self.own):
            return []
        return self.react(msg, now)

    def poll(self, now: float) -> list[Message]:
        """Send again after a timeout, or fail after the last retry."""
        if self.done or now < self.deadline:
            return []
        if self._tries > self.retries:
            system = self.target[0]
            return self._fail(
                MissionTimeout(
                    f"{self.name}: no {self._awaiting} from system {system} after "
                    f"{self._tries} tries ({self.timeout:g} s each){self._hint}"
                )
            )
        self._tries += 1
        self.deadline = now + self.timeout
        self.sends += len(self._last)
        log.debug("%s: re-sending (try %d) waiting for %s", self.name, self._tries, self._awaiting)
        return list(self._last)

    def _check_ack(self, msg: Message) -> list[Message] | None:
        """Fail on an error MISSION_ACK for the mission type; None if not such an ack."""
        if msg.get_type() != "MISSION_ACK" or getattr(msg, "mission_type", MISSION) != MISSION:
            return None
        if msg.type == mavlink.MAV_MISSION_ACCEPTED:
            return None
        why = mission_result_name(msg.type)
        return self._fail(
            MissionRejected(f"{self.name}: system {self.target[0]} refused with {why}", msg.type)
        )


class Upload(Operation):
    """Send ``items`` (renumbered from 0); ``result`` is the number of items.

    A request for an item already sent (the item was lost) is answered at once, without
    a fresh budget of tries: only a request for a new item, or the final ACK, is
    progress. Giving up sends MISSION_ACK MAV_MISSION_OPERATION_CANCELLED (best effort),
    so the vehicle drops the partial upload at once instead of after its own timeout.
    """

    name = "upload"

    def __init__(
        self, items: Sequence[MissionItem], target_system: int, target_component: int, **kwargs
    ):
        super().__init__(target_system, target_component, **kwargs)
        self.items = renumber(items)
        self._sent_last = False
        self._highest = -1  # the highest seq requested so far

    def _count(self) -> Message:
        return mavlink.MAVLink_mission_count_message(*self.target, len(self.items), MISSION)

    def start(self, now: float) -> list[Message]:
        awaiting = "MISSION_ACK" if not self.items else "MISSION_REQUEST_INT for item 0"
        return self._send([self._count()], awaiting, now)

    def poll(self, now: float) -> list[Message]:
        was_done = self.done
        out = super().poll(now)
        if self.done and not was_done and isinstance(self.error, MissionTimeout):
            cancel = mavlink.MAVLink_mission_ack_message(
                *self.target, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION
            )
            return [*out, cancel]
        return out

    def react(self, msg: Message, now: float) -> list[Message]:
        kind = msg.get_type()
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if getattr(msg, "mission_type", MISSION) != MISSION:
                return []
            if not 0 <= msg.seq < len(self.items):
                return self._fail(
                    MissionError(
                        f"upload: system {self.target[0]} asked for item {msg.seq} of a "
                        f"{len(self.items)}-item mission"
                    )
                )
            item = self.items[msg.seq]
            if kind == "MISSION_REQUEST_INT":
                reply = item.to_message_int(*self.target)
            else:
                reply = item.to_message_float(*self.target)
            if msg.seq <= self._highest:
                return self._again([reply])  # asked again: the item was lost
            self._highest = msg.seq
            last = msg.seq == len(self.items) - 1
            self._sent_last = self._sent_last or last
            if last:
                self._hint = "; the vehicle may hold the new mission all the same: download it"
            awaiting = "MISSION_ACK" if last else f"MISSION_REQUEST_INT for item {msg.seq + 1}"
            return self._send([reply], awaiting, now)
        if (
            kind == "MISSION_ACK"
            and getattr(msg, "mission_type", MISSION) == MISSION
            and msg.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
        ):
            return self._fail(
                MissionTimeout(
                    f"upload: system {self.target[0]} gave the upload up after its own "
                    "re-requests (MAV_MISSION_OPERATION_CANCELLED); it keeps its old mission"
                )
            )
        failed = self._check_ack(msg)
        if failed is not None:
            return failed
        if kind == "MISSION_ACK" and getattr(msg, "mission_type", MISSION) == MISSION:
            if self._sent_last or not self.items:
                return self._finish(len(self.items))
            # An ACCEPTED before the last item: a stale ack of an earlier exchange.
        return []


class Download(Operation):
    """Fetch the vehicle's mission; ``result`` is a tuple of MissionItem."""

    name = "download"

    def __init__(self, target_system: int, target_component: int, **kwargs):
        super().__init__(target_system, target_component, **kwargs)
        self.count: int | None = None
        self.items: list[MissionItem] = []

    def _request(self, now: float) -> list[Message]:
        seq = len(self.items)
        request = mavlink.MAVLink_mission_request_int_message(*self.target, seq, MISSION)
        return self._send([request], f"MISSION_ITEM_INT {seq}", now)

    def _complete(self) -> list[Message]:
        ack = mavlink.MAVLink_mission_ack_message(
            *self.target, mavlink.MAV_MISSION_ACCEPTED, MISSION
        )
        self._finish(tuple(self.items))
        self.sends += 1
        return [ack]

    def start(self, now: float) -> list[Message]:
        request = mavlink.MAVLink_mission_request_list_message(*self.target, MISSION)
        return self._send([request], "MISSION_COUNT", now)

    def react(self, msg: Message, now: float) -> list[Message]:
        kind = msg.get_type()
        if getattr(msg, "mission_type", MISSION) != MISSION:
            return []
        if kind == "MISSION_COUNT":
            if self.count is None:
                self.count = msg.count
                log.debug("download: %d items", msg.count)
                if msg.count == 0:
                    return self._complete()
                return self._request(now)
            return []  # a repeated count: our first request is on its way
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.count is not None:
            if msg.seq != len(self.items):
                return []  # a late duplicate; the timer asks again if need be
            self.items.append(MissionItem.from_message(msg))
            if len(self.items) == self.count:
                return self._complete()
            return self._request(now)
        failed = self._check_ack(msg)
        return failed if failed is not None else []


class Clear(Operation):
    """MISSION_CLEAR_ALL, until MISSION_ACK."""

    name = "clear"

    def start(self, now: float) -> list[Message]:
        clear = mavlink.MAVLink_mission_clear_all_message(*self.target, MISSION)
        return self._send([clear], "MISSION_ACK", now)

    def react(self, msg: Message, now: float) -> list[Message]:
        failed = self._check_ack(msg)
        if failed is not None:
            return failed
        if msg.get_type() == "MISSION_ACK" and getattr(msg, "mission_type", MISSION) == MISSION:
            return self._finish(None)
        return []


class SetCurrent(Operation):
    """MISSION_SET_CURRENT, until a MISSION_CURRENT with that seq."""

    name = "set current"

    def __init__(self, seq: int, target_system: int, target_component: int, **kwargs):
        super().__init__(target_system, target_component, **kwargs)
        if not isinstance(seq, int) or not 0 <= seq <= 65535:
            raise ValueError(f"seq must be an integer in [0, 65535], got {seq!r}")
        self.seq = seq

    def start(self, now: float) -> list[Message]:
        message = mavlink.MAVLink_mission_set_current_message(*self.target, self.seq)
        return self._send([message], f"MISSION_CURRENT with seq {self.seq}", now)

    def react(self, msg: Message, now: float) -> list[Message]:
        if msg.get_type() == "MISSION_CURRENT" and msg.seq == self.seq:
            return self._finish(self.seq)
        if msg.get_type() == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            if text.startswith(f"set current {self.seq}:"):
                return self._fail(MissionRejected(f"set current: {text}", -1))
        return []


# --------------------------------------------------------------------------------------
# The ground station.


@dataclass(frozen=True)
class Vehicle:
    """A vehicle heard on a link: its ids and the HEARTBEAT fields that say what it is."""

    system: int
    component: int
    type: int
    autopilot: int


class GroundStation:
    """Runs mission operations over a Link, with a GCS heartbeat while it waits."""

    HEARTBEAT_PERIOD = 1.0

    def __init__(
        self,
        link: Link,
        *,
        target_system: int | None = None,
        target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        timeout: float = DEFAULT_TIMEOUT,
        retries: int = DEFAULT_RETRIES,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.link = link
        self.target_system = target_system
        self.target_component = target_component
        self.timeout = timeout
        self.retries = retries
        self.clock = clock
        self.vehicle: Vehicle | None = None
        self.home: tuple[float, float, float] | None = None
        self._next_heartbeat = -math.inf

    def _heartbeat(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.HEARTBEAT_PERIOD
            self.link.send(
                mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
                )
            )

    def _note(self, msg: Message) -> None:
        if msg.get_type() == "HOME_POSITION" and self.vehicle is not None:
            if msg.get_srcSystem() == self.vehicle.system:
                self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000)

    def wait_vehicle(self, timeout: float = 10.0) -> Vehicle:
        """The first vehicle (not a GCS) heard, of ``target_system`` if one was given."""
        deadline = self.clock() + timeout
        while True:
            now = self.clock()
            if now >= deadline:
                which = (
                    "any vehicle" if self.target_system is None else f"system {self.target_system}"
                )
                raise MissionTimeout(
                    f"no HEARTBEAT from {which} within {timeout:g} s{self._refused()}"
                )
            self._heartbeat(now)
            msg = self.link.receive(min(deadline, self._next_heartbeat) - now)
            if msg is None or msg.get_type() != "HEARTBEAT":
                continue
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                continue
            if self.target_system is not None and msg.get_srcSystem() != self.target_system:
                continue
            if msg.get_srcComponent() != self.target_component:
                continue
            self.vehicle = Vehicle(
                msg.get_srcSystem(), msg.get_srcComponent(), msg.type, msg.autopilot
            )
            self.target_system = self.vehicle.system
            log.info(
                "vehicle: system %d component %d (type %s, autopilot %s)",
                self.vehicle.system,
                self.vehicle.component,
                enum_name("MAV_TYPE", msg.type),
                enum_name("MAV_AUTOPILOT", msg.autopilot),
            )
            return self.vehicle

    def run(self, operation: Operation) -> object:
        """Run ``operation`` to its end: its result, or its error raised."""
        now = self.clock()
        for msg in operation.start(now):
            self.link.send(msg)
        while not operation.done:
            now = self.clock()
            self._heartbeat(now)
            wait = min(operation.deadline, self._next_heartbeat) - now
            msg = self.link.receive(max(wait, 0.0))
            now = self.clock()
            out: list[Message] = []
            if msg is not None:
                self._note(msg)
                out += operation.handle(msg, now)
            out += operation.poll(now)
            for reply in out:
                self.link.send(reply)
        if operation.error is not None:
            if isinstance(operation.error, MissionTimeout) and self._refused():
                raise MissionTimeout(f"{operation.error}{self._refused()}")
            raise operation.error
        return operation.result

    def _refused(self) -> str:
        """What the link refused (signing), for error messages: '' if nothing."""
        counts = dict(getattr(self.link, "rejections", {}) or {})
        if not counts:
            return ""
        listed = ", ".join(f"{reason} {n}" for reason, n in sorted(counts.items()))
        return f"; the link refused frames ({listed}): are both ends using the same signing key?"

    def _target(self) -> tuple[int, int]:
        if self.target_system is None:
            self.wait_vehicle()
        assert self.target_system is not None
        return self.target_system, self.target_component

    def _kwargs(self) -> dict:
        return {"timeout": self.timeout, "retries": self.retries, "own": self.link.ids}

    def upload(self, items: Sequence[MissionItem]) -> int:
        """Upload ``items``; the number of items accepted."""
        return self.run(Upload(items, *self._target(), **self._kwargs()))  # type: ignore[return-value]

    def download(self) -> tuple[MissionItem, ...]:
        """The vehicle's mission."""
        return self.run(Download(*self._target(), **self._kwargs()))  # type: ignore[return-value]

    def clear(self) -> None:
        """Clear the vehicle's mission."""
        self.run(Clear(*self._target(), **self._kwargs()))

    def set_current(self, seq: int) -> None:
        """Make item ``seq`` the one the vehicle runs."""
        self.run(SetCurrent(seq, *self._target(), **self._kwargs()))
