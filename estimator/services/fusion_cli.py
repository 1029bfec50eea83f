"""`swarm fusion`: the fusion service's command line (the service is
estimator.services.fusion; docs/fusion.md has the flags' background)."""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from pathlib import Path

import zenoh

from estimator.assembly import REFERENCE_PATIENCE, SnapshotAssembler
from estimator.checkpoint import CheckpointError, FusionCheckpoint, check_compatible
from estimator.checkpoint import load as load_checkpoint
from estimator.checks import positive_int, positive_number
from estimator.compiled import warm_up
from estimator.fuser import Fuser, summarise_ms
from estimator.kernels import KERNELS
from estimator.online import OnlineCoherentSets
from estimator.services.checkpoints import CheckpointWriter
from estimator.services.fusion import FusionService
from estimator.services.limits import add_limit_arguments, limits_from_args
from estimator.services.shards import (
    CATCH_UP_AFTER,
    SKIP_AFTER,
    ReducerLoop,
    RemoteShard,
    ShardError,
    ShardFuser,
    ShardHost,
    ShardProgress,
    parse_shard,
    serve_shard_queries,
    shard_id,
    shard_key,
    zenoh_caller,
)
from estimator.set_count import AUTO, PATIENCE
from estimator.solvers import PRECISIONS, SOLVERS
from swarm.wire import keys, schemas
from swarm.wire.budgets import SourceBudgets
from swarm.wire.config import ConfigError, add_zenoh_arguments, zenoh_config
from swarm.wire.jsonio import write_json
from swarm.wire.presence import declare_presence
from swarm.wire.rejects import LogThrottle
from swarm.wire.session import (
    SessionError,
    StatusLogger,
    StopSignal,
    open_session,
    run_until_signal,
    undeclare,
)

log = logging.getLogger(__name__)


def make_estimator(args: argparse.Namespace) -> OnlineCoherentSets:
    """The estimator the flags ask for; ValueError naming the flag when one is wrong."""
    n_sets = largest_count(args)
    positive_number("--sigma", args.sigma)
    positive_number("--eps", args.eps)
    n_features = positive_int("--n-features", args.n_features)
    if args.n_sets == AUTO and n_features <= n_sets:  # the gap after --max-sets is solved
        raise ValueError(
            f"--n-features ({n_features}) must exceed --max-sets ({n_sets}) with --n-sets auto"
        )
    if n_features < n_sets:
        raise ValueError(f"--n-features ({n_features}) must be at least --n-sets ({n_sets})")
    period = None
    if args.period_x is not None:
        period = (positive_number("--period-x", args.period_x), None)
    return OnlineCoherentSets(
        n_sets=args.n_sets,
        max_sets=args.max_sets,
        count_patience=args.count_patience,
        kernel=args.kernel,
        sigma=args.sigma,
        eps=args.eps,
        scale_eps=not args.no_scale_eps,
        centre=args.centre,
        period=period,
        solver=args.solver,
        n_features=n_features,
        precision=args.precision,
        random_state=args.seed,
    )


def n_sets_arg(text: str) -> int | str:
    """--n-sets: a positive integer or "auto"."""
    if text == AUTO:
        return AUTO
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f'expected a positive integer or "auto", got {text!r}'
        ) from None


