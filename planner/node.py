"""`swarm planner`: plan each boat's mission from the fusion's coherent sets, upload it over
zenoh, and follow it to the goal.

It records the fused tracks, waits for the sets of ``--sets-time``, then per ``--boat
ID:PLANNER`` (coherent, unaware, oracle), in a thread of its own, plans from the boat's
telemetry, uploads the mission (planner.ground), follows it (planner.supervisor) and
publishes its MissionStatus; a boat that leaves is sent nothing until it returns.
docs/planning.md has the steps."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from planner import baselines, strategy
from planner.ground import DEFAULT_RETRIES, DEFAULT_TIMEOUT, GroundStation, MissionError
from planner.links import ZenohLink
from planner.supervisor import MissionSupervisor, Telemetry, TelemetryReader
from planner.tracks import TrackBook
from robots import flows
from swarm.wire import keys, schemas
from swarm.wire.mavlink import MissionItem, default_system_id
from swarm.wire.signing import SigningKey, SigningKeyError, load_key_directory

if TYPE_CHECKING:
    import zenoh

    from swarm.wire.presence import PresenceWatcher

log = logging.getLogger(__name__)

ROLE = "boat"  # whose presence the planner watches
PLANNER_ROLE = "planner"
PLANNERS = schemas.MISSION_PLANNERS
STATUS_PERIOD = 1.0
DEFAULT_PARAMS = strategy.StrategyParams()  # frozen, so one shared instance is safe


class Stopper(Protocol):
    """A StopSignal or threading.Event."""

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


TELEMETRY_TIMEOUT = 10.0


@dataclass(frozen=True)
class BoatTask:
    """One boat to send to the goal: its id, MAVLink system id, planner, and the MAVLink 2
    signing key its frames are signed with (None: unsigned)."""

    boat_id: str
    system_id: int
    planner: str
    signing_key: SigningKey | None = None

    @classmethod
    def parse(cls, text: str) -> BoatTask:
        """``ID:PLANNER`` (e.g. ``1:coherent``); the system id is default_system_id(ID)."""
        boat_id, sep, planner = text.partition(":")
        if not sep or planner not in PLANNERS:
            raise ValueError(
                f"--boat {text!r}: expected ID:PLANNER with PLANNER one of {', '.join(PLANNERS)}"
            )
        boat_id = keys.validate_id(boat_id, "boat id")
        return cls(boat_id, default_system_id(boat_id), planner)


def plan_mission(
    planner: str,
    sets: strategy.SetTracks | None,
    state,
    goal: tuple[float, float],
    params: strategy.StrategyParams,
) -> list[MissionItem]:
    """The mission of ``planner`` from ``state`` (a BoatState) to ``goal``."""
    if planner == "coherent":
        if sets is None:
            raise ValueError("the coherent planner needs coherent sets")
        return strategy.plan_coherent(sets, state, goal, params)
    if planner == "unaware":
        return baselines.plan_unaware(state, goal, goal_radius=params.goal_radius)
    if planner == "oracle":
        return baselines.plan_oracle(flows.SingleGyre(), state, goal)
    raise ValueError(f"unknown planner {planner!r}")


# --------------------------------------------------------------------------------------
# One boat.


class BoatAgent:
    """Plans, uploads and follows one boat's mission over its zenoh MAVLink keys."""

    def __init__(
        self,
        session: zenoh.Session,
        task: BoatTask,
        goal: tuple[float, float],
        sets: strategy.SetTracks | None,
        presence: PresenceWatcher,
        stop: threading.Event,
        *,
        params: strategy.StrategyParams = DEFAULT_PARAMS,
        radius: float = 0.2,
        deadline: float = 300.0,
        mission_timeout: float = DEFAULT_TIMEOUT,
        mission_retries: int = DEFAULT_RETRIES,
    ):
        from swarm.wire.presence import Process

        self.task, self.goal, self.sets, self.params = task, goal, sets, params
        self.presence, self.stop = presence, stop
        self.process = Process(ROLE, task.boat_id)
        self.link = ZenohLink(session, task.boat_id, signing_key=task.signing_key)
        self.ground = GroundStation(
            self.link,
            target_system=task.system_id,
            timeout=mission_timeout,
            retries=mission_retries,
        )
        self.reader = TelemetryReader(task.system_id)
        escape = strategy.EscapeRule.from_params(params) if task.planner == "coherent" else None
        self.supervisor = MissionSupervisor(
            task.boat_id, task.planner, goal, radius=radius, deadline=deadline, escape=escape
        )
        self._publisher = session.declare_publisher(keys.mission_status_key(task.boat_id))
        self._published: tuple[str, float] | None = None
        self.thread = threading.Thread(target=self._run, name=f"boat-{task.boat_id}", daemon=True)

    # ------------------------------------------------------------------ the loop

    def _run(self) -> None:
        try:
            self._follow()
        except Exception as exc:  # one boat's failure must not take the planner down
            log.exception("boat %s: planner thread failed", self.task.boat_id)
            self.supervisor.give_up(f"planner error: {exc}")
        self.publish(force=True)

    def _follow(self) -> None:
        sup = self.supervisor
        while not self.stop.is_set() and not sup.final:
            if self.process not in self.presence.live:
                if sup.state != "waiting":
                    sup.lost("presence token gone")
                    log.warning("boat %s is gone: sending nothing until it returns", self.name)
                self.publish()
                self.presence.wait_until(lambda live: self.process in live, 0.5)
                continue
            if sup.state in ("waiting", "lost") and not self._start_mission():
                continue
            telemetry = self._next_telemetry(0.5)
            if telemetry is not None:
                jump = sup.observe(telemetry)
                if jump is not None:
                    self._escape(jump, telemetry)
                if sup.final:
                    log.info("boat %s %s: %s", self.name, sup.state, sup.detail)
            self.publish()
        if sup.state == "failed" and not self.stop.is_set() and self.process in self.presence.live:
            self._stop_boat()  # it missed the deadline: motors off

    def _start_mission(self) -> bool:
        """Plan from the boat's latest position and upload; False to try again later."""
        telemetry = self._next_telemetry(TELEMETRY_TIMEOUT)
        if telemetry is None:
            log.warning("boat %s: no telemetry within %g s", self.name, TELEMETRY_TIMEOUT)
            return False
        mission = plan_mission(
            self.task.planner, self.sets, telemetry.boat_state(), self.goal, self.params
        )
        self.supervisor.state = "uploading"
        self.publish(force=True)
        try:
            count = self.ground.upload(mission)
        except MissionError as exc:
            log.warning("boat %s: upload failed (%s); trying again", self.name, exc)
            self.supervisor.state = "waiting"
            return False
        self.reader.forget_mission()
        log.info(
            "boat %s: %s mission of %d items uploaded from (%.2f, %.2f)",
            self.name,
            self.task.planner,
            count,
            telemetry.x,
            telemetry.y,
        )
        started = self._next_telemetry(TELEMETRY_TIMEOUT)
        self.supervisor.begin(mission, started or telemetry)
        return True

    def _next_telemetry(self, timeout: float) -> Telemetry | None:
        """The next complete telemetry report within ``timeout`` s, or None (at once when
        the boat's presence is gone)."""
        deadline = time.monotonic() + timeout
        while not self.stop.is_set() and self.process in self.presence.live:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            msg = self.link.receive(min(left, 0.2))
            if msg is not None and (telemetry := self.reader.feed(msg)) is not None:
                return telemetry
        return None

    def _escape(self, seq: int, telemetry: Telemetry) -> None:
        log.info(
            "boat %s: ending the drift at (%.2f, %.2f), %.2f m from the goal: item %d",
            self.name,
            telemetry.x,
            telemetry.y,
            math.dist(telemetry.position, self.goal),
            seq,
        )
        try:
            self.ground.set_current(seq)
        except MissionError as exc:  # the drift's timeout ends it anyway
            log.warning("boat %s: set current %d failed: %s", self.name, seq, exc)

    def _stop_boat(self) -> None:
        try:
            self.ground.clear()
            log.info("boat %s: mission cleared (motors off)", self.name)
        except MissionError as exc:
            log.warning("boat %s: cannot clear its mission: %s", self.name, exc)

    # ------------------------------------------------------------------ status

    @property
    def name(self) -> str:
        return f"{self.task.boat_id} ({self.task.planner})"

    def publish(self, force: bool = False) -> None:
        now = time.monotonic()
        state = self.supervisor.state
        if not force and self._published is not None:
            last_state, last_time = self._published
            if state == last_state and now - last_time < STATUS_PERIOD:
                return
        self._published = (state, now)
        try:
            self._publisher.put(self.supervisor.status().to_bytes(), encoding=schemas.ENCODING)
        except Exception as exc:  # a closing session: the report file still has it
            log.debug("boat %s: status not published: %s", self.task.boat_id, exc)

    def close(self) -> None:
        self.link.close()
        try:
            self._publisher.undeclare()
        except Exception as exc:  # the session may be closed already
            log.debug("status publisher undeclare: %s", exc)


