"""What the fuzz tests share: hypothesis settings, bad-input strategies, the inputs tally.

Settings: ``fuzz_settings(n)`` runs ``n`` examples (times ``FUZZ_SCALE``, default 1, for a
longer exploratory run: ``FUZZ_SCALE=20 pytest tests/fuzz``), with no deadline, no example
database and, unless ``FUZZ_RANDOM=1``, derandomized: CI tries the same inputs every run,
so a failure there is reproducible by running the test again.

Every input a test feeds to a decoder or a service is counted in ``TRIED`` (by target);
tests/fuzz/conftest.py prints the counts at the end of the run, and the tests assert them.
"""

from __future__ import annotations

import copy
import functools
import math
import os
from collections import Counter
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from swarm.wire import schemas

NAN, INF = math.nan, math.inf

TRIED: Counter[str] = Counter()
"""Inputs tried so far in this pytest run, by target ("schemas", "fusion service", ...)."""


def tried(target: str, count: int = 1) -> None:
    TRIED[target] += count


def scaled(examples: int) -> int:
    return max(1, round(examples * float(os.environ.get("FUZZ_SCALE", "1"))))


def fuzz_settings(examples: int, **overrides: Any) -> settings:
    """The settings profile of every fuzz test: ``examples`` (scaled) inputs, no deadline."""
    values: dict[str, Any] = dict(
        max_examples=scaled(examples),
        deadline=None,
        database=None,
        derandomize=os.environ.get("FUZZ_RANDOM") != "1",
        suppress_health_check=list(HealthCheck),
        print_blob=True,
    )
    values.update(overrides)
    return settings(**values)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# --------------------------------------------------------------------------------------
# One valid message of every kind, to mutate.


def _sets(n: int = 4) -> schemas.CoherentSets:
    return schemas.CoherentSets(
        t=12.5,
        step=40,
        ids=np.arange(n) + 10,
        labels=np.arange(n) % 2,
        eigenvalues=[1.0, 0.93],
        n_sets=2,
        n_observed=n - 1,
        stamp=1_700_000_000.25,
        source_stamps={"observer/o1": 1_700_000_000.1, "glider/g1": 1_700_000_000.0},
        positions=np.vstack([[[NAN, NAN]], np.ones((n - 1, 2))]),
        confidence=np.linspace(0.0, 1.0, n, dtype=np.float32),
    )


def _mission_status() -> schemas.Message:
    cls = schemas.MESSAGES["mission_status"]
    return cls(
        boat="1",
        planner="coherent",
        state="running",
        t=3.0,
        stamp=1.0,
        start=(0.5, 0.5),
        goal=(4.0, 2.5),
        waypoints=np.array([[1.0, 1.0], [4.0, 2.5]]),
        track=np.array([[0.5, 0.5], [0.6, 0.55]]),
        time_s=3.0,
        effort=0.01,
        motor_s=2.0,
    )


def _crowd_regions() -> schemas.Message:
    cls = schemas.MESSAGES["crowd_regions"]
    region = schemas.CrowdRegion(label=1, kind="exit", size=2, polygon=[[0.0, 0.0], [1.0, 0.5]])
    return cls(
        source="hotel",
        seq=3,
        t=10.0,
        window_start=5.0,
        step=100,
        stamp=1.0,
        n_sets=2,
        ids=[4, 7, 9],
        labels=[0, 1, 1],
        eigenvalues=[1.0, 0.9],
        regions=[region],
    )


SAMPLE_BUILDERS: dict[str, Callable[[], schemas.Message]] = {
    "world_truth": lambda: schemas.WorldTruth(
        t=1.5, step=15, ids=np.arange(5), positions=np.linspace(0.0, 1.0, 10).reshape(5, 2)
    ),
    "observation_batch": lambda: schemas.ObservationBatch(
        observer="o1",
        seq=7,
        t=1.5,
        stamp=1_700_000_000.5,
        ids=np.array([5, 2, 9]),
        positions=np.array([[0.1, 0.2], [1.0, 0.5], [1.5, 0.9]]),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    ),
    "glider_fix": lambda: schemas.GliderFix(
        glider="g1", seq=0, t=1.5, stamp=1.0, position=(1.0, 0.5), velocity=(0.1, -0.2)
    ),
    "coherent_sets": _sets,
    "sets_query": lambda: schemas.SetsQuery(points=[[0.5, 0.5], [1.5, 0.25]], probabilities=True),
    "sets_reply": lambda: schemas.SetsReply(
        sets=_sets(), labels=[1, 0], probabilities=np.array([[0.2, 0.8], [0.6, 0.4]], np.float32)
    ),
    "mission_status": _mission_status,
    "crowd_regions": _crowd_regions,
    "shard_call": lambda: schemas.ShardCall(
        op="commit",
        t=2.5,
        reference_t=0.0,
        n_sets=2,
        centers=np.array([[0.5, -1.0], [1.5, 0.25]]),
        mapping=np.array([1, 0]),
    ),
    "shard_answer": lambda: schemas.ShardAnswer(
        op="snapshot_sums",
        status="ok",
        shard=1,
        t=2.5,
        count=4,
        cross=np.arange(6.0).reshape(2, 3),
        gram=np.eye(3),
        sum_x=np.ones(2),
        sum_y=np.zeros(3),
        labels=np.array([0, 1, 1]),
    ),
    "observer_claim": lambda: schemas.ObserverClaim(
        observer="o2", seq=4, t=3.5, stamp=1.0, target=(1.25, 0.5), rectangle=(1.0, 1.5, 0.3, 0.7)
    ),
}
"""One builder per message kind (a kind without one is not fuzzed, and a test says so)."""


