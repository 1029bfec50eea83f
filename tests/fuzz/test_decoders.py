"""Property-based fuzzing of every decoder, without zenoh.

Whatever bytes arrive, each decoder either returns a message that passes its own checks
(and survives a round trip) or refuses with its one error type and a reason; nothing it
accepts makes the next stage fail; a payload that declares a huge array allocates
nothing; and valid input afterwards is still handled correctly. Decoders fuzzed:

- every message of swarm/wire/schemas.py (``Message.from_bytes``, ``schemas.decode``);
- the fusion's boundary checks (``decode_observations``, ``decode_glider_fix``: key and
  payload) and its SnapshotAssembler (duplicated, out-of-order, wild times);
- the simulated observer and glider on any truth that decodes;
- the fusion's query path (``SetsQuery`` -> ``Fuser.query``);
- MAVLink frames (swarm.wire.mavlink.Codec) and the boat's autopilot on any frame that decodes.

Over 600 lines: one strategy and one property per decoder, sharing the generators.
"""

from __future__ import annotations

import math
import tracemalloc
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator import OnlineCoherentSets, assembly
from estimator.assembly import REJECT_REASONS, Rejected, SnapshotAssembler
from estimator.fuser import Fuser
from robots import boat
from robots.boat import BoatState
from robots.flows import DoubleGyre, SingleGyre
from robots.glider import Glider
from robots.mavlink_vehicle import MavlinkVehicle
from robots.observer import Observer, ObserverSettings
from swarm.wire import keys, schemas
from swarm.wire.admission import MAX_HELD
from swarm.wire.links import Codec
from swarm.wire.mavlink import MissionItem, mavlink
from swarm.wire.schemas import SchemaError

from .strategies import (
    BAD_IDS,
    ID_TEXT,
    SAMPLE_BUILDERS,
    bad_payloads,
    counted,
    fuzz_settings,
    pack,
    sample,
    tried,
    wire,
)

KINDS = sorted(set(schemas.MESSAGES) & set(SAMPLE_BUILDERS))


def check_refusal(exc: SchemaError) -> str:
    """The refusal is clean (no gap in the checks) and maps to a counted reason."""
    assert isinstance(exc, SchemaError)
    assert "malformed message" not in exc.problem, f"a gap in the checks: {exc}"
    assert len(str(exc)) < 2000, "a hostile value must not make a huge error message"
    reason = assembly.rejection_reason(exc)
    assert reason in REJECT_REASONS
    return reason


def test_every_message_kind_has_a_fuzz_sample():
    # A new message class needs a sample in strategies.SAMPLE_BUILDERS to be fuzzed.
    assert set(schemas.MESSAGES) <= set(SAMPLE_BUILDERS)
    for kind in schemas.MESSAGES:
        message = sample(kind)
        assert schemas.decode(kind, message.to_bytes()) == message


# --------------------------------------------------------------------------------------
# The schemas.


@counted("schemas", 400)
@fuzz_settings(400)
@given(kind=st.sampled_from(KINDS), data=st.data())
def test_schema_decoders_refuse_cleanly_or_round_trip(kind, data):
    payload = data.draw(bad_payloads(kind))
    tried("schemas")
    cls = schemas.MESSAGES[kind]
    try:
        message = cls.from_bytes(payload)
    except SchemaError as exc:
        check_refusal(exc)
        return
    # Accepted: then it is a message its own checks pass, and it round-trips exactly.
    again = cls.from_bytes(message.to_bytes())
    assert again == message
    assert again.to_bytes() == message.to_bytes()


@counted("schemas", 100)
@fuzz_settings(100)
@given(kind=st.text(max_size=20) | st.sampled_from(KINDS) | st.none(), data=st.data())
def test_decode_by_kind_name_raises_only_schema_error(kind, data):
    payload = data.draw(bad_payloads(data.draw(st.sampled_from(KINDS))))
    tried("schemas")
    try:
        schemas.decode(kind, payload)
    except SchemaError as exc:
        assert "malformed message" not in exc.problem, exc


def array_fields(kind: str) -> list[tuple[str, ...]]:
    obj = wire(kind)
    out = [(k,) for k, v in obj.items() if isinstance(v, dict) and "dtype" in v]
    if kind == "sets_reply":
        out += [("sets", "positions")]
    return out


ARRAY_TARGETS = [(kind, path) for kind in KINDS for path in array_fields(kind)]


