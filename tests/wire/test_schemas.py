"""Every wire message: fields, checks with their error texts, round trips, caps and
bounded allocation. Over 600 lines: one block per message, in the order of schemas.py."""

import copy
import math
import tracemalloc

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from support.wire_examples import sets_example

from swarm.wire import schemas as S
from swarm.wire.schemas import (
    CoherentSets,
    GliderFix,
    ObservationBatch,
    SchemaError,
    SetsQuery,
    SetsReply,
    WorldTruth,
)

NAN = float("nan")
INF = float("inf")


EXAMPLES = {
    "world_truth": WorldTruth(t=1.5, step=3, ids=[0, 1, 2], positions=[[0, 0], [1, 2], [3, 4.5]]),
    "observation_batch": ObservationBatch(
        observer="o1",
        seq=7,
        t=1.5,
        stamp=1_700_000_000.5,
        ids=np.array([5, 2, 9]),
        positions=np.array([[0.1, 0.2], [1.0, 0.5], [1.5, 0.9]]),
        field_of_view=(0.0, 2.0, 0.0, 1.0),
    ),
    "glider_fix": GliderFix(
        glider="g1", seq=0, t=0.0, stamp=1.0, position=(1.0, 0.5), velocity=(0.1, -0.2)
    ),
    "coherent_sets": sets_example(),
    "sets_query": SetsQuery(points=[[0.5, 0.5], [1.5, 0.25]]),
    "sets_query_empty": SetsQuery(),
    "sets_reply": SetsReply(sets=sets_example(), labels=[1, 0]),
    "sets_reply_none": SetsReply(sets=None),
}


def wire(name):
    return copy.deepcopy(EXAMPLES[name].to_dict())


def packed(dtype, shape, data):
    return {"dtype": dtype, "shape": shape, "data": data}


def pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


# --------------------------------------------------------------------------------------
# Round trips and encodings


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_round_trip(name):
    message = EXAMPLES[name]
    payload = message.to_bytes()
    for form in (payload, bytearray(payload), memoryview(payload), zenoh.ZBytes(payload)):
        decoded = type(message).from_bytes(form)
        assert decoded == message
        assert decoded.to_bytes() == payload
    assert S.decode(message.KIND, payload) == message
    assert S.decode(type(message), payload) == message


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_every_message_carries_version_and_kind(name):
    obj = msgpack.unpackb(EXAMPLES[name].to_bytes())
    assert obj["v"] == S.SCHEMA_VERSION
    assert obj["kind"] == EXAMPLES[name].KIND
    assert S.MESSAGES[obj["kind"]] is type(EXAMPLES[name])


def test_internal_arrays_are_packed_little_endian_bytes():
    obj = msgpack.unpackb(EXAMPLES["observation_batch"].to_bytes())
    assert obj["ids"] == packed("<i8", [3], np.array([5, 2, 9], "<i8").tobytes())
    assert obj["positions"]["dtype"] == "<f8"
    assert obj["positions"]["shape"] == [3, 2]
    assert len(obj["positions"]["data"]) == 3 * 2 * 8
    assert obj["field_of_view"] == [0.0, 2.0, 0.0, 1.0]


def test_coherent_sets_is_a_plain_map_for_outside_clients():
    obj = msgpack.unpackb(EXAMPLES["coherent_sets"].to_bytes())
    assert obj["t"] == 12.5 and isinstance(obj["t"], float)
    assert obj["ids"] == [10, 11, 12, 13]
    assert obj["labels"] == [0, 0, 1, 1]
    assert obj["eigenvalues"] == [1.0, 0.93]
    assert obj["step"] == 40 and obj["n_observed"] == 3 and obj["n_sets"] == 2
    assert obj["source_stamps"] == {"observer/o1": 1_700_000_000.1, "glider/g1": 1_700_000_000.0}


