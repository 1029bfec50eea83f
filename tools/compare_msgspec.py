"""Would msgspec carry our wire messages better? A measured answer for two of them.

ObservationBatch (packed arrays) and CoherentSets (the public, plain message) are
prototyped as msgspec Structs: types, ranges, lengths and caps declared with
``Annotated[..., Meta(...)]``, and what msgspec cannot declare (byte counts of packed
arrays, unique ids, finite arrays, NaN rows, checks across fields) written by hand in
``check_batch`` and ``check_sets``. The script then measures what the project asks of a
replacement (docs/schemas.md, "msgspec"):

1. the same bytes: each fixture of tests/wire/fixtures/messages.hex, rebuilt as a Struct
   and encoded by msgspec, and decoded by msgspec then encoded again;
2. decoding at least as fast: swarm.wire.schemas against msgspec plus the hand-written
   checks, both ending in read-only numpy arrays, at 20,000 particles and at 100;
3. most checks gone: over every single-field mutation of the two fixture maps, whether the
   prototype refuses what ours refuses, how many refusals its declarations catch, and how
   many refusal texts (field and problem) equal ours;
4. and, beside them, whether a Struct built with a bad value is refused, as ours are.

Run from the repository root after ``pip install msgspec``:  python tools/compare_msgspec.py
"""

from __future__ import annotations

import copy
import dataclasses
import math
import statistics
import sys
import timeit
from pathlib import Path
from typing import Annotated, Any, Literal

import msgpack
import msgspec
import numpy as np
from msgspec import UNSET, Meta, Struct, UnsetType

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm.app.bench_schemas import CASES  # noqa: E402
from swarm.wire import schemas as S  # noqa: E402
from swarm.wire.schemas import SchemaError  # noqa: E402

FIXTURES = ROOT / "tests" / "wire" / "fixtures" / "messages.hex"

# --------------------------------------------------------------------------------------
# The prototype: what can be declared.

Finite = Annotated[float, Meta(ge=-sys.float_info.max, le=sys.float_info.max)]  # no NaN, inf
Time = Annotated[float, Meta(ge=-S.MAX_TIME, le=S.MAX_TIME)]
Count = Annotated[int, Meta(ge=0, le=S.INT64_MAX)]
Id = Annotated[str, Meta(min_length=1, max_length=64, pattern=r"^[^@/*?#$\s][^/*?#$\s]*$")]
Rows = Annotated[int, Meta(ge=0, le=S.MAX_PARTICLES)]


class PackedIds(Struct):
    dtype: Literal["<i8"]
    shape: tuple[Rows]
    data: bytes


class PackedPoints(Struct):
    dtype: Literal["<f8"]
    shape: tuple[Rows, Literal[2]]
    data: bytes


class Batch(Struct):
    v: Literal[1]
    kind: Literal["observation_batch"]
    observer: Id
    seq: Count
    t: Time
    stamp: Finite
    ids: PackedIds
    positions: PackedPoints
    field_of_view: tuple[Finite, Finite, Finite, Finite]


class Sets(Struct):
    v: Literal[1]
    kind: Literal["coherent_sets"]
    t: Time
    step: Count
    ids: Annotated[list[Count], Meta(max_length=S.MAX_PARTICLES)]
    labels: Annotated[list[Annotated[int, Meta(ge=0)]], Meta(max_length=S.MAX_PARTICLES)]
    eigenvalues: Annotated[list[Finite], Meta(max_length=S.MAX_EIGENVALUES)]
    n_sets: Annotated[int, Meta(ge=1, le=S.MAX_SETS)]
    n_observed: Count
    stamp: Finite
    source_stamps: Annotated[
        dict[Annotated[str, Meta(min_length=1, max_length=S.MAX_SOURCE_NAME)], Finite],
        Meta(max_length=S.MAX_SOURCES),
    ]
    positions: PackedPoints | UnsetType | None = UNSET  # UNSET: no key at all


# --------------------------------------------------------------------------------------
# The prototype: what must still be written by hand (texts as ours, where they apply).