@counted("schemas", 120)
@fuzz_settings(120)
@given(target=st.sampled_from(ARRAY_TARGETS), data=st.data())
def test_huge_declared_arrays_are_refused_without_allocating(target, data):
    kind, path = target
    size = data.draw(st.sampled_from([200_001, 10**7, 10**9, 2**40, 2**62]))
    shape = data.draw(st.sampled_from([[size, 2], [2, size], [size]]))
    filler = data.draw(st.sampled_from([b"", b"\x00" * 64, b"\x00" * 4096]))
    obj = wire(kind)
    parent = obj
    for key in path[:-1]:
        parent = parent[key]
    parent[path[-1]] = {"dtype": parent[path[-1]]["dtype"], "shape": shape, "data": filler}
    payload = pack(obj)
    tried("schemas")
    tracemalloc.start()
    try:
        with pytest.raises(SchemaError) as info:
            schemas.MESSAGES[kind].from_bytes(payload)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    check_refusal(info.value)
    assert peak < 256 * 1024 + 8 * len(payload), f"{peak} bytes allocated for {len(payload)}"


@counted("schemas", 150)
@fuzz_settings(150)
@given(
    kind=st.sampled_from(["world_truth", "observation_batch", "coherent_sets"]),
    values=st.lists(st.floats(), min_size=2, max_size=12),
)
def test_nan_and_inf_positions_are_refused_unless_they_mean_missing(kind, values):
    values = values[: len(values) // 2 * 2]
    positions = np.array(values, dtype="<f8").reshape(-1, 2)
    n = positions.shape[0]
    obj = wire(kind)
    obj["ids"] = schemas._pack_array(np.arange(n, dtype="<i8"))
    obj["positions"] = schemas._pack_array(positions)
    if kind == "coherent_sets":
        obj.update(ids=list(range(n)), labels=[0] * n, n_observed=0)
        obj["confidence"] = schemas._pack_array(np.full(n, 0.5, dtype="<f4"))
    tried("schemas")
    finite_rows = np.isfinite(positions).all(axis=1)
    nan_rows = np.isnan(positions).all(axis=1)
    allowed = finite_rows.all() or (kind == "coherent_sets" and (finite_rows | nan_rows).all())
    cls = schemas.MESSAGES[kind]
    if allowed:
        decoded = cls.from_bytes(pack(obj))
        np.testing.assert_array_equal(decoded.positions, positions)
    else:
        with pytest.raises(SchemaError) as info:
            cls.from_bytes(pack(obj))
        assert check_refusal(info.value) == "non_finite"


# --------------------------------------------------------------------------------------
# The fusion's boundary and its assembler.

OBSERVATION_KEYS = (
    ID_TEXT.map(keys.observations_key)
    | BAD_IDS.map(lambda i: f"fleet/observer/{i}/observations")
    | st.sampled_from(["fleet/observer/observations", "fleet/glider/o1/fix", "", "o1"])
    | st.text(max_size=40)
)
FIX_KEYS = (
    ID_TEXT.map(keys.glider_fix_key)
    | BAD_IDS.map(lambda i: f"fleet/glider/{i}/fix")
    | st.sampled_from(["fleet/glider/fix", "fleet/observer/g1/observations"])
    | st.text(max_size=40)
)


@counted("fusion boundary", 300)
@fuzz_settings(300)
@given(which=st.sampled_from(["observations", "fix"]), data=st.data())
def test_fusion_boundary_refuses_with_a_known_reason(which, data):
    if which == "observations":
        key = data.draw(OBSERVATION_KEYS | st.just(keys.observations_key("o1")))
        kind, decode = "observation_batch", assembly.decode_observations
    else:
        key = data.draw(FIX_KEYS | st.just(keys.glider_fix_key("g1")))
        kind, decode = "glider_fix", assembly.decode_glider_fix
    payload = data.draw(bad_payloads(data.draw(st.sampled_from([kind, *KINDS]))))
    tried("fusion boundary")
    try:
        message = decode(key, payload)
    except Rejected as exc:
        assert exc.reason in REJECT_REASONS
        assert "malformed message" not in exc.detail
        return
    source = assembly.source_name(message)
    assert source.split("/", 1)[1] in key  # the key's id, checked against the payload's
    if which == "observations":
        assert message.ids.size == 0 or message.ids.max() < assembly.GLIDER_ID_BASE


TIMES = st.sampled_from([0.0, 0.1, 0.2, 0.30000000000000004, 0.3, 0.5, 1.0, 2.0, 3.0]) | (
    st.sampled_from([-1.0, 1e6, 1e12, -1e12, 5e-324])
)


@st.composite
def assembler_inputs(draw):
    """A message (valid, as the boundary lets through) or a change of the live set."""
    if draw(st.integers(0, 9)) == 0:
        return ("live", draw(st.sets(st.sampled_from(["observer/o1", "observer/o2", "glider/g1"]))))
    t = draw(TIMES)
    if draw(st.integers(0, 3)) == 0:
        return ("add", schemas.GliderFix(glider="g1", seq=0, t=t, stamp=1.0,
                                         position=(1.0, 0.5), velocity=(0.0, 0.0)))  # fmt: skip
    ids = np.array(sorted(draw(st.sets(st.integers(0, 40), max_size=25))), dtype=np.int64)
    return (
        "add",
        schemas.ObservationBatch(
            observer=draw(st.sampled_from(["o1", "o2", "unknown"])),
            seq=0,
            t=t,
            stamp=1.0,
            ids=ids,
            positions=np.full((ids.size, 2), 0.5),
            field_of_view=(0.0, 2.0, 0.0, 1.0),
        ),
    )


@counted("assembler", 100)
@fuzz_settings(100)
@given(
    inputs=st.lists(assembler_inputs(), max_size=40),
    window=st.integers(0, 4),
    patience=st.integers(1, 3),
)
def test_assembler_refuses_by_reason_and_stays_bounded(inputs, window, patience):
    reported: list[str] = []  # refusals of messages other than the one added (held ones)
    asm = SnapshotAssembler(
        window, min_observed=3, reference_patience=patience,
        reject=lambda reason, detail: reported.append(reason),
    )  # fmt: skip
    refused = 0
    snapshots = []
    for action, value in inputs:
        tried("assembler")
        if action == "live":
            snapshots += asm.set_live(value)
            continue
        try:
            snapshots += asm.add(value)
        except Rejected as exc:
            assert exc.reason in ("late", "duplicate", "too_many_sources", "too_many_open")
            refused += 1
        # Memory: the window bounds the open times, and a window per source not live.
        alone = {s for slot in asm._open.values() for s in slot.messages} - asm.live
        assert len(asm.open_times) <= (window + 1) * (1 + len(alone))
        assert asm.held_aside <= MAX_HELD * schemas.MAX_SOURCES  # and held aside, per source
    snapshots += asm.flush()
    c = asm.counts
    refusals = ("late", "duplicate", "too_many_sources", "too_many_open", "time_jump")
    assert sum(c[reason] for reason in refusals) == refused + len(reported)
    adds = sum(action == "add" for action, _ in inputs)
    assert c["accepted"] + refused + len(reported) + asm.held_aside == adds
    held = 1 if asm._best is not None else 0
    assert c["released"] == (
        c["assembled"] + c["too_few_observed"] + c["reference_incomplete"] + held
    )
    assert len(snapshots) == c["assembled"]
    for snap in snapshots:
        assert snap.positions.shape == (snap.ids.size, 2)
        assert snap.n_observed >= 3
    if snapshots:
        assert snapshots[0].reference
        assert [s.index for s in snapshots] == list(range(len(snapshots)))


@pytest.mark.parametrize("t", [1e303, -1.7976931348623157e308, 2 * schemas.MAX_TIME])
def test_a_time_no_one_can_group_is_refused_at_the_boundary(t):
    """Finite, but beyond +-MAX_TIME: refused by the decoder with a counted reason (it
    once overflowed the assembler's and the sensors' history's time keys)."""
    import msgpack

    good = schemas.ObservationBatch(
        observer="o1", seq=0, t=1.0, stamp=1.0, ids=np.arange(3),
        positions=np.zeros((3, 2)), field_of_view=(0.0, 1.0, 0.0, 1.0),
    )  # fmt: skip
    wire = msgpack.unpackb(good.to_bytes())
    wire["t"] = t
    with pytest.raises(Rejected) as info:
        assembly.decode_observations(keys.observations_key("o1"), msgpack.packb(wire))
    assert info.value.reason == "invalid"
    with pytest.raises(Rejected):
        assembly.time_key(t)


# --------------------------------------------------------------------------------------
# The simulated sensors, on any truth that decodes.


@st.composite
def decodable_truths(draw) -> schemas.WorldTruth:
    n = draw(st.integers(0, 30))
    finite = st.floats(allow_nan=False, allow_infinity=False)
    positions = draw(st.lists(finite, min_size=2 * n, max_size=2 * n))
    return schemas.WorldTruth(
        t=draw(
            st.sampled_from([0.0, 0.1, 0.2, 1.0, -5.0, 0.1000001, schemas.MAX_TIME])
            | st.floats(-schemas.MAX_TIME, schemas.MAX_TIME)
        ),
        step=draw(st.integers(0, 2**63 - 1) | st.sampled_from([0, 1, 2, 3])),
        ids=draw(st.lists(st.integers(0, 2**63 - 1), min_size=n, max_size=n, unique=True)),
        positions=np.array(positions).reshape(n, 2),
    )


@counted("observer step", 80)
@fuzz_settings(80)
@given(truths=st.lists(decodable_truths(), min_size=1, max_size=6))
def test_observer_handles_any_truth_that_decodes(truths):
    settings_ = ObserverSettings("o1", (0.0, 1.0, 0.0, 1.0), (0.1, 0.05), DoubleGyre().bounds)
    observer = Observer(settings_, np.random.default_rng(0))
    for truth in truths:
        tried("observer step")
        truth = schemas.WorldTruth.from_bytes(truth.to_bytes())
        batch = observer.step(truth, stamp=1.0)
        if batch is not None:  # what it publishes, the fusion can decode
            assert schemas.ObservationBatch.from_bytes(batch.to_bytes()) == batch


# Times on a 0.05 grid (repeated, out of order, backwards): the glider integrates a gap in
# steps no longer than the shortest one seen, so arbitrary floats (a gap of 1e-7 seen once,
# then one of 10) would cost it 1e8 RK4 steps: the wedge of the xfail test below.
GLIDER_TIMES = st.integers(-60, 200).map(lambda k: k * 0.05) | st.sampled_from([0.0, 0.1, 0.2])


@counted("glider step", 80)
@fuzz_settings(80)
@given(steps=st.lists(st.tuples(GLIDER_TIMES, st.integers(0, 50)), min_size=1, max_size=8))
def test_glider_handles_out_of_order_and_repeated_times(steps):
    glider = Glider("g1", DoubleGyre(), (0.5, 0.5), np.random.default_rng(0), noise=0.001)
    for t, world_step in steps:
        tried("glider step")
        fix = glider.step(t, world_step, stamp=1.0)
        if fix is not None:
            assert schemas.GliderFix.from_bytes(fix.to_bytes()) == fix
            assert all(map(math.isfinite, fix.position))


def test_glider_is_not_wedged_by_a_time_jump():
    # Two truths 1e-7 s apart, then one 10 s later (all valid to the schema): once 1e8
    # RK4 steps of the shortest gap seen, now robots.glider.MAX_SUBSTEPS at most.
    import signal

    glider = Glider("g1", DoubleGyre(), (0.5, 0.5), np.random.default_rng(0))
    glider.step(0.0, 0)
    glider.step(1e-7, 1)
    budget = 2.0

    def give_up(signum, frame):
        raise TimeoutError(f"glider.step(10.0) still busy after {budget} s")

    previous = signal.signal(signal.SIGALRM, give_up)
    signal.setitimer(signal.ITIMER_REAL, budget)
    try:
        fix = glider.step(10.0, 2)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert fix is None or all(map(math.isfinite, fix.position))


@counted("history query", 150)
@fuzz_settings(150)
@given(value=st.text("0123456789.e-+nainfx _E", max_size=14) | st.text(max_size=8))
def test_history_after_parameter_is_parsed_or_refused(value):
    from swarm.wire.history import History, parse_after

    tried("history query")
    history = History(4, 1000)
    for k in range(6):
        history.append(0.1 * k, b"x" * k)
    try:
        after = parse_after(value)
    except ValueError:
        return
    assert after is None or math.isfinite(after)
    selection = history.since(after)
    assert all(t > after for t in selection.times) if after is not None else selection.times


@pytest.mark.parametrize("op", ["append", "since"])
def test_history_takes_any_finite_time(op):
    """No time overflows the history's key (it once killed the observer and the glider),
    and a query for a time beyond MAX_TIME is refused, so it is answered and counted."""
    from swarm.wire.history import History, parse_after

    with pytest.raises(ValueError, match="within"):
        parse_after("1e303")

    history = History()
    if op == "append":
        history.append(1e303, b"batch")
        assert len(history) == 1
    else:
        assert history.since(1e303).times == ()


# --------------------------------------------------------------------------------------
# The fusion's queries.


@pytest.fixture(scope="module")
def fitted_fuser():
    flow = DoubleGyre()
    rng = np.random.default_rng(1)
    x0 = rng.random((60, 2)) * [2.0, 1.0]
    fuser = Fuser(OnlineCoherentSets(n_sets=3, n_features=20, random_state=0))
    ids = np.arange(60)
    from estimator.assembly import Snapshot

    for k, positions in enumerate([x0, flow.wrap(x0 + 0.01)]):
        fuser.fuse(
            Snapshot(
                t=0.1 * k,
                ids=ids,
                positions=positions,
                n_observed=60,
                source_stamps={},
                reference=k == 0,
                index=k,
                generation=0,
                released_by="complete",
            )
        )
    return fuser


@counted("fusion query", 60)
@fuzz_settings(60)
@given(data=st.data())
def test_queries_are_answered_or_refused(fitted_fuser, data):
    finite = st.floats(allow_nan=False, allow_infinity=False)
    if data.draw(st.booleans()):
        payload = data.draw(bad_payloads("sets_query"))
    else:
        n = data.draw(st.integers(0, 20))
        points = data.draw(st.lists(finite, min_size=2 * n, max_size=2 * n))
        payload = schemas.SetsQuery(points=np.array(points).reshape(n, 2)).to_bytes()
    tried("fusion query")
    try:
        query = schemas.SetsQuery.from_bytes(payload)
    except SchemaError as exc:
        check_refusal(exc)
        return
    with warnings.catch_warnings():
        # Points beyond ~1e154 overflow the kernel's squared distances (to inf, so a zero
        # kernel: the label of any far point); the estimator's warnings are errors here.
        warnings.simplefilter("ignore", RuntimeWarning)
        reply = fitted_fuser.query(query.points)
    decoded = schemas.SetsReply.from_bytes(reply.to_bytes())
    if query.points is not None:
        assert decoded.labels.shape == (query.points.shape[0],)


# --------------------------------------------------------------------------------------
# MAVLink frames and the boat's autopilot.

GCS = (255, mavlink.MAV_COMP_ID_MISSIONPLANNER)
HANDLED = [
    mavlink.MAVLink_mission_count_message,
    mavlink.MAVLink_mission_item_int_message,
    mavlink.MAVLink_mission_item_message,
    mavlink.MAVLink_mission_request_list_message,
    mavlink.MAVLink_mission_request_int_message,
    mavlink.MAVLink_mission_request_message,
    mavlink.MAVLink_mission_ack_message,
    mavlink.MAVLink_mission_clear_all_message,
    mavlink.MAVLink_mission_set_current_message,
    mavlink.MAVLink_command_long_message,
    mavlink.MAVLink_heartbeat_message,
]
_INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


@st.composite
def mavlink_messages(draw):
    """A message the autopilot handles, every field drawn: ids, seqs, frames, NaN, inf."""
    cls = draw(st.sampled_from(HANDLED))
    values = []
    for name, kind, length in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths, strict=True):
        if name in ("target_system", "target_component"):
            values.append(draw(st.sampled_from([0, 1, 1, 1, 2, 255])))
        elif name == "mission_type":
            values.append(draw(st.sampled_from([0, 0, 0, 1, 2, 255])))
        elif name in ("seq", "count"):
            values.append(draw(st.integers(0, 4) | st.integers(0, 65535)))
        elif kind in ("float", "double"):
            width = 32 if kind == "float" else 64
            values.append(draw(st.floats(width=width) | st.sampled_from([0.0, 1.0, 47.4])))
        elif kind == "char":
            values.append(draw(st.binary(max_size=length)))
        elif length:
            low, high = _INT_RANGES[kind]
            values.append(draw(st.lists(st.integers(low, high), min_size=length, max_size=length)))
        else:
            low, high = _INT_RANGES[kind]
            values.append(draw(st.integers(low, high) | st.sampled_from([0, 1, 16, 19])))
    return cls(*values)