def test_coherent_sets_from_an_outside_producer_with_plain_values():
    obj = {
        "v": 1,
        "kind": "coherent_sets",
        "t": 3,  # an int where a float is expected is fine
        "step": 1,
        "ids": [1, 2],
        "labels": [1, 0],
        "eigenvalues": [1, 0.5],
        "n_sets": 2,
        "n_observed": 2,
        "stamp": 0.0,
        "source_stamps": {},
    }
    sets = CoherentSets.from_bytes(pack(obj))
    assert sets.t == 3.0 and sets.positions is None
    assert sets.labels_by_id() == {1: 1, 2: 0}
    assert sets.eigenvalues.dtype == np.float64


def test_unknown_keys_are_ignored_for_forward_compatibility():
    obj = wire("glider_fix")
    obj["battery"] = 0.8
    assert GliderFix.from_bytes(pack(obj)) == EXAMPLES["glider_fix"]


def test_empty_observation_round_trips():
    empty = ObservationBatch(
        observer="o2", seq=1, t=0, stamp=0, ids=[], positions=[], field_of_view=(0, 1, 0, 1)
    )
    decoded = ObservationBatch.from_bytes(empty.to_bytes())
    assert decoded.ids.shape == (0,) and decoded.positions.shape == (0, 2)
    assert decoded == empty


def test_missing_glider_velocity_is_nan():
    fix = GliderFix(glider="g", seq=1, t=0, stamp=0, position=(0, 0), velocity=(NAN, NAN))
    decoded = GliderFix.from_bytes(fix.to_bytes())
    assert all(math.isnan(v) for v in decoded.velocity)