def _array(name: str, packed: PackedIds | PackedPoints, dtype: str) -> np.ndarray:
    needed = math.prod(packed.shape) * 8
    if len(packed.data) != needed:
        raise SchemaError(f"{name}.data", f"holds {len(packed.data)} bytes, needs {needed}")
    return np.frombuffer(packed.data, dtype=dtype).reshape(packed.shape)


def _unique(name: str, ids: np.ndarray) -> None:
    if ids.size > 1 and not (ids[1:] > ids[:-1]).all():
        ordered = np.sort(ids)
        if (ordered[1:] == ordered[:-1]).any():
            raise SchemaError(name, "ids must be unique")


def _rows(name: str, arr: np.ndarray, n: int) -> None:
    if arr.shape[0] != n:
        raise SchemaError(name, f"has {arr.shape[0]} rows but ids has {n}")


def check_batch(m: Batch) -> dict[str, Any]:
    c = "ObservationBatch"
    ids = _array(f"{c}.ids", m.ids, "<i8")
    positions = _array(f"{c}.positions", m.positions, "<f8")
    if ids.size and ids.min() < 0:
        raise SchemaError(f"{c}.ids", f"ids must be non-negative, got {int(ids.min())}")
    _unique(f"{c}.ids", ids)
    _rows(f"{c}.positions", positions, ids.size)
    if not np.isfinite(positions).all():
        raise SchemaError(f"{c}.positions", "must be finite (no NaN or inf)")
    xmin, xmax, ymin, ymax = m.field_of_view
    if xmin > xmax or ymin > ymax:
        raise SchemaError(f"{c}.field_of_view", "needs xmin <= xmax, ymin <= ymax")
    return {"ids": ids, "positions": positions}


def _read_only(values: list[Any], dtype: str) -> np.ndarray:
    arr = np.fromiter(values, dtype=dtype, count=len(values))
    arr.flags.writeable = False
    return arr


def check_sets(m: Sets) -> dict[str, Any]:
    c = "CoherentSets"
    ids = _read_only(m.ids, "<i8")
    labels = _read_only(m.labels, "<i8")
    _unique(f"{c}.ids", ids)
    _rows(f"{c}.labels", labels, ids.size)
    if labels.size and labels.max() >= m.n_sets:
        raise SchemaError(f"{c}.labels", f"must be in [0, n_sets={m.n_sets})")
    if m.n_observed > ids.size:
        raise SchemaError(f"{c}.n_observed", f"must be in [0, {ids.size}], got {m.n_observed}")
    positions = None
    if isinstance(m.positions, PackedPoints):
        positions = _array(f"{c}.positions", m.positions, "<f8")
        if np.isinf(positions).any():
            raise SchemaError(f"{c}.positions", "holds inf (a NaN row marks a missing value)")
        nan = np.isnan(positions)
        if (nan != nan[:, :1]).any():
            raise SchemaError(f"{c}.positions", "a row is partly NaN")
        _rows(f"{c}.positions", positions, ids.size)
    eigenvalues = _read_only(m.eigenvalues, "<f8")
    return {"ids": ids, "labels": labels, "eigenvalues": eigenvalues, "positions": positions}


PROTOTYPES = {
    "observation_batch": (msgspec.msgpack.Decoder(Batch), check_batch, "ObservationBatch"),
    "coherent_sets": (msgspec.msgpack.Decoder(Sets), check_sets, "CoherentSets"),
}
ENCODER = msgspec.msgpack.Encoder()


def prototype_decode(kind: str, payload: bytes) -> dict[str, Any]:
    decoder, check, _ = PROTOTYPES[kind]
    return check(decoder.decode(payload))


