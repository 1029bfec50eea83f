"""Attacks on a running swarm that need no malformed byte, for ``swarm bench soak``.

Each attack is what an insider or an unlucky operator can do with the fleet's own keys and
messages (issue: "hold under a hostile world"): valid observation batches at far-future
times, a forged world truth with a huge step, floods of garbage, of presence tokens and of
large queries, and a fusion that stops for seconds (SIGSTOP). Every attack is bounded in
time and count and talks only to the scenario's router (loopback).

An attack is a function ``(target, stop) -> dict`` that runs to its end (or until
``stop``) and returns what it did; ``ATTACKS`` lists them with the bar the soak judges
their window by (swarm.app.soak_analysis). The soak calls them between its kills.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.wire import keys, schemas

FUTURE_BATCHES = 7  # more distinct times than the fusion's window holds open (5 by default)
FUTURE_AHEAD_S = 1e6  # world seconds ahead of now: "far future"
FORGED_STEP = 2**62
FLOOD_SECONDS = 5.0
GARBAGE = b"\xde\xad\xbe\xef" * 4  # 16 bytes, not msgpack of any message
FAKE_TOKENS = 1000
QUERY_THREADS = 4
QUERY_POINTS = 100_000
QUERY_SECONDS = 10.0
STALL_SECONDS = 5.0
INTRUDER = "intruder"


@dataclass
class Target:
    """What an attack needs of the running swarm."""

    session: Any  # an open zenoh session on the scenario's router
    world_t: Callable[[], float | None]  # the latest world time heard
    observers: Mapping[str, tuple[float, float, float, float]]  # id -> field of view
    fusion_pid: Callable[[], int | None]  # the fusion process now running (None: none)
    rng: np.random.Generator
    zenoh_args: tuple[str, ...] = ()  # a process of the attacker's own connects with these


@dataclass(frozen=True)
class AttackKind:
    run: Callable[[Target, threading.Event], dict[str, Any]]
    summary: str
    seconds: float  # how long it runs
    # The bar its window is judged by: "kept" (at least 95% of the window's updates
    # published), "latency" (that and p95 latency under twice the quiet value), or "none
    # lost" (every update of the window published, late or not).
    bar: str


def _points_in(fov: tuple[float, float, float, float], n: int, rng: np.random.Generator):
    xmin, xmax, ymin, ymax = fov
    return np.column_stack([rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)])


def future_times(target: Target, stop: threading.Event) -> dict[str, Any]:
    """Valid batches from a real observer's id at distinct far-future times (an insider
    with that observer's certificate could send the same)."""
    observer, fov = next(iter(target.observers.items()))
    now = target.world_t() or 0.0
    publisher = target.session.declare_publisher(keys.observations_key(observer))
    try:
        for k in range(FUTURE_BATCHES):
            ids = np.arange(10, dtype=np.int64)
            batch = schemas.ObservationBatch(
                observer=observer,
                seq=2**40 + k,
                t=now + FUTURE_AHEAD_S + k,
                stamp=time.time(),
                ids=ids,
                positions=_points_in(fov, ids.size, target.rng),
                field_of_view=fov,
            )
            publisher.put(batch.to_bytes(), encoding=schemas.ENCODING)
    finally:
        publisher.undeclare()
    return {"observer": observer, "batches": FUTURE_BATCHES, "ahead_s": FUTURE_AHEAD_S}


def forged_step(target: Target, stop: threading.Event) -> dict[str, Any]:
    """One world truth with step 2**62: a jump no real world makes in one sample."""
    now = target.world_t() or 0.0
    fov = next(iter(target.observers.values()))
    ids = np.arange(10, dtype=np.int64)
    truth = schemas.WorldTruth(
        t=now + 0.1, step=FORGED_STEP, ids=ids, positions=_points_in(fov, ids.size, target.rng)
    )
    target.session.put(keys.WORLD_TRUTH_KEY, truth.to_bytes(), encoding=schemas.ENCODING)
    return {"step": FORGED_STEP}


def put_garbage(session: Any, seconds: float) -> int:
    """16-byte garbage as fast as this client can send, for ``seconds``, on a key of its
    own (an observer id nobody runs); the count sent."""
    publisher = session.declare_publisher(keys.observations_key(INTRUDER))
    sent = 0
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            for _ in range(1000):
                publisher.put(GARBAGE)
            sent += 1000
    finally:
        publisher.undeclare()
    return sent