def test_arrays_are_read_only_copies():
    ids, positions = np.array([1, 2]), np.zeros((2, 2))
    truth = WorldTruth(t=0, step=0, ids=ids, positions=positions)
    ids[0], positions[0, 0] = 99, 99.0
    assert truth.ids[0] == 1 and truth.positions[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        truth.positions[0, 0] = 1.0
    decoded = WorldTruth.from_bytes(truth.to_bytes())
    assert not decoded.ids.flags.writeable and decoded.ids.dtype == np.int64


def test_messages_are_frozen_equal_and_hashable():
    a, b = EXAMPLES["world_truth"], WorldTruth.from_bytes(EXAMPLES["world_truth"].to_bytes())
    assert a == b and hash(a) == hash(b)
    assert a != WorldTruth(t=1.5, step=4, ids=[0, 1, 2], positions=a.positions)
    with pytest.raises(AttributeError):
        a.t = 2.0  # type: ignore[misc]


def test_numpy_scalars_are_accepted_when_building():
    fix = GliderFix(
        glider="g",
        seq=np.int64(3),
        t=np.float32(1.5),
        stamp=2,
        position=np.array([1.0, 2]),
        velocity=[0, 0],
    )
    assert fix.seq == 3 and type(fix.seq) is int and fix.t == 1.5 and fix.position == (1.0, 2.0)


# --------------------------------------------------------------------------------------
# Refusals: each names the field and the problem.


def set_path(obj, path, value):
    for key in path[:-1]:
        obj = obj[key]
    if value is DELETE:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value


DELETE = object()
OB = "observation_batch"
CS = "coherent_sets"
I8_3 = np.array([5, 2, 9], "<i8").tobytes()

REFUSALS = [
    # (example, path, new value, expected field, problem regex)
    (OB, ("v",), DELETE, "ObservationBatch.v", "missing"),
    (OB, ("v",), 2, "ObservationBatch.v", "unsupported version 2"),
    (OB, ("v",), "1", "ObservationBatch.v", "expected an integer, got str"),
    (OB, ("kind",), "glider_fix", "ObservationBatch.kind", "expected 'observation_batch'"),
    (OB, ("kind",), DELETE, "ObservationBatch.kind", "missing"),
    (OB, ("observer",), DELETE, "ObservationBatch.observer", "missing"),
    (OB, ("observer",), 5, "ObservationBatch.observer", "must be a string"),
    (OB, ("observer",), "a/b", "ObservationBatch.observer", "forbidden characters"),
    (OB, ("observer",), "", "ObservationBatch.observer", "must not be empty"),
    (OB, ("observer",), "@admin", "ObservationBatch.observer", "must not start with '@'"),
    (OB, ("seq",), -1, "ObservationBatch.seq", r"must be in \[0, "),
    (OB, ("seq",), 2**64 - 1, "ObservationBatch.seq", r"must be in \[0, "),
    (OB, ("seq",), True, "ObservationBatch.seq", "expected an integer, got bool"),
    (OB, ("seq",), 1.0, "ObservationBatch.seq", "expected an integer, got float"),
    (OB, ("t",), "now", "ObservationBatch.t", "expected a number, got str"),
    (OB, ("t",), NAN, "ObservationBatch.t", "must be finite"),
    (OB, ("stamp",), INF, "ObservationBatch.stamp", "must be finite"),
    (OB, ("stamp",), None, "ObservationBatch.stamp", "expected a number, got NoneType"),
    (OB, ("ids",), [5, 2, 9], "ObservationBatch.ids", "expected a packed array"),
    (OB, ("ids", "dtype"), "<f8", "ObservationBatch.ids.dtype", "must be '<i8', got '<f8'"),
    (OB, ("ids", "dtype"), ">i8", "ObservationBatch.ids.dtype", "must be '<i8'"),
    (OB, ("ids", "dtype"), DELETE, "ObservationBatch.ids.dtype", "missing"),
    (OB, ("ids", "shape"), [3, 1], "ObservationBatch.ids.shape", "list of 1 sizes"),
    (OB, ("ids", "shape"), [-1], "ObservationBatch.ids.shape", "non-negative ints"),
    (OB, ("ids", "shape"), ["3"], "ObservationBatch.ids.shape", "non-negative ints"),
    (OB, ("ids", "shape"), 3, "ObservationBatch.ids.shape", "list of 1 sizes"),
    (OB, ("ids", "shape"), [4], "ObservationBatch.ids.data", "holds 24 bytes.*needs 32"),
    (OB, ("ids", "data"), "abc", "ObservationBatch.ids.data", "expected bytes, got str"),
    (OB, ("ids", "data"), DELETE, "ObservationBatch.ids.data", "missing"),
    (OB, ("ids", "data"), I8_3[:-1], "ObservationBatch.ids.data", "holds 23 bytes"),
    (
        OB,
        ("ids",),
        packed("<i8", [3], np.array([5, -2, 9], "<i8").tobytes()),
        "ObservationBatch.ids",
        "non-negative, got -2",
    ),
    (
        OB,
        ("ids",),
        packed("<i8", [3], np.array([5, 2, 5], "<i8").tobytes()),
        "ObservationBatch.ids",
        "unique",
    ),
    (
        OB,
        ("positions",),
        packed("<f8", [2, 3], np.zeros(6).tobytes()),
        "ObservationBatch.positions",
        r"expected shape \(n, 2\), got \(2, 3\)",
    ),
    (
        OB,
        ("positions",),
        packed("<f8", [2, 2], np.zeros(4).tobytes()),
        "ObservationBatch.positions",
        "has 2 rows but ids has 3",
    ),
    (
        OB,
        ("positions",),
        packed("<f8", [3, 2], np.array([0, 0, NAN, 0, 1, 1.0]).tobytes()),
        "ObservationBatch.positions",
        "must be finite",
    ),
    (
        OB,
        ("positions",),
        packed("<f8", [3, 2], np.array([0, 0, INF, 0, 1, 1.0]).tobytes()),
        "ObservationBatch.positions",
        "must be finite",
    ),
    (
        OB,
        ("positions",),
        packed("<f8", [S.MAX_PARTICLES + 1, 2], b""),
        "ObservationBatch.positions.shape",
        "exceeds cap",
    ),
    (OB, ("field_of_view",), [0, 1, 0], "ObservationBatch.field_of_view", "expected 4 numbers"),
    (OB, ("field_of_view",), "abcd", "ObservationBatch.field_of_view", "expected 4 numbers"),
    (OB, ("field_of_view",), [2, 1, 0, 1], "ObservationBatch.field_of_view", "xmin <= xmax"),
    (OB, ("field_of_view",), [0, 1, 0, NAN], "ObservationBatch.field_of_view", "finite"),
    (
        OB,
        ("field_of_view",),
        [0, "1", 0, 1],
        r"ObservationBatch.field_of_view[1]",
        "expected a number",
    ),
    ("glider_fix", ("glider",), "g 1", "GliderFix.glider", "forbidden characters"),
    ("glider_fix", ("position",), [NAN, NAN], "GliderFix.position", "must be finite"),
    ("glider_fix", ("position",), [1.0], "GliderFix.position", "expected 2 numbers, got 1"),
    ("glider_fix", ("velocity",), [NAN, 1.0], "GliderFix.velocity", "all NaN means missing"),
    ("glider_fix", ("velocity",), [INF, 0.0], "GliderFix.velocity", "must be finite"),
    ("world_truth", ("step",), -3, "WorldTruth.step", r"must be in \[0"),
    (
        "world_truth",
        ("positions",),
        packed("<f8", [3, 2], np.full(6, NAN).tobytes()),
        "WorldTruth.positions",
        "must be finite",
    ),
    (CS, ("ids",), {"dtype": "<i8"}, "CoherentSets.ids", "expected a list, got dict"),
    (CS, ("ids",), [1, 2, 3, 2**63], "CoherentSets.ids", "do not fit in int64"),
    (CS, ("ids",), [1, 2, 3, 1], "CoherentSets.ids", "unique"),
    (CS, ("labels",), [0, 1], "CoherentSets.labels", "has 2 rows but ids has 4"),
    (CS, ("labels",), [0, 1, 2, 1], "CoherentSets.labels", r"in \[0, n_sets=2\)"),
    (CS, ("labels",), [0, -1, 1, 1], "CoherentSets.labels", r"in \[0, n_sets=2\)"),
    (CS, ("labels",), [0, 1.5, 1, 1], "CoherentSets.labels[1]", "expected an integer, got float"),
    (CS, ("labels",), [True, 0, 1, 1], "CoherentSets.labels[0]", "expected an integer, got bool"),
    (CS, ("eigenvalues",), [1.0, NAN], "CoherentSets.eigenvalues", "must be finite"),
    (CS, ("eigenvalues",), ["big"], "CoherentSets.eigenvalues[0]", "expected a number, got str"),
    (CS, ("eigenvalues",), [1.0] * 257, "CoherentSets.eigenvalues", "holds 257 values, at most"),
    (CS, ("n_sets",), 0, "CoherentSets.n_sets", r"must be in \[1, "),
    (CS, ("n_observed",), 5, "CoherentSets.n_observed", r"must be in \[0, 4\]"),
    (CS, ("source_stamps",), [1.0], "CoherentSets.source_stamps", "expected a map"),
    (CS, ("source_stamps",), {"": 1.0}, "CoherentSets.source_stamps", "source names"),
    (CS, ("source_stamps", "glider/g1"), "x", "CoherentSets.source_stamps['glider/g1']", "number"),
    (
        CS,
        ("positions",),
        packed("<f8", [4, 2], np.array([0, 0, NAN, 1, 1, 1, 2, 2.0]).tobytes()),
        "CoherentSets.positions",
        "partly NaN",
    ),
    (
        CS,
        ("positions",),
        packed("<f8", [4, 2], np.array([0, 0, INF, INF, 1, 1, 2, 2.0]).tobytes()),
        "CoherentSets.positions",
        "holds inf",
    ),
    (
        "sets_query",
        ("points",),
        packed("<f8", [1, 2], np.array([NAN, 0.0]).tobytes()),
        "SetsQuery.points",
        "must be finite",
    ),
    (
        "sets_query",
        ("points",),
        packed("<f8", [S.MAX_QUERY_POINTS + 1, 2], b""),
        "SetsQuery.points.shape",
        "exceeds cap",
    ),
    ("sets_query", ("points",), [[0.0, 0.0]], "SetsQuery.points", "packed array"),
    ("sets_reply", ("sets",), 5, "SetsReply.sets", "expected a msgpack map, got int"),
    ("sets_reply", ("sets", "v"), 9, "SetsReply.sets.v", "unsupported version 9"),
    ("sets_reply", ("sets", "labels"), [0, 0], "SetsReply.sets.labels", "has 2 rows but ids"),
    ("sets_reply", ("sets",), None, "SetsReply.labels", "labels need sets"),
    (
        "sets_reply",
        ("labels",),
        packed("<i8", [1], np.array([2], "<i8").tobytes()),
        "SetsReply.labels",
        r"in \[0, n_sets=2\)",
    ),
]


@pytest.mark.parametrize(
    ("name", "path", "value", "field", "problem"),
    REFUSALS,
    ids=[f"{r[3]}-{r[4][:24]}" for r in REFUSALS],
)
def test_refusal_names_field_and_problem(name, path, value, field, problem):
    obj = wire(name)
    set_path(obj, path, value)
    with pytest.raises(SchemaError, match=problem) as info:
        S.decode(EXAMPLES[name].KIND, pack(obj))
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}: ")
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("payload", "problem"),
    [
        (b"", "not valid msgpack"),
        (b"\x93\x01", "not valid msgpack"),
        (b"\xc1", "not valid msgpack"),
        (pack({"v": 1}) + b"\x00", "not valid msgpack"),  # trailing bytes
        (pack([1, 2]), "expected a msgpack map, got list"),
        (pack({1: 2}), "not valid msgpack"),  # non-string map keys
        (pack(msgpack.ExtType(5, b"x")), "not valid msgpack"),
        (b"\x91" * 5000 + b"\x00", "not valid msgpack"),  # nested too deep
        ("a string", "expected bytes, got str"),
        (12, "expected bytes, got int"),
        (None, "expected bytes, got NoneType"),
    ],
    ids=[
        "empty",
        "truncated",
        "reserved-byte",
        "trailing",
        "list",
        "int-keys",
        "ext",
        "deep",
        "str",
        "int",
        "none",
    ],
)
def test_bad_payloads(payload, problem):
    with pytest.raises(SchemaError, match=problem) as info:
        WorldTruth.from_bytes(payload)
    assert info.value.field in ("payload", "WorldTruth")


