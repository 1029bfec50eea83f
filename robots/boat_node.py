"""`swarm boat`: a simulated surface vehicle in the flow, an autopilot that speaks MAVLink 2.

::

    swarm boat --id 1 --mavlink udpout:127.0.0.1:14550

runs boat 1 in the tank (robots.flows.SingleGyre) and serves its MAVLink on that pymavlink
URL (``--mavlink`` repeats) and, when a zenoh router answers at start, on
``fleet/boat/<id>/mavlink/in|out``. Each tick the autopilot (robots.mavlink_vehicle) turns
its mission into a motor command and the boat moves (robots.boat.step); each position
report is followed by the boat's energy accounting. The pure parts are ``tick`` and the
modules it calls; ``serve`` is the thin process, its links are robots.boat_links. Links,
timing, telemetry and bad input: docs/vehicle.md.
"""

from __future__ import annotations

import argparse
import logging
import select
import threading
import time
from collections.abc import Hashable, Sequence
from contextlib import ExitStack
from typing import TYPE_CHECKING

from robots import boat
from robots.boat import BoatLimits, BoatState
from robots.boat_links import MavutilPort, UdpPort, ZenohPort, open_port
from robots.flows import FLOW_NAMES, Flow, make_flow
from robots.mavlink_vehicle import MavlinkVehicle, Outbound, VehicleConfig
from robots.mission_runner import GeoOrigin
from swarm.wire import keys
from swarm.wire.links import mavlink_url
from swarm.wire.mavlink import Message, default_system_id, mavlink
from swarm.wire.signing import load_key

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

ROLE = "boat"
DEFAULT_START = (0.5, 0.5, 0.0)


def tick(
    vehicle: MavlinkVehicle,
    state: BoatState,
    flow: Flow,
    now: float,
    dt: float,
    *,
    moored: bool = False,
) -> tuple[BoatState, list[Outbound]]:
    """One step of the boat: the autopilot's command and telemetry for ``state``, then the
    boat ``dt`` later under that command. ``moored``: held where it is (its clock
    stopped too) until its first mission has been uploaded."""
    command, out = vehicle.update(now, state)
    if any(item.message.get_type() == "LOCAL_POSITION_NED" for item in out):
        out.extend(Outbound(m, None) for m in accounting_messages(vehicle, now, state))
    if moored and not vehicle.uploads_completed:
        return state, out
    return boat.step(state, command, flow, state.t, dt, vehicle.config.limits), out


ACCOUNTING_NAMES = ("effort", "motor_s", "sim_t")
"""NAMED_VALUE_FLOAT names sent after each position report, ``sim_t`` last."""


def accounting_messages(vehicle: MavlinkVehicle, now: float, state: BoatState) -> list[Message]:
    """The boat's energy accounting as NAMED_VALUE_FLOAT messages: ``effort`` (integral of
    |u through the water|^2 dt, m^2/s), ``motor_s`` (motor-on time, s) and ``sim_t`` (its
    simulated clock, s; sent last, so a ground station can take the group as complete)."""
    ms = vehicle.time_boot_ms(now)
    values = (state.effort, state.motor_time, state.t)
    return [
        mavlink.MAVLink_named_value_float_message(ms, name.encode(), value)
        for name, value in zip(ACCOUNTING_NAMES, values, strict=True)
    ]