def largest_count(args: argparse.Namespace) -> int:
    """The most sets the flags allow: --n-sets, or --max-sets with --n-sets auto (checked)."""
    if args.n_sets == AUTO:
        count = positive_int("--max-sets", args.max_sets)
        if count < 2:
            raise ValueError(f"--max-sets must be at least 2, got {count}")
        positive_int("--count-patience", args.count_patience)
        return count
    return positive_int("--n-sets", args.n_sets)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default="fusion", help="presence id (default: fusion)")
    est = parser.add_argument_group("estimator")
    est.add_argument(
        "--n-sets",
        type=n_sets_arg,
        default=3,
        metavar="COUNT",
        help='coherent sets, or "auto": chosen from the spectrum after every update, '
        "between 2 and --max-sets; the sets message carries the count (default: 3)",
    )
    est.add_argument(
        "--max-sets",
        type=int,
        default=10,
        metavar="COUNT",
        help="with --n-sets auto: the largest count (default: 10)",
    )
    est.add_argument(
        "--count-patience",
        type=int,
        default=PATIENCE,
        metavar="UPDATES",
        help="with --n-sets auto: updates in a row a new count must win before it is "
        f"taken (default: {PATIENCE})",
    )
    est.add_argument("--kernel", choices=KERNELS, default="gaussian", help="(default: gaussian)")
    # Not OnlineCoherentSets()'s sigma 1.0 and eps 1e-3, neutral choices for data of any
    # scale: the service's defaults are the double gyre's of Table I (its domain is 2 x 1).
    est.add_argument(
        "--sigma",
        type=float,
        default=0.75,
        help="Gaussian bandwidth, in the flow's length unit (default: 0.75, the double "
        "gyre's; OnlineCoherentSets() has 1.0)",
    )
    est.add_argument(
        "--eps",
        type=float,
        default=1e-5,
        help="regulariser (default: 1e-5, the paper's n * eps on the double gyre; "
        "OnlineCoherentSets() has 1e-3)",
    )
    est.add_argument(
        "--no-scale-eps",
        action="store_true",
        help="regularise with eps, not n * eps (the d3s/deeptime convention)",
    )
    est.add_argument("--centre", action="store_true", help="centre the Gram matrices")
    est.add_argument("--solver", choices=SOLVERS, default="nystrom", help="(default: nystrom)")
    est.add_argument("--n-features", type=int, default=100, help="Nystrom landmarks")
    est.add_argument(
        "--period-x", type=float, metavar="P", help="the domain wraps in x with period P"
    )
    est.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="single",
        help="floating type of the Nystrom solver's n x m blocks (default: single)",
    )
    est.add_argument("--seed", type=int, default=0, help="landmarks and k-means seed")
    sh = parser.add_argument_group("sharding (docs/sharding.md)")
    sh.add_argument(
        "--shard",
        metavar="I/N",
        help="run as shard I of N: fuse only the particles whose id modulo N is I and "
        "answer the reducer (--reduce N) on fleet/fusion/<id>-shard-I-of-N/shard; "
        "publishes no sets",
    )
    sh.add_argument(
        "--reduce",
        type=int,
        metavar="N",
        help="run as the reducer of N shards (--shard I/N, the same --id and estimator "
        "flags): add their sums, solve, publish the sets",
    )
    sh.add_argument(
        "--poll",
        type=float,
        default=0.02,
        metavar="SECONDS",
        help="the reducer asks its shards for new snapshots this often (default: 0.02)",
    )
    sh.add_argument(
        "--catch-up-after",
        type=float,
        default=CATCH_UP_AFTER,
        metavar="SECONDS",
        help="a world time on some shards only: the reducer asks the others to fetch it "
        "from the sensors' history after this long without their progress "
        f"(default: {CATCH_UP_AFTER:g})",
    )
    sh.add_argument(
        "--skip-after",
        type=float,
        default=SKIP_AFTER,
        metavar="SECONDS",
        help="and skips it for every shard (logged, counted) after this long without "
        f"(default: {SKIP_AFTER:g})",
    )
    asm = parser.add_argument_group("assembly")
    asm.add_argument(
        "--window",
        type=int,
        default=5,
        help="a time is released once messages for more than this many later world times "
        "came (or every live source reported; default: 5)",
    )
    asm.add_argument(
        "--min-observed",
        type=int,
        default=10,
        help="skip snapshots with fewer tracked particles observed (default: 10)",
    )
    asm.add_argument(
        "--reference-patience",
        type=int,
        default=REFERENCE_PATIENCE,
        metavar="N",
        help="the reference (the tracked particles) must hold every live source; after N "
        "snapshots that miss one, take the best of them anyway (1: the first snapshot; "
        f"default: {REFERENCE_PATIENCE})",
    )
    ck = parser.add_argument_group("checkpoints")
    ck.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="save the learned state to FILE (atomically) and, when FILE exists at start, "
        "resume from it and replay the sensors' history after it (a shard saves its "
        "reference there and its progress beside it; its reducer restores the rest)",
    )
    ck.add_argument(
        "--fresh",
        action="store_true",
        help="a checkpoint that cannot be resumed (damaged, of other flags, or of another "
        "world than the running one) is set aside as FILE.stale-<time> and the service "
        "starts afresh, instead of exiting 1",
    )
    ck.add_argument(
        "--checkpoint-every",
        type=int,
        default=10,
        metavar="N",
        help="snapshots fused between checkpoints (default: 10; also one after the "
        "reference and one at exit)",
    )
    ck.add_argument(
        "--history-wait",
        type=float,
        default=2.0,
        metavar="SECONDS",
        help="on resuming, wait at most S s to hear every live sensor before asking for "
        "their history (default: 2)",
    )
    add_limit_arguments(parser)
    parser.add_argument(
        "--out", type=Path, metavar="FILE.json", help="write the counters here at exit (JSON)"
    )
    parser.add_argument(
        "--status-every", type=float, default=5.0, help="seconds between status lines"
    )
    add_zenoh_arguments(parser)


