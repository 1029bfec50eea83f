"""`swarm crowd-live`: the crowd service's command line (the service is
estimator.services.crowd_live)."""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path

from estimator.compiled import warm_up
from estimator.crowd import CrowdMonitor
from estimator.crowd.cli import add_protocol_arguments, settings_from_args
from estimator.services.crowd_live import CrowdService, estimate_dict
from swarm.wire import keys
from swarm.wire.config import ConfigError, add_zenoh_arguments, zenoh_config
from swarm.wire.jsonio import write_json
from swarm.wire.session import (
    SessionError,
    StatusLogger,
    StopSignal,
    open_session,
    run_until_signal,
)

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default="crowd", help="service id (default: crowd)")
    parser.add_argument("--dt", type=float, default=0.4, help="annotation step, s")
    add_protocol_arguments(parser, single_window=False)
    parser.add_argument("--out", type=Path, metavar="FILE.json", help="latest estimate at exit")
    parser.add_argument(
        "--end-grace",
        type=float,
        default=1.0,
        help="seconds without data, once every observer left, before the last bin closes",
    )
    parser.add_argument(
        "--exit-when-done", action="store_true", help="exit 0 once the data has ended"
    )
    parser.add_argument("--status-every", type=float, default=5.0, help="seconds")
    add_zenoh_arguments(parser)


def write_result(path: Path, service: CrowdService) -> None:
    latest = service.latest
    out = {
        "service": service.process_id,
        "latest": None if latest is None else estimate_dict(latest),
        "stats": service.stats(),
        "settings": {**service.monitor.settings.to_dict(), "dt": service.monitor.dt},
    }
    write_json(path, out, indent=1)


def run(args: argparse.Namespace) -> int:
    try:
        keys.validate_id(args.id, "--id")
        settings = settings_from_args(args)
        for name in ("end_grace", "status_every"):
            value = getattr(args, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
        monitor = CrowdMonitor(settings, args.dt)
        conf = zenoh_config(args)
    except (ValueError, ConfigError) as exc:  # bad flags: usage errors
        log.error("%s", exc)
        return 2
    warm_up()  # the compiled passes, before the first window's fit waits for them
    ok = True
    try:
        with StopSignal() as stop, open_session(conf) as session:
            service = CrowdService(session, monitor, process_id=args.id, end_grace=args.end_grace)
            try:
                service.start()
                log.info(
                    "crowd %s ready (bins of %g s, window %d bins, decay %g)",
                    args.id,
                    settings.bin_seconds(args.dt),
                    settings.window,
                    settings.decay,
                )
                status = StatusLogger(service, log)
                next_status = [time.monotonic() + args.status_every]

                def tick() -> None:
                    if args.exit_when_done and service.done.is_set():
                        log.info("data ended: exiting")
                        stop.set()
                        return
                    if time.monotonic() >= next_status[0]:
                        next_status[0] += args.status_every
                        status()

                run_until_signal(tick, period=0.1, stop=stop)
            finally:
                service.close()
                log.info("%s", service.status_line())
                if args.out is not None:
                    try:
                        write_result(args.out, service)
                    except OSError as exc:
                        log.error("cannot write --out %s: %s", args.out, exc)
                        ok = False
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    log.info("crowd %s stopped", args.id)
    return 0 if ok else 1