def as_struct(message: S.Message) -> Struct:
    """Our message as the prototype's Struct, field for field."""
    if isinstance(message, S.ObservationBatch):
        return Batch(
            v=1,
            kind="observation_batch",
            observer=message.observer,
            seq=message.seq,
            t=message.t,
            stamp=message.stamp,
            ids=PackedIds("<i8", message.ids.shape, message.ids.tobytes()),
            positions=PackedPoints("<f8", message.positions.shape, message.positions.tobytes()),
            field_of_view=message.field_of_view,
        )
    assert isinstance(message, S.CoherentSets)
    p = message.positions
    return Sets(
        v=1,
        kind="coherent_sets",
        t=message.t,
        step=message.step,
        ids=message.ids.tolist(),
        labels=message.labels.tolist(),
        eigenvalues=message.eigenvalues.tolist(),
        n_sets=message.n_sets,
        n_observed=message.n_observed,
        stamp=message.stamp,
        source_stamps=dict(message.source_stamps),
        positions=UNSET if p is None else PackedPoints("<f8", p.shape, p.tobytes()),
    )


# --------------------------------------------------------------------------------------
# 1. Bytes.


def fixtures() -> dict[str, bytes]:
    out = {}
    for line in FIXTURES.read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, data = line.partition(" ")
            out[name] = bytes.fromhex(data)
    return out


def compare_bytes() -> list[tuple[str, bool, bool]]:
    rows = []
    for name, data in fixtures().items():
        kind = "observation_batch" if name.startswith("observation_batch") else None
        kind = kind or ("coherent_sets" if name.startswith("coherent_sets") else None)
        if kind is None:
            continue
        built = ENCODER.encode(as_struct(S.decode(kind, data)))
        again = ENCODER.encode(PROTOTYPES[kind][0].decode(data))
        rows.append((name, built == data, again == data))
    return rows


# --------------------------------------------------------------------------------------
# 2. Decode time.


def per_call_us(call: Any, repeats: int = 15, min_run_s: float = 0.02) -> float:
    timer = timeit.Timer(call)
    number = max(1, math.ceil(min_run_s / max(timer.timeit(1), 1e-9)))
    return statistics.median(timer.timeit(number) / number * 1e6 for _ in range(repeats))


def compare_time() -> list[tuple[str, int, float, float]]:
    rows = []
    for case in ("observation_batch", "coherent_sets", "observation_batch_small",
                 "coherent_sets_small"):  # fmt: skip
        size, build = CASES[case]
        message = build(S, np.random.default_rng(0))
        payload = message.to_bytes()
        kind = message.KIND
        ours = per_call_us(lambda m=message, p=payload: type(m).from_bytes(p))
        theirs = per_call_us(lambda k=kind, p=payload: prototype_decode(k, p))
        rows.append((case, size, ours, theirs))
    return rows


# --------------------------------------------------------------------------------------
# 3. Checks: every single-field mutation of the fixture maps.

NAN, INF = math.nan, math.inf
DELETE = object()
VALUES = [
    DELETE, None, True, 0, -1, 1, 2**63, 2**64 - 1, 1.5, NAN, INF, "", "x", "a/b", "@x",
    "x" * 65, b"", [], {}, [0, 1], [1.5], [True, 0], [NAN, 0.0], [2, 1, 0, 1], [0, 0, 1, 1],
    [0, 1, 2, 3], [1, 1, 2, 3], {"a": 1.0}, {"": 1.0}, {"a": NAN},
    {"dtype": "<i8", "shape": [3], "data": b"\0" * 24},
    {"dtype": "<i8", "shape": [2], "data": np.array([1, 1], "<i8").tobytes()},
    {"dtype": "<i8", "shape": [2], "data": np.array([-1, 1], "<i8").tobytes()},
    {"dtype": ">i8", "shape": [1], "data": b"\0" * 8},
    {"dtype": "<f8", "shape": [2, 3], "data": b"\0" * 48},
    {"dtype": "<f8", "shape": [4, 2], "data": np.array([0, 0, NAN, 1, 1, 1, 2, 2.0]).tobytes()},
    {"dtype": "<f8", "shape": [1, 2], "data": np.array([INF, 0.0]).tobytes()},
    {"dtype": "<f8", "shape": [2**40, 2], "data": b""},
]  # fmt: skip


def mutations(obj: dict[str, Any]):
    """(path, map) for every key and packed-array part of ``obj``, set to every value."""
    paths = [(k,) for k in obj] + [(k, p) for k, v in obj.items() if isinstance(v, dict)
                                   for p in v]  # fmt: skip
    for path in paths:
        for value in VALUES:
            out = copy.deepcopy(obj)
            parent = out if len(path) == 1 else out[path[0]]
            if value is DELETE:
                del parent[path[-1]]
            else:
                parent[path[-1]] = copy.deepcopy(value)
            yield path, out