# --------------------------------------------------------------------------------------
# The process.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    parser.add_argument("--id", required=True, help="boat id (one key chunk), e.g. 1")
    parser.add_argument(
        "--system-id",
        type=int,
        help="MAVLink system id (default: the id if it is a number in 1..254, else 1)",
    )
    parser.add_argument(
        "--mavlink",
        action="append",
        default=[],
        type=mavlink_url,
        metavar="URL",
        help="pymavlink URL to serve, repeatable (udpout:127.0.0.1:14550, udpin:0.0.0.0:14551, "
        "tcp:HOST:PORT, a serial device)",
    )
    parser.add_argument(
        "--flow", default="tank", choices=FLOW_NAMES, help="flow the boat is in (default: tank)"
    )
    parser.add_argument(
        "--start",
        type=float,
        nargs=3,
        default=DEFAULT_START,
        metavar=("X", "Y", "HEADING"),
        help="start position (m) and heading (rad, counter-clockwise from +x; default: "
        f"{' '.join(map(str, DEFAULT_START))})",
    )
    parser.add_argument(
        "--origin",
        type=float,
        nargs=2,
        metavar=("LAT", "LON"),
        help="geodetic position of the tank's (0, 0) corner, degrees (default: "
        f"{GeoOrigin().lat} {GeoOrigin().lon})",
    )
    parser.add_argument(
        "--acceptance-radius",
        type=float,
        default=boat.ACCEPTANCE_RADIUS,
        metavar="METRES",
        help=f"waypoint radius when an item gives none (default: {boat.ACCEPTANCE_RADIUS})",
    )
    parser.add_argument(
        "--max-speed",
        type=float,
        default=boat.MAX_SPEED,
        metavar="M/S",
        help=f"top speed through the water (default: {boat.MAX_SPEED})",
    )
    parser.add_argument(
        "--max-turn-rate",
        type=float,
        default=boat.MAX_TURN_RATE,
        metavar="RAD/S",
        help=f"turn-rate limit (default: {boat.MAX_TURN_RATE})",
    )
    parser.add_argument("--dt", type=float, default=0.1, help="simulation step, s (default: 0.1)")
    parser.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="simulated seconds per wall-clock second (default: 1, real time)",
    )
    parser.add_argument(
        "--moored",
        action="store_true",
        help="stay at the start, clock stopped, until the first mission arrives (without it, "
        "a boat with no mission drifts with the water from the start)",
    )
    parser.add_argument(
        "--no-zenoh", action="store_true", help="do not try to connect to a zenoh router"
    )
    parser.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing key file (swarm signing new FILE): sign all it sends and "
        "obey only frames signed with it (default: no signing)",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError, zenoh_config

    try:
        boat_id = keys.validate_id(args.id, "boat id")
        system_id = args.system_id if args.system_id is not None else default_system_id(boat_id)
        origin = GeoOrigin(*args.origin) if args.origin else GeoOrigin()
        limits = BoatLimits(args.max_speed, args.max_turn_rate)
        config = VehicleConfig(
            system_id=system_id,
            origin=origin,
            acceptance_radius=args.acceptance_radius,
            cruise_speed=args.max_speed if args.max_speed > 0 else boat.MAX_SPEED,
            limits=limits,
            signing_key=load_key(args.signing_key) if args.signing_key else None,
            # Positions every 0.25 s of simulated time, so a ground station following the
            # boat sees as much of its path however fast the simulation runs.
            position_period=VehicleConfig.position_period / max(args.time_scale, 1.0),
        )
        flow = make_flow(args.flow)
        x, y, heading = args.start
        state = BoatState(x, y, heading)
        for name in ("dt", "time_scale"):
            value = getattr(args, name)
            if not value > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    except (ValueError, keys.KeyExprError) as exc:
        log.error("%s", exc)
        return 2
    zconf = None
    if not args.no_zenoh:
        try:
            zconf = zenoh_config(args)
        except ConfigError as exc:
            log.error("%s", exc)
            return 2
    return serve(
        boat_id,
        config,
        flow,
        state,
        args.mavlink,
        zconf,
        dt=args.dt,
        time_scale=args.time_scale,
        moored=args.moored,
    )


MAX_CATCH_UP = 10
"""Most simulation steps run in one go after a stall; older ones are skipped."""


