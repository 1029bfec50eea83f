"""`swarm mission`: upload, download, clear a vehicle's mission, or set its current item.

``swarm mission upload URL FILE`` (URL: a pymavlink URL or ``zenoh:BOAT_ID``; FILE: QGC
WPL or ``.plan``), ``download``, ``clear``, ``set-current``; ``--signing-key`` signs.
Exit status: 0 done, 1 the vehicle refused or did not answer, 2 bad arguments or file
(docs/planning.md)."""

from __future__ import annotations

import argparse
import logging
import time
from contextlib import ExitStack

from planner import ground, links
from planner.mission_files import Mission, MissionFileError, read_mission, write_mission
from swarm.wire.links import mavlink_url
from swarm.wire.signing import SigningKey, SigningKeyError, load_key

log = logging.getLogger(__name__)

ZENOH_SCHEME = "zenoh:"


def _url(text: str) -> str:
    """A pymavlink URL (checked: a bad one is a usage error) or ``zenoh:BOAT_ID``."""
    return text if text.startswith(ZENOH_SCHEME) else mavlink_url(text)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.wire.config import add_zenoh_arguments

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--system-id", type=int, help="the vehicle's MAVLink system id (default: first heard)"
    )
    common.add_argument(
        "--wait",
        type=float,
        default=15.0,
        metavar="SECONDS",
        help="seconds to wait for the vehicle's heartbeat (default: 15)",
    )
    common.add_argument(
        "--timeout",
        type=float,
        default=ground.DEFAULT_TIMEOUT,
        metavar="SECONDS",
        help=f"seconds to wait for each answer before sending again "
        f"(default: {ground.DEFAULT_TIMEOUT})",
    )
    common.add_argument(
        "--retries",
        type=int,
        default=ground.DEFAULT_RETRIES,
        help=f"re-sends before giving up (default: {ground.DEFAULT_RETRIES})",
    )
    common.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing key file (swarm.wire.signing): sign what is sent, accept only "
        "frames signed with it (default: no signing)",
    )
    common.add_argument(
        "--source-system",
        type=int,
        default=links.GCS_SYSTEM,
        help=f"this ground station's system id (default: {links.GCS_SYSTEM})",
    )
    add_zenoh_arguments(common)
    url_help = "pymavlink URL (udpin:127.0.0.1:14550, udpout:..., tcp:...) or zenoh:BOAT_ID"
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    upload = sub.add_parser("upload", parents=[common], help="send FILE's mission to the vehicle")
    upload.add_argument("url", type=_url, metavar="URL", help=url_help)
    upload.add_argument("file", metavar="FILE", help="mission file (.plan or QGC WPL 110)")
    download = sub.add_parser(
        "download", parents=[common], help="save the vehicle's mission to FILE"
    )
    download.add_argument("url", type=_url, metavar="URL", help=url_help)
    download.add_argument("file", metavar="FILE", help="mission file (.plan or QGC WPL 110)")
    clear = sub.add_parser("clear", parents=[common], help="clear the vehicle's mission")
    clear.add_argument("url", type=_url, metavar="URL", help=url_help)
    current = sub.add_parser(
        "set-current", parents=[common], help="make item SEQ the one the vehicle runs"
    )
    current.add_argument("url", type=_url, metavar="URL", help=url_help)
    current.add_argument("seq", type=int, metavar="SEQ", help="mission item index")


def _open_link(
    args: argparse.Namespace, stack: ExitStack, signing_key: SigningKey | None
) -> links.Link:
    if args.url.startswith(ZENOH_SCHEME):
        from swarm.wire import keys
        from swarm.wire.config import zenoh_config
        from swarm.wire.session import open_session

        boat_id = keys.validate_id(args.url[len(ZENOH_SCHEME) :], "boat id")
        session = stack.enter_context(open_session(zenoh_config(args)))
        link: links.Link = links.ZenohLink(
            session, boat_id, args.source_system, signing_key=signing_key
        )
    else:
        link = links.MavutilLink(args.url, args.source_system, signing_key=signing_key)
    stack.callback(link.close)
    return link


def run(args: argparse.Namespace) -> int:
    from swarm.wire.config import ConfigError
    from swarm.wire.keys import KeyExprError
    from swarm.wire.session import SessionError

    mission: Mission | None = None
    signing_key: SigningKey | None = None
    try:
        if args.signing_key:
            signing_key = load_key(args.signing_key)
            log.info("signing with key %s from %s", signing_key.fingerprint, args.signing_key)
        if args.action == "upload":
            mission = read_mission(args.file)
    except (MissionFileError, SigningKeyError) as exc:
        log.error("%s", exc)
        return 2
    try:
        with ExitStack() as stack:
            link = _open_link(args, stack, signing_key)
            station = ground.GroundStation(
                link, target_system=args.system_id, timeout=args.timeout, retries=args.retries
            )
            vehicle = station.wait_vehicle(args.wait)
            started = time.monotonic()
            if args.action == "upload":
                assert mission is not None
                count = station.upload(mission.items)
                log.info(
                    "uploaded %d items from %s to system %d in %.2f s",
                    count,
                    args.file,
                    vehicle.system,
                    time.monotonic() - started,
                )
            elif args.action == "download":
                items = station.download()
                write_mission(args.file, Mission(items, home=station.home))
                log.info(
                    "downloaded %d items from system %d to %s in %.2f s",
                    len(items),
                    vehicle.system,
                    args.file,
                    time.monotonic() - started,
                )
            elif args.action == "clear":
                station.clear()
                log.info("cleared the mission of system %d", vehicle.system)
            else:
                station.set_current(args.seq)
                log.info("system %d now runs item %d", vehicle.system, args.seq)
    except (ground.MissionError, links.LinkError) as exc:
        log.error("%s", exc)
        return 1
    except (MissionFileError, ConfigError, KeyExprError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    return 0