def check_args(args: argparse.Namespace) -> None:
    if args.window < 0:
        raise ValueError(f"--window must be >= 0, got {args.window}")
    if args.reference_patience < 1:
        raise ValueError(f"--reference-patience must be >= 1, got {args.reference_patience}")
    most = largest_count(args)
    if args.min_observed < most:
        flag = "--max-sets" if args.n_sets == AUTO else "--n-sets"
        raise ValueError(
            f"--min-observed ({args.min_observed}) must be at least {flag} ({most}): "
            "the estimator needs as many particles as sets"
        )
    positive_number("--status-every", args.status_every)
    if args.shard is not None and args.reduce is not None:
        raise ValueError("--shard and --reduce exclude each other")
    if args.shard is not None or args.reduce is not None:
        if args.solver != "nystrom":
            raise ValueError("a sharded fusion needs --solver nystrom")
        if args.n_sets == AUTO:
            raise ValueError("a sharded fusion needs a fixed --n-sets (not auto)")
        if args.checkpoint is not None and args.reduce is not None:
            raise ValueError("--checkpoint is not supported with --reduce")
    if args.shard is not None:
        parse_shard(args.shard)
    if args.reduce is not None and args.reduce < 1:
        raise ValueError(f"--reduce must be >= 1, got {args.reduce}")
    positive_number("--poll", args.poll)
    positive_number("--catch-up-after", args.catch_up_after)
    if not args.skip_after >= args.catch_up_after:
        raise ValueError(
            f"--skip-after ({args.skip_after:g}) must be at least --catch-up-after "
            f"({args.catch_up_after:g})"
        )
    positive_int("--checkpoint-every", args.checkpoint_every)
    if not (math.isfinite(args.history_wait) and args.history_wait >= 0):
        raise ValueError(f"--history-wait must be a number >= 0, got {args.history_wait}")
    if args.checkpoint is not None:
        folder = args.checkpoint.resolve().parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise ValueError(f"--checkpoint: cannot write into {str(folder)!r}")
    if args.out is not None:
        folder = args.out.resolve().parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise ValueError(f"--out: cannot write into {str(folder)!r}")


def set_aside(path: Path) -> Path:
    """Rename a checkpoint that will not be resumed to ``<name>.stale-<unix time>`` beside
    it (kept for a post-mortem, never overwritten)."""
    aside = path.with_name(f"{path.name}.stale-{int(time.time())}")
    path.replace(aside)
    return aside