# --------------------------------------------------------------------------------------
# The sets.


def record_sets(session: zenoh.Session, book: TrackBook) -> Callable[[], None]:
    """Subscribe to the fusion's sets and record their positions in ``book`` from a worker
    thread (the callback only queues bytes). Returns the function that stops it."""
    inbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
    rejected = 0

    def on_sample(sample: zenoh.Sample) -> None:
        inbox.put(sample.payload.to_bytes())

    def work() -> None:
        nonlocal rejected
        while (payload := inbox.get()) is not None:
            try:
                book.add(schemas.CoherentSets.from_bytes(payload))
            except schemas.SchemaError as exc:
                rejected += 1
                if rejected == 1:
                    log.warning("rejected a sets message: %s", exc)

    worker = threading.Thread(target=work, name="sets", daemon=True)
    worker.start()
    subscriber = session.declare_subscriber(keys.FUSION_SETS_KEY, on_sample)

    def close() -> None:
        try:
            subscriber.undeclare()
        except Exception as exc:  # the session may be closed already
            log.debug("sets subscriber undeclare: %s", exc)
        inbox.put(None)
        worker.join(5.0)

    return close


def query_sets(session: zenoh.Session, timeout: float = 5.0) -> schemas.CoherentSets | None:
    """The fusion's latest sets, asked on ``fleet/fusion/query``; None if it has none."""
    payload = schemas.SetsQuery().to_bytes()
    for reply in session.get(keys.FUSION_QUERY_KEY, payload=payload, timeout=timeout):
        if reply.ok is None:
            log.warning("fusion query refused: %s", reply.err.payload.to_bytes()[:200])
            continue
        try:
            return schemas.SetsReply.from_bytes(reply.ok.payload).sets
        except schemas.SchemaError as exc:
            log.warning("bad fusion reply: %s", exc)
    return None