def test_unknown_kind():
    with pytest.raises(SchemaError, match="unknown message kind 'nope'") as info:
        S.decode("nope", EXAMPLES["world_truth"].to_bytes())
    assert info.value.field == "kind"
    with pytest.raises(SchemaError, match="unknown message kind"):
        S.decode(S.Message, b"")


def test_decode_checks_the_kind_of_the_payload():
    with pytest.raises(SchemaError, match="expected 'glider_fix', got 'world_truth'"):
        S.decode("glider_fix", EXAMPLES["world_truth"].to_bytes())


@pytest.mark.parametrize(
    ("build", "field", "problem"),
    [
        (lambda: WorldTruth(t=0, step=0, ids=[1.5], positions=[[0, 0]]), "ids", "integers"),
        (lambda: WorldTruth(t=0, step=0, ids=[True], positions=[[0, 0]]), "ids", "integers"),
        (
            lambda: WorldTruth(t=0, step=0, ids=np.array([2**63], np.uint64), positions=[[0, 0]]),
            "ids",
            "int64",
        ),
        (lambda: WorldTruth(t=0, step=0, ids=[1], positions=[[0j, 0]]), "positions", "real"),
        (lambda: WorldTruth(t=0, step=0, ids=[1], positions=[["a", "b"]]), "positions", "real"),
        (lambda: WorldTruth(t=0, step=0, ids=[1], positions=[[0, 0], [1]]), "positions", "array"),
        (lambda: WorldTruth(t=0, step=0, ids=[[1]], positions=[[0, 0]]), "ids", "shape"),
        (lambda: WorldTruth(t=0, step=0, ids=None, positions=[[0, 0]]), "ids", "integers"),
        (lambda: WorldTruth(t=10**400, step=0, ids=[], positions=[]), "t", "too large"),
        (
            lambda: sets_example(source_stamps={f"s{i}": 0.0 for i in range(S.MAX_SOURCES + 1)}),
            "source_stamps",
            "at most",
        ),
        (lambda: SetsReply(sets="x"), "sets", "expected CoherentSets"),
        (lambda: SetsReply(sets=None, labels=[0]), "labels", "labels need sets"),
    ],
    ids=[
        "float-ids",
        "bool-ids",
        "uint64-ids",
        "complex",
        "strings",
        "ragged",
        "2d-ids",
        "none-ids",
        "huge-t",
        "too-many-sources",
        "sets-type",
        "labels-without-sets",
    ],
)
def test_construction_refuses_the_same(build, field, problem):
    with pytest.raises(SchemaError, match=problem) as info:
        build()
    assert info.value.field.endswith("." + field)