def serve(
    boat_id: str,
    config: VehicleConfig,
    flow: Flow,
    state: BoatState,
    urls: Sequence[str],
    zenoh_conf: zenoh.Config | None,
    *,
    dt: float = 0.1,
    time_scale: float = 1.0,
    moored: bool = False,
    stop: threading.Event | None = None,
) -> int:
    """Run the boat until SIGINT/SIGTERM (or ``stop``): 0, or 1 if a link cannot be opened."""
    from swarm.wire.session import SessionError, StopSignal, open_session

    with StopSignal(event=stop) as stopper, ExitStack() as stack:
        ports: list[MavutilPort | UdpPort | ZenohPort] = []
        for url in urls:
            try:
                port: MavutilPort | UdpPort | ZenohPort = open_port(
                    url, config.system_id, config.component_id, config.signing_key
                )
            except Exception as exc:  # OSError, ValueError, serial errors
                log.error("cannot open MAVLink link %r: %s", url, exc)
                return 1
            stack.callback(port.close)
            ports.append(port)
        zenoh_state = "off"
        if zenoh_conf is not None:
            try:
                session = stack.enter_context(open_session(zenoh_conf))
            except SessionError as exc:
                log.warning("no zenoh router reachable, serving MAVLink only: %s", exc)
                zenoh_state = "unreachable"
            else:
                from swarm.wire.presence import declare_presence

                token = declare_presence(session, ROLE, boat_id)
                stack.callback(token.undeclare)
                zport = ZenohPort(
                    session, boat_id, config.system_id, config.component_id, config.signing_key
                )
                stack.callback(zport.close)
                ports.append(zport)
                zenoh_state = f"{keys.boat_mavlink_in_key(boat_id)} (and .../out)"
        if not ports:
            log.warning("boat %s has no link at all (no --mavlink and no zenoh)", boat_id)
        vehicle = MavlinkVehicle(config, boot_time=time.monotonic())
        if config.signing_key is not None:
            log.info("MAVLink 2 signing on (key %s)", config.signing_key.fingerprint)
        by_name: dict[Hashable, MavutilPort | UdpPort | ZenohPort] = {p.name: p for p in ports}
        log.info(
            "boat %s ready (system %d, at (%.2f, %.2f), mavlink %s, zenoh %s)",
            boat_id,
            config.system_id,
            state.x,
            state.y,
            ", ".join(urls) or "none",
            zenoh_state,
        )

        def dispatch(out: list[Outbound]) -> None:
            for item in out:
                targets = ports if item.link is None else [by_name[item.link]]
                for port in targets:
                    port.send(item.message)

        fds = [port.fd for port in ports if port.fd is not None]
        poll_only = any(port.fd is None for port in ports)
        period = dt / time_scale
        next_step = time.monotonic()
        steps = 0
        while not stopper.is_set():
            now = time.monotonic()
            wait = max(0.0, min(next_step - now, 0.1 if not poll_only else 0.01))
            if fds:
                try:
                    select.select(fds, [], [], wait)
                except (OSError, ValueError) as exc:
                    log.warning("select failed: %s", exc)
                    stopper.wait(wait)
            else:
                stopper.wait(wait)
            now = time.monotonic()
            for port in ports:
                for msg, sender in port.receive():
                    if vehicle.admit(msg):
                        port.hold(sender)  # only an admitted sender gets the replies
                        dispatch(vehicle.handle_admitted(msg, now, port.name))
            dispatch(vehicle.poll(now))
            due = int((now - next_step) // period) + 1 if now >= next_step else 0
            if due > MAX_CATCH_UP:
                log.debug("simulation overran: skipping %d steps", due - MAX_CATCH_UP)
                next_step += (due - MAX_CATCH_UP) * period
                due = MAX_CATCH_UP
            for _ in range(due):
                state, out = tick(vehicle, state, flow, now, dt, moored=moored)
                dispatch(out)
                next_step += period
                steps += 1
    dropped = sum(port.dropped for port in ports)
    if dropped:
        log.warning(
            "boat %s dropped %d samples or datagrams it could not keep up with", boat_id, dropped
        )
    log.info(
        "boat %s stopped at (%.2f, %.2f) t=%.1f s: effort %.4f m^2/s, motors on %.1f s, "
        "%d uploads; bad frames %d; rejected %s",
        boat_id,
        state.x,
        state.y,
        state.t,
        state.effort,
        state.motor_time,
        vehicle.uploads_completed,
        sum(port.bad for port in ports),
        dict(vehicle.rejections.counts),
    )
    return 0