def wait_for_sets(book: TrackBook, sets_time: float, wait: float, stop: Stopper) -> bool:
    """Wait until ``book`` holds positions for world time ``sets_time`` or later; False if
    ``wait`` seconds pass (or a stop) first."""
    deadline = time.monotonic() + wait
    announced = -math.inf
    while not stop.is_set() and time.monotonic() < deadline:
        latest = book.latest_t
        if latest is not None and latest >= sets_time - 1e-9:
            return True
        if latest is not None and latest - announced >= 10:
            announced = latest
            log.info("sets up to t=%g of %g recorded", latest, sets_time)
        stop.wait(0.1)
    return False


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("--id", default="planner", help="presence id (default: planner)")
    parser.add_argument(
        "--goal", type=float, nargs=2, required=True, metavar=("X", "Y"), help="goal (m)"
    )
    parser.add_argument(
        "--boat",
        action="append",
        required=True,
        metavar="ID:PLANNER",
        help=f"a boat and its planner ({', '.join(PLANNERS)}); repeatable",
    )
    parser.add_argument(
        "--sets-time",
        type=float,
        default=0.0,
        metavar="T",
        help="plan on the sets of world time T or later (default: 0, the first sets)",
    )
    parser.add_argument(
        "--wait-sets", type=float, default=120.0, metavar="SECONDS", help="longest wait for them"
    )
    parser.add_argument(
        "--deadline",
        type=float,
        default=300.0,
        metavar="SECONDS",
        help="simulated seconds per mission",
    )
    parser.add_argument(
        "--radius", type=float, default=0.2, metavar="METRES", help="goal radius of success"
    )
    parser.add_argument(
        "--out", type=Path, metavar="FILE.json", help="write each boat's outcome here (JSON)"
    )
    parser.add_argument(
        "--signing-keys",
        type=Path,
        metavar="DIR",
        help="MAVLink 2 signing: boat ID's key is DIR/ID.key (swarm signing new); every boat "
        "needs one (default: unsigned)",
    )
    add_zenoh_arguments(parser)


