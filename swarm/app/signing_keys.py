"""`swarm signing new FILE` / `swarm signing show FILE`: MAVLink 2 signing key files
(the format is in swarm.wire.signing)."""

from __future__ import annotations

import argparse
import logging

from swarm.wire.signing import SigningKeyError, load_key, write_key_file

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    new = sub.add_parser("new", help="write a new key file (a random passphrase, mode 0600)")
    new.add_argument("file", metavar="FILE")
    new.add_argument(
        "--passphrase", help="use this passphrase instead of a random one (8+ characters)"
    )
    new.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    show = sub.add_parser("show", help="check a key file and log its fingerprint")
    show.add_argument("file", metavar="FILE")


def run(args: argparse.Namespace) -> int:
    try:
        if args.action == "new":
            key = write_key_file(args.file, args.passphrase, overwrite=args.force)
            log.info("wrote %s (key %s)", args.file, key.fingerprint)
        else:
            key = load_key(args.file)
            log.info("%s: key %s", args.file, key.fingerprint)
    except SigningKeyError as exc:
        log.error("%s", exc)
        return 2
    return 0