def ours(kind: str, payload: bytes) -> tuple[str, str] | None:
    try:
        S.decode(kind, payload)
    except SchemaError as exc:
        return exc.field, exc.problem
    return None


def prototype(kind: str, payload: bytes) -> tuple[str, tuple[str, str] | None]:
    """("accepted" | "declared" | "by hand", refusal as (field, problem) or None)."""
    decoder, check, cls = PROTOTYPES[kind]
    try:
        message = decoder.decode(payload)
    except msgspec.ValidationError as exc:  # "Expected `int`, got `str` - at `$.seq`"
        problem, _, where = str(exc).rpartition(" - at ")
        return "declared", (cls + where.strip("`").removeprefix("$"), problem)
    except msgspec.DecodeError as exc:
        return "declared", ("payload", str(exc))
    try:
        check(message)
    except SchemaError as exc:
        return "by hand", (exc.field, exc.problem)
    return "accepted", None


def compare_checks() -> dict[str, int]:
    tally = dict.fromkeys(
        ("mutations", "same verdict", "refused", "declared", "by hand", "same text"), 0
    )
    data = fixtures()
    for kind in PROTOTYPES:
        for _, obj in mutations(msgpack.unpackb(data[kind])):
            payload = msgpack.packb(obj, use_bin_type=True)
            a = ours(kind, payload)
            how, b = prototype(kind, payload)
            tally["mutations"] += 1
            tally["same verdict"] += (a is None) == (b is None)
            if b is not None:
                tally["refused"] += 1
                tally[how] += 1
                tally["same text"] += a == b
    return tally


def compare_building() -> tuple[int, int, int]:
    """(bad constructor values tried, refused by our constructors, refused by the Structs):
    msgspec checks a Struct's declared types and ranges when it decodes one, not when one
    is built."""
    bad = {"seq": -1, "step": -1, "t": NAN, "stamp": INF, "observer": "a/b", "n_sets": 0}
    tried = ours_refused = theirs_refused = 0
    for kind in PROTOTYPES:
        message = S.decode(kind, fixtures()[kind])
        for key, value in bad.items():
            if not hasattr(message, key):
                continue
            tried += 1
            fields = {f.name: getattr(message, f.name) for f in dataclasses.fields(message)}
            try:
                type(message)(**{**fields, key: value})
            except SchemaError:
                ours_refused += 1
            struct = as_struct(message)
            try:
                msgspec.structs.replace(struct, **{key: value})
            except (msgspec.ValidationError, TypeError, ValueError):
                theirs_refused += 1
    return tried, ours_refused, theirs_refused


def main() -> int:
    print(f"msgspec {msgspec.__version__}, msgpack {msgpack.version}, numpy {np.__version__}\n")
    print("1. bytes (fixture == msgspec encoding of the same fields | of msgspec's decoding)")
    for name, built, again in compare_bytes():
        verdicts = ["same" if same else "DIFFERENT" for same in (built, again)]
        print(f"   {name:<28} {verdicts[0]:>9} | {verdicts[1]}")
    print("\n2. decode, us per message (median of 15 runs): ours, msgspec + hand-written checks")
    for case, size, a, b in compare_time():
        print(f"   {case:<28} {size:>6} {a:>9.1f} {b:>9.1f}   msgspec/ours {b / a:.2f}")
    t = compare_checks()
    print("\n3. checks, over every single-field mutation of the two fixture maps")
    print(f"   mutations {t['mutations']}, same accept/refuse verdict as ours {t['same verdict']}")
    print(f"   refused by the prototype {t['refused']}: by msgspec's declarations {t['declared']}"
          f", by the hand-written checks {t['by hand']}")  # fmt: skip
    print(f"   refusals whose field and problem text equal ours: {t['same text']}")
    tried, a, b = compare_building()
    print(f"\n4. built with a bad value ({tried} tried): refused by ours {a}, by the Structs {b}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