@st.composite
def mavlink_streams(draw):
    """What arrives on a boat's link: frames of fuzzed messages, cut anywhere, with noise."""
    sender = Codec(*draw(st.sampled_from([GCS, (77, 1), (1, 1)])))
    data = b"".join(sender.encode(m) for m in draw(st.lists(mavlink_messages(), max_size=12)))
    noise = draw(st.binary(max_size=64))
    if draw(st.booleans()):
        at = draw(st.integers(0, len(data)))
        data = data[:at] + noise + data[at:]
    if data and draw(st.booleans()):  # flip a byte: a bad CRC
        buf = bytearray(data)
        buf[draw(st.integers(0, len(buf) - 1))] ^= draw(st.integers(1, 255))
        data = bytes(buf)
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=4)))
    return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]


def exchange(vehicle: MavlinkVehicle, operation, now: float, link="fuzz") -> object:
    """Run a ground-side operation against ``vehicle`` in memory, through real frames."""
    ground, air = Codec(*GCS), Codec(1, 1)
    to_vehicle = list(operation.start(now))
    for _ in range(10_000):
        if operation.done:
            break
        replies = []
        for msg in to_vehicle:
            for decoded in air.decode(ground.encode(msg)):
                replies += [o.message for o in vehicle.handle(decoded, now, link)]
        to_vehicle = []
        for reply in replies:
            for decoded in ground.decode(air.encode(reply)):
                to_vehicle += operation.handle(decoded, now)
        if not to_vehicle and not operation.done:
            now += operation.timeout
            to_vehicle = operation.poll(now) + [o.message for o in vehicle.poll(now)]
    assert operation.done
    if operation.error is not None:
        raise operation.error
    return operation.result