def _check(args: argparse.Namespace) -> list[BoatTask]:
    tasks = [BoatTask.parse(text) for text in args.boat]
    ids = [task.boat_id for task in tasks]
    if len(set(ids)) != len(ids):
        raise ValueError(f"--boat: a boat appears twice in {ids}")
    if args.signing_keys is not None:
        found = load_key_directory(args.signing_keys)
        missing = [boat for boat in ids if boat not in found]
        if missing:
            raise ValueError(
                f"--signing-keys {args.signing_keys}: no key for boat(s) "
                f"{', '.join(missing)} (expected {args.signing_keys}/<id>.key)"
            )
        tasks = [dataclasses.replace(t, signing_key=found[t.boat_id]) for t in tasks]
    for name in ("wait_sets", "deadline", "radius"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if not all(map(math.isfinite, args.goal)):
        raise ValueError(f"--goal must be finite, got {args.goal}")
    keys.validate_id(args.id, "planner id")
    return tasks


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config

    try:
        tasks = _check(args)
        config = zenoh_config(args)
    except (ValueError, keys.KeyExprError, ConfigError, SigningKeyError) as exc:
        log.error("%s", exc)
        return 2
    return serve(
        config,
        tasks,
        tuple(args.goal),
        planner_id=args.id,
        sets_time=args.sets_time,
        wait_sets=args.wait_sets,
        deadline=args.deadline,
        radius=args.radius,
        report=args.out,
    )


def serve(
    config: zenoh.Config,
    tasks: Sequence[BoatTask],
    goal: tuple[float, float],
    *,
    planner_id: str = "planner",
    sets_time: float = 0.0,
    wait_sets: float = 120.0,
    deadline: float = 300.0,
    radius: float = 0.2,
    report: Path | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Run the planner until every mission ended (0), or 1 without sets or a session."""
    from swarm.wire.presence import PresenceWatcher, declare_presence
    from swarm.wire.session import SessionError, StopSignal, open_session

    with StopSignal(event=stop) as stopper, ExitStack() as stack:
        try:
            session = stack.enter_context(open_session(config))
        except SessionError as exc:
            log.error("%s", exc)
            return 1
        token = declare_presence(session, PLANNER_ROLE, planner_id)
        stack.callback(token.undeclare)
        book = TrackBook()
        stop_recording = record_sets(session, book)
        log.info(
            "planner ready: %d boats to (%.2f, %.2f); waiting for sets of t >= %g",
            len(tasks),
            *goal,
            sets_time,
        )
        needs_sets = any(task.planner == "coherent" for task in tasks)
        sets = None
        if needs_sets:
            sets = _coherent_sets(session, book, sets_time, wait_sets, stopper)
        stop_recording()
        if needs_sets and sets is None:
            return 0 if stopper.is_set() else 1
        presence = stack.enter_context(PresenceWatcher(session, role=ROLE))
        agents = [
            BoatAgent(
                session,
                task,
                goal,
                sets,
                presence,
                stopper.event,
                radius=radius,
                deadline=deadline,
            )
            for task in tasks
        ]
        for agent in agents:
            stack.callback(agent.close)
            agent.thread.start()
        while any(a.thread.is_alive() for a in agents) and not stopper.wait(0.2):
            pass
        stopper.set()  # every boat thread ends its loop (all done already, or a signal)
        for agent in agents:
            agent.thread.join(10.0)
            agent.supervisor.give_up("planner stopped")
            agent.publish(force=True)
        statuses = [agent.supervisor.status() for agent in agents]
    for status in statuses:
        log.info(
            "boat %s (%s): %s in %.1f s, effort %.4f m^2/s, motors on %.1f s (%s)",
            status.boat,
            status.planner,
            status.state,
            status.time_s,
            status.effort,
            status.motor_s,
            status.detail,
        )
    if report is not None:
        write_report(report, goal, book, statuses)
    return 0


def _coherent_sets(
    session: zenoh.Session, book: TrackBook, sets_time: float, wait_sets: float, stop: Stopper
) -> strategy.SetTracks | None:
    if not wait_for_sets(book, sets_time, wait_sets, stop):
        if stop.is_set():
            return None
        log.warning(
            "no sets for t >= %g within %g s; planning on the latest (t=%s)",
            sets_time,
            wait_sets,
            book.latest_t,
        )
    final = query_sets(session)
    if final is None:
        log.error("the fusion service has no coherent sets to plan on")
        return None
    try:
        tracks = book.set_tracks(final.ids, final.labels)
    except ValueError as exc:
        log.error("cannot plan on the fusion's sets: %s", exc)
        return None
    log.info(
        "planning on the sets of t=%g (%d sets, %d tracked particles, %d samples to t=%g)",
        final.t,
        final.n_sets,
        tracks.labels.size,
        tracks.times.size,
        tracks.times[-1],
    )
    return tracks


def write_report(
    path: Path,
    goal: tuple[float, float],
    book: TrackBook,
    statuses: Sequence[schemas.MissionStatus],
) -> None:
    document = {
        "goal": list(goal),
        "sets_samples": book.samples,
        "boats": {status.boat: status.summary() for status in statuses},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")
    log.info("wrote %s", path)