def refuse_checkpoint(args: argparse.Namespace, problem: str) -> bool:
    """A checkpoint that will not be resumed: True (set aside, start afresh) with
    ``--fresh``, else False after one line saying what to do."""
    if not args.fresh:
        log.error("%s; not resuming from it (start with --fresh to set it aside)", problem)
        return False
    try:
        aside = set_aside(args.checkpoint)
    except OSError as exc:
        log.error("%s; cannot set it aside: %s", problem, exc.strerror or exc)
        return False
    log.warning("%s; set aside as %s, starting afresh (--fresh)", problem, aside)
    return True


def run(args: argparse.Namespace) -> int:
    try:
        keys.validate_id(args.id, "--id")
        check_args(args)
        make_estimator(args)
        budgets = limits_from_args(args)
        conf = zenoh_config(args)
    except (ValueError, ConfigError) as exc:  # KeyExprError is a ValueError: usage errors
        log.error("%s", exc)
        return 2
    if args.reduce is not None:
        try:
            return serve_reducer(args, conf)
        except SessionError as exc:
            log.error("%s", exc)
            return 1
    resume = None
    if args.checkpoint is not None and args.checkpoint.exists() and args.shard is None:
        try:
            checkpoint = load_checkpoint(args.checkpoint)
            check_compatible(checkpoint, make_estimator(args), args.checkpoint)
            resume = checkpoint, checkpoint.build_estimator(args.checkpoint)
        except CheckpointError as exc:
            if not refuse_checkpoint(args, str(exc)):
                return 1
        else:
            log.info(
                "resuming from checkpoint %s: t=%g, %d snapshots fused, %d particles tracked",
                args.checkpoint,
                checkpoint.t,
                checkpoint.fused,
                checkpoint.tracked_ids.size,
            )
    try:
        code, problem = serve(args, conf, budgets, resume)
        if problem is not None:  # the running world is not the checkpoint's
            if not refuse_checkpoint(args, f"checkpoint {args.checkpoint}: {problem}"):
                return 1
            code, _ = serve(args, conf, limits_from_args(args), None)
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    log.info("fusion stopped")
    return code


def serve(
    args: argparse.Namespace,
    conf: zenoh.Config,
    budgets: tuple[SourceBudgets, SourceBudgets],
    resume: tuple[FusionCheckpoint, OnlineCoherentSets] | None,
) -> tuple[int, str | None]:
    """Run the service until a signal (or until the running world turns out not to be the
    checkpoint's): (exit code, that problem or None)."""
    estimator = make_estimator(args)
    warm_up()  # the compiled passes, before the first update waits for them
    assembler = SnapshotAssembler(
        args.window,
        min_observed=args.min_observed,
        reference_patience=args.reference_patience,
    )
    fuser = Fuser(estimator)
    host: ShardHost | None = None
    process_id = args.id
    if args.shard is not None:
        shard, n_shards = parse_shard(args.shard)
        host = ShardHost(estimator, shard, n_shards)
        fuser = ShardFuser(estimator, host)
        process_id = shard_id(args.id, shard, n_shards)
    ok = True
    with StopSignal() as stop, open_session(conf) as session:
        writer = None
        if args.checkpoint is not None and host is None:
            writer = CheckpointWriter(args.checkpoint, args.checkpoint_every)
        if args.checkpoint is not None and host is not None:
            progress = ShardProgress(args.checkpoint)
            try:
                saved = progress.load()
            except ValueError as exc:
                log.error("%s", exc)
                return 1, None
            host.on_reference, host.on_commit = progress.save_reference, progress.save_progress
            if saved is not None:
                host.restore_from(saved[0])
                resume = saved[1], estimator
                log.info("resuming shard from %s: reference t=%g, fused up to t=%g",
                         args.checkpoint, saved[0].t, saved[1].t)  # fmt: skip
        service = FusionService(
            session,
            fuser,
            assembler,
            process_id=process_id,
            public=host is None,
            checkpoints=writer,
            history_wait=args.history_wait,
            budgets=budgets[0],
            query_budgets=budgets[1],
            stop=stop.event,
        )
        if resume is not None:
            service.resume_from(*resume)
        if host is not None:
            host.on_retrack, host.on_catch_up = service.retrack_from, service.catch_up
        calls = None
        try:
            service.start()
            if host is not None:
                calls = serve_shard_queries(session, shard_key(process_id), host, service.rejects)
            log.info(
                "fusion ready (id %s, %s sets, window %d, min observed %d)",
                process_id,
                args.n_sets,
                args.window,
                args.min_observed,
            )
            run_until_signal(StatusLogger(service, log), period=args.status_every, stop=stop)
        finally:
            if calls is not None:
                calls.close()
            service.close()
            stats = service.stats()
            log.info("%s", service.status_line())
            if args.out is not None:
                try:
                    write_json(args.out, stats, sort_keys=True)
                except OSError as exc:
                    log.error("cannot write --out %s: %s", args.out, exc)
                    ok = False
    if writer is not None and writer.final_failed:
        ok = False  # the state at exit is lost: the error says why
    return (0 if ok else 1), service.checkpoint_problem