# --------------------------------------------------------------------------------------
# Size caps: a declared size is refused before anything is allocated.


@pytest.mark.parametrize(
    "payload",
    [
        b"\xdd\xff\xff\xff\xff",  # array32 of 4 billion elements, no data
        b"\xdf\xff\xff\xff\xff",  # map32 of 4 billion pairs
        b"\xc6\xff\xff\xff\xff",  # bin32 of 4 GB
        pack(
            {
                "v": 1,
                "kind": "world_truth",
                "t": 0,
                "step": 0,
                "ids": packed("<i8", [2**40], b""),
                "positions": packed("<f8", [2**40, 2], b""),
            }
        ),
        pack(
            {
                "v": 1,
                "kind": "world_truth",
                "t": 0,
                "step": 0,
                "ids": packed("<i8", [2**62], b""),
                "positions": packed("<f8", [2, 2**62], b""),
            }
        ),
    ],
    ids=["array32", "map32", "bin32", "packed-shape", "packed-tail"],
)
def test_declared_huge_sizes_are_refused_without_allocating(payload):
    tracemalloc.start()
    try:
        with pytest.raises(SchemaError):
            WorldTruth.from_bytes(payload)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000


def test_payload_cap():
    with pytest.raises(SchemaError, match="exceeds cap") as info:
        WorldTruth.from_bytes(b"\x00" * (S.MAX_PAYLOAD_BYTES + 1))
    assert info.value.field == "payload"


