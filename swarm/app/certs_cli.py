"""`swarm certs DIR`: the certificates and access rules of a secure scenario.

``swarm certs DIR --scenario deploy/secure.toml`` makes the certificates of every process
of a scenario (and of its ``[security] extra`` identities) and writes the router's rules to
``DIR/access_control.json5`` for a router run by hand (``swarm router --acl FILE``);
``--names observer/o9 ...`` adds identities.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from swarm.app import DEPLOY, REPO_ROOT
from swarm.app import scenario as scenario_mod
from swarm.app.access import access_control_json5
from swarm.app.certs import (
    DEFAULT_DAYS,
    DEFAULT_HOSTS,
    CertError,
    Identity,
    Report,
    ensure_certificates,
    parse_identity,
    paths,
    unique_identities,
)
from swarm.wire import keys

log = logging.getLogger(__name__)

ACL_FILE = "access_control.json5"


def ensure_for_scenario(scenario: Any, *, renew: bool = False) -> Report:
    """``ensure_certificates`` for every identity of a ``[security]`` scenario, in its
    ``certs`` directory, for its router's host names; also writes the router's rules to
    ``<certs>/access_control.json5`` (for a router run by hand)."""
    security = scenario.security
    if security is None:
        raise CertError(f"scenario {scenario.name!r} has no [security] table")
    identities = scenario_mod.identities(scenario)
    report = ensure_certificates(
        security.certs, identities, hosts=scenario_mod.router_hosts(scenario), renew=renew
    )
    (security.certs / ACL_FILE).write_text(access_control_json5(identities), encoding="utf-8")
    return report


DEFAULT_SCENARIO = DEPLOY / "secure.toml"
"""The repository's secure scenario: whose processes `swarm certs DIR` certifies by default."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", type=Path, metavar="DIR", help="where the files go")
    parser.add_argument(
        "--scenario",
        type=Path,
        metavar="FILE.toml",
        help="one certificate per process of this scenario (and its [security] extra); "
        f"also writes DIR/{ACL_FILE}, the router's access control (default, without "
        f"--names: {DEFAULT_SCENARIO.relative_to(REPO_ROOT)})",
    )
    parser.add_argument(
        "--names",
        nargs="+",
        default=[],
        metavar="ROLE/ID",
        help="more identities, e.g. observer/o9 planner/planner",
    )
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="another name or address of the router the certificates are for, repeatable "
        f"(always: {', '.join(DEFAULT_HOSTS)})",
    )
    parser.add_argument(
        "--acl",
        action="store_true",
        help=f"write DIR/{ACL_FILE} for exactly the identities given (done anyway with "
        "--scenario; without it, --names only adds certificates to a deployment)",
    )
    parser.add_argument(
        "--days", type=int, default=DEFAULT_DAYS, help=f"validity (default: {DEFAULT_DAYS})"
    )
    parser.add_argument(
        "--renew", action="store_true", help="issue every certificate again (the CA is kept)"
    )


def run(args: argparse.Namespace) -> int:
    try:
        identities: list[Identity] = []
        hosts = list(args.host)
        if args.scenario is None and not args.names:
            args.scenario = DEFAULT_SCENARIO
            log.info("certificates for the processes of %s", DEFAULT_SCENARIO)
        if args.scenario is not None:
            scenario = scenario_mod.load(args.scenario)
            identities += scenario_mod.identities(scenario)
            hosts += scenario_mod.router_hosts(scenario)
            expected = None if scenario.security is None else scenario.security.certs
            if expected is not None and expected.resolve() != args.directory.resolve():
                log.warning("%s expects its certificates in %s", args.scenario, expected)
        identities += [parse_identity(text) for text in args.names]
        if not identities:
            log.error("nothing to certify: give --scenario FILE or --names ROLE/ID ...")
            return 2
        report = ensure_certificates(
            args.directory, identities, hosts=hosts, days=args.days, renew=args.renew
        )
        if args.scenario is not None or args.acl:
            acl = args.directory / ACL_FILE
            acl.write_text(access_control_json5(identities), encoding="utf-8")
            log.info("wrote %s (%d identities)", acl, len(unique_identities(identities)))
    except (CertError, keys.KeyExprError, scenario_mod.ScenarioError) as exc:
        log.error("%s", exc)
        return 2
    except OSError as exc:
        log.error("%s", exc)
        return 1
    log.info(
        "%s: CA %s; made %d certificate(s), kept %d (%s)",
        report.directory,
        "made" if report.ca_created else "kept",
        len(report.created),
        len(report.kept),
        report.backend,
    )
    for identity in report.created:
        log.info("made %s", paths(report.directory, identity).cert)
    return 0