def serve_reducer(args: argparse.Namespace, conf: zenoh.Config) -> int:
    """The reducer of ``--reduce N`` shards until a signal: poll them, fuse, publish."""
    params = make_estimator(args)
    n_shards = int(args.reduce)
    counter = {"bytes_sent": 0, "bytes_received": 0, "answers_refused": 0,
               "poll_bytes_sent": 0, "poll_bytes_received": 0}  # fmt: skip
    errors = LogThrottle(args.status_every, burst=5)
    published = 0
    with StopSignal() as stop, open_session(conf) as session:
        remotes = [
            RemoteShard(
                i,
                zenoh_caller(session, shard_key(shard_id(args.id, i, n_shards)), counter),
                int(params.n_sets),
            )
            for i in range(n_shards)
        ]
        loop = ReducerLoop(
            params, remotes, catch_up_after=args.catch_up_after, skip_after=args.skip_after
        )
        publisher = session.declare_publisher(keys.FUSION_SETS_KEY, encoding=schemas.ENCODING)
        token = declare_presence(session, "fusion", args.id)
        log.info("fusion ready (id %s, reducer of %d shards, %s sets)", args.id, n_shards,
                 args.n_sets)  # fmt: skip
        last_status = time.monotonic()
        try:
            while not stop.is_set():
                try:
                    sets = loop.poll()
                except ShardError as exc:
                    loop.counts["shard_errors"] += 1
                    if errors.allow("shard") is not None:
                        log.warning("shard call failed: %s", exc)
                    sets = None
                if sets is not None:
                    publisher.put(sets.to_bytes())
                    published += 1
                    log.info("published sets t=%g step=%d n_observed=%d eigenvalue=%.12g",
                             sets.t, sets.step, sets.n_observed, sets.eigenvalues[0])  # fmt: skip
                    continue
                if time.monotonic() - last_status > args.status_every:
                    last_status = time.monotonic()
                    log.info("status: updates=%d waiting: %s", published, loop.waiting or "-")
                stop.wait(args.poll)
        finally:
            loop.close()
            undeclare(token, publisher)
    stats = {
        **loop.counts,
        **counter,
        "updates_published": published,
        "calls_per_update": round(loop.counts["calls"] / published, 1) if published else None,
        "update_ms": summarise_ms(loop.update_ms),
        "bytes_per_update": (
            round((counter["bytes_sent"] + counter["bytes_received"]) / published)
            if published
            else None
        ),
    }
    log.info("reducer stopped: %s", stats)
    if args.out is not None:
        try:
            write_json(args.out, stats, sort_keys=True)
        except OSError as exc:
            log.error("cannot write --out %s: %s", args.out, exc)
            return 1
    return 0