def test_caps_on_counts(monkeypatch):
    monkeypatch.setattr(S, "MAX_PARTICLES", 3)
    with pytest.raises(SchemaError, match="at most 3"):
        sets_example()  # 4 particles
    obj = wire(CS)
    with pytest.raises(SchemaError, match="holds 4 values, at most 3"):
        CoherentSets.from_bytes(pack(obj))
    with pytest.raises(SchemaError, match="exceeds cap 3"):
        ObservationBatch.from_bytes(
            pack({**wire(OB), "ids": packed("<i8", [4], np.arange(4, dtype="<i8").tobytes())})
        )


def test_a_full_size_message_fits_its_caps():
    n = S.MAX_PARTICLES
    big = sets_example(
        ids=np.arange(n),
        labels=np.arange(n) % 7,
        n_sets=7,
        n_observed=n,
        eigenvalues=np.linspace(1, 0, S.MAX_EIGENVALUES),
        positions=np.zeros((n, 2)),
        source_stamps={f"observer/o{i}": 1.0 for i in range(S.MAX_SOURCES)},
    )
    payload = big.to_bytes()
    assert len(payload) < S.MAX_PAYLOAD_BYTES
    assert CoherentSets.from_bytes(payload) == big
    reply = SetsReply(sets=big, labels=np.zeros(S.MAX_QUERY_POINTS, int))
    assert SetsReply.from_bytes(reply.to_bytes()) == reply


# --------------------------------------------------------------------------------------
# Property tests: whatever arrives, decoding returns a message or raises SchemaError.

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KINDS = sorted(S.MESSAGES)
PAYLOADS = {name: message.to_bytes() for name, message in EXAMPLES.items()}

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=40),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)