def sample(kind: str) -> schemas.Message:
    return SAMPLE_BUILDERS[kind]()


def wire(kind: str) -> dict[str, Any]:
    """A fresh copy of the msgpack map of the sample of ``kind``."""
    return copy.deepcopy(sample(kind).to_dict())


# --------------------------------------------------------------------------------------
# Values.

INT64_MIN, UINT64_MAX = -(2**63), 2**64 - 1

SPECIAL = st.sampled_from(
    [
        NAN,
        INF,
        -INF,
        -0.0,
        5e-324,
        1e303,
        -1e308,
        0,
        -1,
        1,
        2**31,
        2**53 + 1,
        2**63 - 1,
        2**63,
        UINT64_MAX,
        INT64_MIN,
        True,
        False,
        None,
        "",
        "é",
        "a/b",
        "*",
        "@x",
        "x" * 65,
        "x" * 5000,
        b"",
        b"\x00" * 9,
        [],
        {},
        [NAN, NAN],
        [0.0, INF],
        [NAN, 0.5],
        [1.0, 0.0],
        [2.0, 1.0, 0.0, 1.0],
        [0.0, 1.0, 1.0, 0.0],
        {"observer/o1": NAN},
        {"": 1.0},
        {"x" * 200: 1.0},
    ]
)

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(INT64_MIN, UINT64_MAX)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=40),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)

DTYPES = ["<f8", "<i8", ">f8", ">i8", "<f4", "<u8", "|u1", "|b1", "|O", "<c16", "<U1", ""]
HUGE_SIZES = [200_001, 100_001, 2**31, 10**9, 2**40, 2**63 - 1, UINT64_MAX]


@st.composite
def packed_arrays(draw) -> dict[str, Any]:
    """A packed array map {dtype, shape, data} that is wrong in some way (or a huge one)."""
    choice = draw(st.integers(0, 4))
    if choice == 0:  # anything at all in the three parts
        return {
            "dtype": draw(st.sampled_from(DTYPES) | msgpack_values),
            "shape": draw(st.lists(st.integers(-3, 5), max_size=4) | msgpack_values),
            "data": draw(st.binary(max_size=96) | msgpack_values),
        }
    if choice == 1:  # a declared size far beyond the caps, with almost no data
        shape = [draw(st.sampled_from(HUGE_SIZES)), draw(st.sampled_from([2, 1, *HUGE_SIZES]))]
        return {
            "dtype": draw(st.sampled_from(["<f8", "<i8"])),
            "shape": draw(st.permutations(shape)),
            "data": draw(st.binary(max_size=64)),
        }
    if choice == 2:  # consistent sizes, floats that include NaN and inf
        n = draw(st.integers(0, 6))
        values = draw(st.lists(st.floats(), min_size=2 * n, max_size=2 * n))
        arr = np.array(values, dtype="<f8").reshape(n, 2)
        return schemas._pack_array(arr)
    if choice == 3:  # consistent integers: negative, duplicated, or in the glider range
        values = draw(
            st.lists(
                st.sampled_from([-1, 0, 0, 7, 2**40, 2**62, INT64_MIN]) | st.integers(-5, 5),
                max_size=8,
            )
        )
        return schemas._pack_array(np.array(values, dtype="<i8"))
    # The right dtype in the wrong byte order or width.
    n = draw(st.integers(1, 4))
    dtype = draw(st.sampled_from([">f8", "<f4", ">i8", "<i4", "<u8"]))
    return schemas._pack_array(np.zeros((n, 2), dtype=dtype))


def field_values() -> st.SearchStrategy[Any]:
    return SPECIAL | msgpack_values | packed_arrays() | st.just(DELETE)