def garbage_flood(target: Target, stop: threading.Event) -> dict[str, Any]:
    """put_garbage for FLOOD_SECONDS from a process of its own at the lowest priority: an
    attacker on another machine takes none of this one's CPU, and in the soak's process it
    would also hold the interpreter its monitor stamps receive times with."""
    done = subprocess.run(
        [sys.executable, "-m", "swarm.app.attacks", "garbage_flood", *target.zenoh_args],
        capture_output=True,
        text=True,
        timeout=FLOOD_SECONDS + 60.0,
        preexec_fn=lambda: os.nice(19),
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(f"the flooding process failed: {done.stderr.strip()[-300:]}")
    sent = int(json.loads(done.stdout.strip().splitlines()[-1])["messages"])
    return {"messages": sent, "rate_per_s": round(sent / FLOOD_SECONDS)}


def presence_flood(target: Target, stop: threading.Event) -> dict[str, Any]:
    """FAKE_TOKENS observer presence tokens held for FLOOD_SECONDS, then dropped."""
    liveliness = target.session.liveliness()
    tokens = [
        liveliness.declare_token(keys.presence_key("observer", f"fake{k:04d}"))
        for k in range(FAKE_TOKENS)
    ]
    try:
        stop.wait(FLOOD_SECONDS)
    finally:
        for token in tokens:
            token.undeclare()
    return {"tokens": len(tokens)}


def query_flood(target: Target, stop: threading.Event) -> dict[str, Any]:
    """QUERY_THREADS clients asking for labels at QUERY_POINTS points, back to back, for
    QUERY_SECONDS (what a read-only certificate may do)."""
    fov = next(iter(target.observers.values()))
    payload = schemas.SetsQuery(points=_points_in(fov, QUERY_POINTS, target.rng)).to_bytes()
    end = time.monotonic() + QUERY_SECONDS
    counts = {"queries": 0, "replies": 0}
    lock = threading.Lock()

    def ask() -> None:
        while time.monotonic() < end and not stop.is_set():
            replies = list(target.session.get(keys.FUSION_QUERY_KEY, payload=payload, timeout=5.0))
            with lock:
                counts["queries"] += 1
                counts["replies"] += sum(1 for r in replies if r.ok is not None)

    threads = [threading.Thread(target=ask, daemon=True) for _ in range(QUERY_THREADS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(QUERY_SECONDS + 10.0)
    return {**counts, "points": QUERY_POINTS, "threads": QUERY_THREADS}


def stall_fusion(target: Target, stop: threading.Event) -> dict[str, Any]:
    """The fusion stopped (SIGSTOP) for STALL_SECONDS, then continued: a hung process."""
    pid = target.fusion_pid()
    if pid is None:
        return {"skipped": "no fusion running"}
    os.kill(pid, signal.SIGSTOP)
    try:
        stop.wait(STALL_SECONDS)
    finally:
        os.kill(pid, signal.SIGCONT)
    return {"pid": pid, "stopped_s": STALL_SECONDS}


ATTACKS: dict[str, AttackKind] = {
    "future_times": AttackKind(
        future_times, f"{FUTURE_BATCHES} valid batches far in the future", 0.0, "kept"
    ),
    "forged_step": AttackKind(forged_step, "a world truth with step 2**62", 0.0, "kept"),
    "garbage_flood": AttackKind(
        garbage_flood, f"16-byte garbage, {FLOOD_SECONDS:g} s flat out", FLOOD_SECONDS, "latency"
    ),
    "presence_flood": AttackKind(
        presence_flood,
        f"{FAKE_TOKENS} fake presence tokens for {FLOOD_SECONDS:g} s",
        FLOOD_SECONDS,
        "latency",
    ),
    "query_flood": AttackKind(
        query_flood,
        f"{QUERY_THREADS} x {QUERY_POINTS:,}-point queries for {QUERY_SECONDS:g} s",
        QUERY_SECONDS,
        "latency",
    ),
    "stall_fusion": AttackKind(
        stall_fusion, f"fusion SIGSTOP for {STALL_SECONDS:g} s", STALL_SECONDS, "none lost"
    ),
}


def parse_attacks(text: str) -> tuple[str, ...]:
    """``all``, ``none`` or a comma-separated list of ATTACKS names; ValueError naming an
    unknown one."""
    text = text.strip()
    if text in ("", "none"):
        return ()
    if text == "all":
        return tuple(ATTACKS)
    names = tuple(name.strip() for name in text.split(","))
    unknown = [name for name in names if name not in ATTACKS]
    if unknown:
        raise ValueError(
            f"unknown attack {', '.join(unknown)}; expected all, none or some of "
            f"{', '.join(ATTACKS)}"
        )
    return names


def main(argv: list[str] | None = None) -> int:
    """``python -m swarm.app.attacks garbage_flood ZENOH_FLAGS``: the flood of garbage_flood,
    as a process of its own; prints its count as JSON."""
    from swarm.wire.config import add_zenoh_arguments, zenoh_config
    from swarm.wire.session import open_session

    parser = argparse.ArgumentParser(prog="python -m swarm.app.attacks")
    parser.add_argument("attack", choices=("garbage_flood",))
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    with open_session(zenoh_config(args)) as session:
        sent = put_garbage(session, FLOOD_SECONDS)
    sys.stdout.write(json.dumps({"messages": sent}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