@counted("mavlink frames", 80)
@fuzz_settings(80)
@given(streams=st.lists(mavlink_streams(), min_size=1, max_size=4))
def test_boat_autopilot_survives_any_frames_then_takes_a_mission(streams):
    from planner.ground import Download, Upload

    decoder = Codec(1, 1)
    vehicle = MavlinkVehicle()
    flow = SingleGyre()
    state = BoatState(0.5, 0.5, 0.0)
    now = 0.0
    for chunks in streams:
        for chunk in chunks:
            tried("mavlink frames")
            for msg in decoder.decode(chunk):
                vehicle.handle(msg, now, "fuzz")
            vehicle.poll(now)
        for _ in range(3):  # the boat keeps running whatever mission it took
            command, out = vehicle.update(now, state)
            state = boat.step(state, command, flow, state.t, 0.1, vehicle.config.limits)
            for o in out:
                Codec(1, 1).encode(o.message)  # telemetry still encodes
            now += 0.1
        assert all(map(math.isfinite, (state.x, state.y, state.heading)))
    # Valid traffic afterwards: once a half-done fuzzed upload has timed out, a ground
    # station uploads a mission and reads the same one back.
    now += 60.0
    vehicle.poll(now)
    vehicle.poll(now + 60.0)
    items = [
        MissionItem(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_WAYPOINT, x=1.0, y=2.0),
        MissionItem(1, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_LOITER_TIME,
                    (5.0, 0.0, 0.0, 0.0), x=2.0, y=3.0),
    ]  # fmt: skip
    assert exchange(vehicle, Upload(items, 1, 1), now + 200.0) == 2
    back = exchange(vehicle, Download(1, 1), now + 201.0)
    assert len(back) == 2 and all(a.close_to(b) for a, b in zip(items, back, strict=True))