def paths(obj, prefix=()):
    for key, value in obj.items():
        yield (*prefix, key)
        if isinstance(value, dict) and len(prefix) < 2:
            yield from paths(value, (*prefix, key))


MUTABLE_PATHS = [(name, path) for name in EXAMPLES for path in paths(wire(name))]


def assert_refused_cleanly(exc: SchemaError, owner: str | None = None):
    assert isinstance(exc, SchemaError)
    assert "malformed message" not in exc.problem, exc  # no gap in the checks
    if owner is not None:
        assert exc.field.startswith(owner), exc


@FAST
@given(kind=st.sampled_from(KINDS), data=st.binary(max_size=200))
def test_random_bytes_only_raise_schema_error(kind, data):
    try:
        S.decode(kind, data)
    except SchemaError as exc:
        assert_refused_cleanly(exc)


@FAST
@given(name=st.sampled_from(list(PAYLOADS)), data=st.data())
def test_truncated_payloads_are_refused(name, data):
    payload = PAYLOADS[name]
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(SchemaError) as info:
        S.decode(EXAMPLES[name].KIND, payload[:cut])
    assert info.value.field == "payload"


@FAST
@given(name=st.sampled_from(list(PAYLOADS)), data=st.data())
def test_corrupted_bytes_are_refused_or_decoded(name, data):
    payload = bytearray(PAYLOADS[name])
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    try:
        S.decode(EXAMPLES[name].KIND, bytes(payload))
    except SchemaError as exc:
        assert_refused_cleanly(exc)


@FAST
@given(target=st.sampled_from(MUTABLE_PATHS), value=msgpack_values | st.just(DELETE))
def test_wrong_field_values_are_refused_by_name(target, value):
    name, path = target
    obj = wire(name)
    set_path(obj, path, value)
    cls = type(EXAMPLES[name])
    try:
        cls.from_bytes(pack(obj))
    except SchemaError as exc:
        assert_refused_cleanly(exc, owner=cls.__name__)


@FAST
@given(
    ids=st.lists(st.integers(0, 2**63 - 1), unique=True, max_size=30),
    data=st.data(),
)
def test_generated_observations_round_trip(ids, data):
    positions = data.draw(hnp.arrays(np.float64, (len(ids), 2), elements=st.floats(-1e300, 1e300)))
    fov = sorted(data.draw(st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=2)))
    message = ObservationBatch(
        observer=data.draw(st.from_regex(r"[A-Za-z0-9_.-]{1,64}", fullmatch=True)),
        seq=data.draw(st.integers(0, 2**63 - 1)),
        t=data.draw(st.floats(-S.MAX_TIME, S.MAX_TIME)),
        stamp=data.draw(st.floats(allow_nan=False, allow_infinity=False)),
        ids=ids,
        positions=positions,
        field_of_view=(fov[0], fov[1], fov[0], fov[1]),
    )
    decoded = ObservationBatch.from_bytes(message.to_bytes())
    np.testing.assert_array_equal(decoded.ids, np.array(ids, dtype=np.int64).reshape(-1))
    np.testing.assert_array_equal(decoded.positions, positions)
    assert decoded == message


@FAST
@given(n=st.integers(0, 40), n_sets=st.integers(1, 5), data=st.data())
def test_generated_sets_round_trip(n, n_sets, data):
    labels = data.draw(st.lists(st.integers(0, n_sets - 1), min_size=n, max_size=n))
    eigenvalues = data.draw(st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=8))
    sets = CoherentSets(
        t=0.5,
        step=n,
        ids=np.arange(n) * 3,
        labels=labels,
        eigenvalues=eigenvalues,
        n_sets=n_sets,
        n_observed=data.draw(st.integers(0, n)),
        stamp=1.0,
    )
    decoded = CoherentSets.from_bytes(sets.to_bytes())
    assert decoded == sets
    assert msgpack.unpackb(sets.to_bytes())["labels"] == labels
