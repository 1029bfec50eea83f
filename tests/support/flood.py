"""A hostile client for the flood tests, run as its own process (``python flood.py ...``):
puts garbage on one key as fast as it can, or declares many presence tokens, or sends
large queries, for a bounded count and time. Loopback only; multicast scouting off.

It prints ``flood ready`` once connected, then ``flood done: <n> in <s> s`` and exits 0.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make ``support`` and the repo importable
    sys.path[:0] = [
        str(Path(__file__).resolve().parents[1]),
        str(Path(__file__).resolve().parents[2]),
    ]

import numpy as np
import zenoh

from support.network import client_config

TOKENS_GONE_S = 2.0  # after tokens are dropped: the fusion has seen them leave (0.5 s grace)


def put_garbage(
    session: zenoh.Session, key: str, count: int, size: int, seconds: float, rate: float
) -> int:
    """Garbage puts in batches of 1,000 at ``rate`` a second (0: as fast as it can)."""
    publisher = session.declare_publisher(key)
    payload = (bytes(range(256)) * (size // 256 + 1))[:size]
    started = time.monotonic()
    deadline = started + seconds
    sent = 0
    while sent < count and time.monotonic() < deadline:
        for _ in range(1000):
            publisher.put(payload)
        sent += 1000
        if rate > 0:  # paced: the next batch when it is due
            time.sleep(max(0.0, started + sent / rate - time.monotonic()))
    return sent


def declare_tokens(session: zenoh.Session, prefix: str, count: int, seconds: float) -> int:
    tokens = [session.liveliness().declare_token(f"{prefix}{i}") for i in range(count)]
    print("flood tokens declared", flush=True)
    time.sleep(seconds)  # the tokens must stay alive for the attack to last
    for token in tokens:
        token.undeclare()
    return len(tokens)


def big_queries(session: zenoh.Session, key: str, points: int, seconds: float, at_once: int) -> int:
    from swarm.wire.schemas import SetsQuery

    rng = np.random.default_rng(0)
    payload = SetsQuery(points=rng.uniform(0, 1, (points, 2)) * [2, 1]).to_bytes()
    deadline = time.monotonic() + seconds
    sent = 0
    while time.monotonic() < deadline:
        pending = [session.get(key, payload=payload, timeout=5.0) for _ in range(at_once)]
        for replies in pending:
            for _ in replies:
                pass
        sent += at_once
    return sent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("endpoint")
    parser.add_argument("mode", choices=("put", "tokens", "queries"))
    parser.add_argument("key")
    parser.add_argument("--count", type=int, default=1_000_000)
    parser.add_argument("--size", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--at-once", type=int, default=4)
    parser.add_argument("--rate", type=float, default=0.0, help="puts a second (0: no limit)")
    parser.add_argument("--nice", type=int, default=0, help="run this much lower in priority")
    parser.add_argument(
        "--tokens-before",
        metavar="PREFIX",
        help="put only: first declare --tokens presence tokens under PREFIX for a second, "
        "drop them and wait TOKENS_GONE_S (the presence flood that came before a flood)",
    )
    parser.add_argument("--tokens", type=int, default=1000)
    args = parser.parse_args(argv)
    if args.nice:  # an attacker on another machine would not take this one's CPU
        os.nice(args.nice)
    with zenoh.open(client_config(args.endpoint)) as session:
        print("flood ready", flush=True)
        started = time.monotonic()
        if args.mode == "put":
            if args.tokens_before:  # within the --seconds the attack lasts
                declare_tokens(session, args.tokens_before, args.tokens, 1.0)
                time.sleep(TOKENS_GONE_S)
            seconds = args.seconds - (time.monotonic() - started)
            n = put_garbage(session, args.key, args.count, args.size, seconds, args.rate)
        elif args.mode == "tokens":
            n = declare_tokens(session, args.key, args.count, args.seconds)
        else:
            n = big_queries(session, args.key, args.count, args.seconds, args.at_once)
        print(f"flood done: {n} in {time.monotonic() - started:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