@counted("mavlink samples", 150)
@fuzz_settings(150)
@given(chunks=st.lists(st.binary(max_size=400), max_size=6))
def test_sample_decoder_loses_nothing_after_a_bad_sample(chunks):
    """Zenoh samples are framed: garbage in one sample never costs the next one a frame."""
    decoder = Codec(1, 1)
    for chunk in chunks:
        tried("mavlink samples")
        decoder.decode_sample(chunk)
    good = Codec(*GCS).encode(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    assert [m.get_type() for m in decoder.decode_sample(good)] == ["MISSION_REQUEST_LIST"]


@counted("mavlink frames", 150)
@fuzz_settings(150)
@given(chunks=st.lists(st.binary(max_size=400), max_size=6), data=st.data())
def test_frame_decoder_counts_garbage_and_decodes_what_follows(chunks, data):
    decoder = Codec(1, 1)
    for chunk in chunks:
        tried("mavlink frames")
        decoder.decode(chunk)
    # Garbage may leave what looks like the header of a frame up to 280 bytes long, which
    # then swallows the good frames that follow until its CRC fails (one stray 0xFD byte
    # costs 19 of these 15-byte frames): the stream recovers within 40 frames.
    sender = Codec(*GCS)
    good = sender.encode(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    decoded = []
    for _ in range(40):
        decoded += decoder.decode(good)
    assert decoded and {m.get_type() for m in decoded} == {"MISSION_REQUEST_LIST"}
    assert decoder.decode(good)[0].get_type() == "MISSION_REQUEST_LIST"  # in step again