DELETE = object()


Path = tuple[str | int, ...]


def paths(obj: dict[str, Any] | list[Any], prefix: Path = ()) -> list[Path]:
    """Every key path into the nested maps and lists of ``obj`` (a packed array's parts, a
    region's polygon included), at most four deep."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj[:3])
    out: list[Path] = []
    for key, value in items:
        out.append((*prefix, key))
        if isinstance(value, dict | list) and len(prefix) < 3:
            out += paths(value, (*prefix, key))
    return out


def set_path(obj: Any, path: Path, value: Any) -> None:
    for key in path[:-1]:
        obj = obj[key]
    if value is DELETE:
        if isinstance(obj, dict):
            obj.pop(path[-1], None)
        else:
            del obj[path[-1]]
    else:
        # A copy: the special values are shared between examples, and a later mutation
        # inside this one must not change what hypothesis replays (FlakyStrategyDefinition).
        obj[path[-1]] = copy.deepcopy(value)


@st.composite
def mutated_maps(draw, kind: str) -> dict[str, Any]:
    """The sample map of ``kind`` with 1 to 3 fields deleted or replaced by bad values."""
    obj = wire(kind)
    for _ in range(draw(st.integers(1, 3))):
        target = draw(st.sampled_from(paths(obj) or [("v",)]))
        set_path(obj, target, draw(field_values()))
    return obj


@st.composite
def header_maps(draw, kind: str) -> dict[str, Any]:
    """The sample map of ``kind`` with a wrong schema version or kind."""
    obj = wire(kind)
    if draw(st.booleans()):
        obj["v"] = draw(
            st.sampled_from([0, 2, -1, 2**63, 1.0, "1", True, None, [1]])
            | st.integers(INT64_MIN, UINT64_MAX).filter(lambda v: v != schemas.SCHEMA_VERSION)
        )
    else:
        other = [k for k in schemas.MESSAGES if k != kind]
        obj["kind"] = draw(st.sampled_from([*other, "", kind.upper(), None, 1]) | st.text())
    return obj


def _bomb(depth: int) -> bytes:
    return b"\x91" * depth + b"\xc0"  # [[[...[nil]...]]]


@st.composite
def bad_payloads(draw, kind: str) -> bytes:
    """Bytes that the decoder of ``kind`` must refuse or decode cleanly, never crash on."""
    valid = sample(kind).to_bytes()
    choice = draw(st.integers(0, 8))
    if choice == 0:
        return draw(st.binary(max_size=300))
    if choice == 1:  # truncated
        return valid[: draw(st.integers(0, len(valid) - 1))]
    if choice == 2:  # corrupted bytes
        data = bytearray(valid)
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        return bytes(data)
    if choice == 3:  # trailing garbage, or two messages in one payload
        return valid + draw(st.binary(min_size=1, max_size=20) | st.just(valid))
    if choice == 4:
        return pack(draw(header_maps(kind)))
    if choice == 5:  # another kind's valid message, or plain msgpack that is not a map
        other = draw(st.sampled_from(sorted(SAMPLE_BUILDERS)))
        return draw(st.just(sample(other).to_bytes()) | msgpack_values.map(pack))
    if choice == 6:  # nesting bombs, huge headers that declare more than follows
        return draw(
            st.sampled_from(
                [
                    _bomb(100),
                    _bomb(100_000),
                    b"\xdd\xff\xff\xff\xff",  # array32 of 4 billion items, none there
                    b"\xdf\xff\xff\xff\xff",  # map32
                    b"\xc6\xff\xff\xff\xff",  # bin32 of 4 GiB
                    b"\xdb\x7f\xff\xff\xff",  # str32
                    b"\xc9\x7f\xff\xff\xff\x01",  # ext32
                    b"\xc1",  # never used
                ]
            )
        )
    return pack(draw(mutated_maps(kind)))


# --------------------------------------------------------------------------------------
# Keys.

ID_TEXT = st.from_regex(r"[A-Za-z0-9_.-]{1,12}", fullmatch=True)
BAD_IDS = st.sampled_from(["", "@a", "a b", "x" * 65, "a\x00", "é\n"])


def counted(target: str, examples: int):
    """Wraps a hypothesis test: it must have fed at least half its ``examples`` (scaled)
    inputs to ``target`` (counted with ``tried``), so a strategy that silently generates
    nothing fails instead of passing."""

    def wrap(test):
        @functools.wraps(test)
        def run(*args, **kwargs):
            before = TRIED[target]
            test(*args, **kwargs)
            fed = TRIED[target] - before
            assert fed >= scaled(examples) // 2, f"only {fed} inputs reached {target}"

        return run

    return wrap
