"""Message schemas of the swarm: the one place that says what goes over zenoh.

Every message is a msgpack map of ``v`` (SCHEMA_VERSION), ``kind`` (which message it is),
then its fields in the order they are declared here. Each field is declared once, with
its kind (swarm/wire/fields.py), which checks it when a message is built, so a process
cannot publish what no one could decode, and again when one is decoded, so nothing
malformed gets past the boundary; ``RULES`` check fields against each other. Decoding
raises SchemaError, and only SchemaError, whatever the bytes.

Internal arrays are packed bytes, what outside clients read (CoherentSets, CrowdRegions)
plain msgpack; unknown keys are ignored; every size is capped (MAX_*) and checked before
anything is allocated; NaN is allowed only where it means "missing". docs/schemas.md says
why.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, Self

import msgpack
import numpy as np

from swarm.wire.fields import (
    F4,
    F8,
    I2,
    I8,
    Cap,
    Flag,
    Float,
    Id,
    Int,
    Integer,
    Nested,
    OneOf,
    OrNone,
    Packed,
    PackedMatrix,
    PackedRows,
    PlainList,
    PlainPoints,
    Record,
    Records,
    Rule,
    SchemaError,
    SourceStamps,
    Text,
    Time,
    Vector,
    at_least_one_point,
    finite,
    finite_or_nan_rows,
    int_within,
    pack_array,
    particle_ids,
    short,
    unit_interval,
    wire,
)
from swarm.wire.fields import INT64_MAX as INT64_MAX  # exported here, as before

SCHEMA_VERSION = 1
ENCODING = "application/msgpack"

# Caps, checked before allocation. A payload over MAX_PAYLOAD_BYTES is refused unread.
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
MAX_PARTICLES = 200_000
MAX_QUERY_POINTS = 100_000
MAX_EIGENVALUES = 256
MAX_SETS = 1024
MAX_SOURCES = 1024
MAX_SOURCE_NAME = 128
TIME_QUANTUM = 1e-6
"""Two world times are one time when they round to the same multiple of this (s): every
process copies the world's ``t`` from its WorldTruth, so equal times are equal floats, and
the quantum only absorbs a re-computed rounding."""
MAX_TIME = 1e12  # s (~31,700 years): a world or boat time beyond it is refused, so that
# every consumer can key, subtract and integrate times without overflow or runaway loops
MAX_WAYPOINTS = 1000
MAX_TRACK = 20_000
MISSION_PLANNERS = ("coherent", "unaware", "oracle")
MISSION_STATES = ("waiting", "uploading", "running", "lost", "reached", "failed")
CROWD_KINDS = ("entry", "exit", "waiting", "other")
MAX_POLYGON = 4096
_MAX_STR = 4096
_MAX_MAP = max(MAX_SOURCES, 64)
_MAX_ARRAY = max(MAX_PARTICLES, MAX_QUERY_POINTS)
_MAX_BIN = max(MAX_PARTICLES, MAX_QUERY_POINTS) * 2 * 8
MAX_PROBABILITIES = _MAX_BIN // 4
"""Values (points x sets) of one reply's float32 probabilities: one packed field's bytes."""

_pack_array = pack_array  # the fuzz tests build packed arrays with it


# --------------------------------------------------------------------------------------
# Kinds several messages share. Caps are given as lambdas: read when checked, so that a
# lowered MAX_* takes effect.


def _packed_points(cap: Cap) -> Packed:
    """(n, 2) float64, finite, packed."""
    return Packed(F8, (2,), cap=cap, checks=(finite,))


_TIME = Time(limit=MAX_TIME)
_PACKED_IDS = Packed(I8, cap=lambda: MAX_PARTICLES, checks=(particle_ids,))
_PLAIN_IDS = PlainList(I8, cap=lambda: MAX_PARTICLES, checks=(particle_ids,))
_PLAIN_LABELS = PlainList(I8, cap=lambda: MAX_PARTICLES)
_EIGENVALUES = PlainList(F8, cap=lambda: MAX_EIGENVALUES, checks=(finite,))
_N_SETS = Int(minimum=1, maximum=MAX_SETS)


# --------------------------------------------------------------------------------------
# The payload and the header.


def _to_bytes_payload(payload: object) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, bytearray | memoryview):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes) and not isinstance(payload, int):
        data = to_bytes()
        if isinstance(data, bytes):
            return data
    raise SchemaError("payload", f"expected bytes, got {type(payload).__name__}")


def _unpack_map(payload: object) -> object:
    data = _to_bytes_payload(payload)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise SchemaError("payload", f"{len(data)} bytes exceeds cap {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=_MAX_STR,
            max_bin_len=_MAX_BIN,
            max_array_len=_MAX_ARRAY,
            max_map_len=_MAX_MAP,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ...)
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise SchemaError("payload", f"not valid msgpack ({detail})") from None


def _required(obj: dict[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise SchemaError(f"{where}.{key}", "missing")
    return obj[key]


def _check_header(obj: dict[str, Any], kind: str, where: str) -> None:
    """``v`` is the version this build reads, ``kind`` the message expected."""
    v = _required(obj, "v", where)
    if type(v) is not int:
        raise SchemaError(f"{where}.v", f"expected an integer, got {type(v).__name__}")
    if v != SCHEMA_VERSION:
        raise SchemaError(
            f"{where}.v", f"unsupported version {v}; this build reads {SCHEMA_VERSION}"
        )
    if _required(obj, "kind", where) != kind:
        raise SchemaError(f"{where}.kind", f"expected {kind!r}, got {short(obj['kind'])}")


class Message(Record):
    """Base of every message: versioned msgpack encoding and checked decoding."""

    KIND: ClassVar[str]

    def to_dict(self) -> dict[str, Any]:
        """The msgpack map this message is encoded as."""
        return self._write_fields({"v": SCHEMA_VERSION, "kind": self.KIND})

    def to_bytes(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    @classmethod
    def from_bytes(cls, payload: object) -> Self:
        """Decode and check ``payload`` (bytes or zenoh ZBytes); raises only SchemaError."""
        try:
            return cls._from_dict(_unpack_map(payload), cls.__name__)
        except SchemaError:
            raise
        except Exception as exc:  # a gap in the checks; still a refusal, never a crash
            raise SchemaError(
                cls.__name__, f"malformed message ({type(exc).__name__}: {str(exc)[:200]})"
            ) from None

    @classmethod
    def _from_dict(cls, obj: object, where: str) -> Self:
        """Decode one (possibly nested) map; errors name ``where`` instead of the class."""
        if not isinstance(obj, dict):
            raise SchemaError(where, f"expected a msgpack map, got {type(obj).__name__}")
        _check_header(obj, cls.KIND, where)
        return cls._from_fields(obj, where)

    # Arrays make dataclass equality ambiguous; two messages are equal when they encode
    # the same.
    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.to_bytes() == other.to_bytes()

    def __hash__(self) -> int:
        return hash(self.to_bytes())


# --------------------------------------------------------------------------------------
# Rules several messages share: checks across fields, named by attribute.


def _rows(record: Any, key: str) -> int:
    return len(getattr(record, key))


def _same_rows(key: str, ids: str = "ids") -> Rule:
    """``key`` (unless None) has one row per entry of ``ids``."""

    def rule(record: Any, where: str) -> None:
        arr, n = getattr(record, key), _rows(record, ids)
        if arr is not None and arr.shape[0] != n:
            raise SchemaError(f"{where}.{key}", f"has {arr.shape[0]} rows but {ids} has {n}")

    return rule


def _check_labels(name: str, labels: np.ndarray, n_sets: int) -> None:
    if labels.size and (labels.min() < 0 or labels.max() >= n_sets):
        raise SchemaError(name, f"must be in [0, n_sets={n_sets})")


def _labels_below(key: str, n_sets: str = "n_sets") -> Rule:
    """Every label of ``key`` is a set, in ``range(n_sets)``."""

    def rule(record: Any, where: str) -> None:
        _check_labels(f"{where}.{key}", getattr(record, key), getattr(record, n_sets))

    return rule


def _count_within(key: str, ids: str = "ids") -> Rule:
    """The count ``key`` is at most the number of ``ids``."""

    def rule(record: Any, where: str) -> None:
        int_within(f"{where}.{key}", getattr(record, key), 0, _rows(record, ids))

    return rule


def _not_after(key: str, later: str) -> Rule:
    """``key`` <= ``later`` (the start of a window and its end)."""

    def rule(record: Any, where: str) -> None:
        start, end = getattr(record, key), getattr(record, later)
        if start > end:
            raise SchemaError(f"{where}.{key}", f"after {later} ({start} > {end})")

    return rule


# --------------------------------------------------------------------------------------
# Messages.


@dataclass(frozen=True, eq=False)
class WorldTruth(Message):
    """Ground truth of the simulated world (simulation only: never fused)."""

    KIND: ClassVar[str] = "world_truth"
    RULES: ClassVar[tuple[Rule, ...]] = (_same_rows("positions"),)

    t: float = wire(_TIME)
    step: int = wire(Int())
    ids: np.ndarray = wire(_PACKED_IDS)  # (n,) int64, unique, non-negative
    positions: np.ndarray = wire(_packed_points(lambda: MAX_PARTICLES))  # (n, 2)


def _field_of_view_ordered(batch: ObservationBatch, where: str) -> None:
    xmin, xmax, ymin, ymax = fov = batch.field_of_view
    if xmin > xmax or ymin > ymax:
        raise SchemaError(f"{where}.field_of_view", f"needs xmin <= xmax, ymin <= ymax: {fov}")


@dataclass(frozen=True, eq=False)
class ObservationBatch(Message):
    """The particles one aerial observer saw at world time ``t``.

    ``stamp`` is the wall-clock time of publication (time.time()), for latency; the
    field of view is (xmin, xmax, ymin, ymax) so the fusion knows which particles were
    looked for and not seen.
    """

    KIND: ClassVar[str] = "observation_batch"
    RULES: ClassVar[tuple[Rule, ...]] = (_same_rows("positions"), _field_of_view_ordered)

    observer: str = wire(Id())
    seq: int = wire(Int())
    t: float = wire(_TIME)
    stamp: float = wire(Float())
    ids: np.ndarray = wire(_PACKED_IDS)  # (n,) int64, unique, non-negative
    positions: np.ndarray = wire(_packed_points(lambda: MAX_PARTICLES))  # (n, 2)
    field_of_view: tuple[float, float, float, float] = wire(Vector(4))


@dataclass(frozen=True, eq=False)
class GliderFix(Message):
    """One glider's position and the flow velocity it sampled there.

    ``velocity`` is (NaN, NaN) when the glider has no flow sample yet (missing).
    """

    KIND: ClassVar[str] = "glider_fix"

    glider: str = wire(Id())
    seq: int = wire(Int())
    t: float = wire(_TIME)
    stamp: float = wire(Float())
    position: tuple[float, float] = wire(Vector(2))
    velocity: tuple[float, float] = wire(Vector(2, nan_ok=True))


@dataclass(frozen=True, eq=False)
class CoherentSets(Message):
    """The fusion service's latest coherent sets, on ``fleet/fusion/sets``.

    The public message: ``t``, ``ids``, ``labels`` and ``eigenvalues`` are plain msgpack
    (a float and lists) at the top level of the map, readable by any msgpack client.
    ``labels[j]`` is the set of particle ``ids[j]``, in ``range(n_sets)``. ``step`` is
    the number of snapshots fused, ``n_observed`` how many particles the latest one saw,
    ``stamp`` the wall-clock publication time, and ``source_stamps`` maps each source
    ("observer/<id>", "glider/<id>") to the latest publication stamp fused, so a
    consumer can measure end-to-end latency. ``positions`` (optional, packed (n, 2)
    float64) are the latest fused positions, a NaN row where a particle's is not known.
    ``confidence`` (optional, packed (n,) float32 in [0, 1]) is how clearly each particle
    belongs to its set (OnlineCoherentSets.confidence_); clients that do not know it
    ignore it, and a message without it decodes with None.
    """

    KIND: ClassVar[str] = "coherent_sets"
    RULES: ClassVar[tuple[Rule, ...]] = (
        _same_rows("labels"),
        _labels_below("labels"),
        _count_within("n_observed"),
        _same_rows("positions"),
        _same_rows("confidence"),
    )

    t: float = wire(_TIME)
    step: int = wire(Int())
    ids: np.ndarray = wire(_PLAIN_IDS)  # (n,) int64, unique, non-negative
    labels: np.ndarray = wire(_PLAIN_LABELS)  # (n,) int64 in [0, n_sets)
    eigenvalues: np.ndarray = wire(_EIGENVALUES)  # (k,) float64, finite
    n_sets: int = wire(_N_SETS)
    n_observed: int = wire(Integer())  # in [0, n]: a rule
    stamp: float = wire(Float())
    source_stamps: Mapping[str, float] = wire(
        SourceStamps(cap=lambda: MAX_SOURCES, name_max=MAX_SOURCE_NAME), default_factory=dict
    )
    positions: np.ndarray | None = wire(  # (n, 2) float64, NaN rows = not known
        OrNone(
            Packed(F8, (2,), cap=lambda: MAX_PARTICLES, checks=(finite_or_nan_rows,)), omit=True
        ),
        default=None,
    )
    confidence: np.ndarray | None = wire(  # (n,) float32 in [0, 1]
        OrNone(Packed(F4, cap=lambda: MAX_PARTICLES, checks=(unit_interval,)), omit=True),
        default=None,
    )

    def labels_by_id(self) -> dict[int, int]:
        """``{particle id: label}``, for consumers that look particles up by id."""
        return dict(zip(self.ids.tolist(), self.labels.tolist(), strict=True))


@dataclass(frozen=True, eq=False)
class SetsQuery(Message):
    """A query to ``fleet/fusion/query``: the latest sets, plus labels at ``points``.

    The label of a point is the set of the nearest k-means centre of its eigenfunction
    values (the fusion service's ``predict``). With ``probabilities`` the reply holds each
    point's probability of every set too (``predict_proba``).
    """

    KIND: ClassVar[str] = "sets_query"

    points: np.ndarray | None = wire(  # (m, 2) float64, finite
        OrNone(_packed_points(lambda: MAX_QUERY_POINTS)), default=None
    )
    probabilities: bool = wire(Flag(), default=False)  # no key when False


def _labels_fit_sets(reply: SetsReply, where: str) -> None:
    if reply.labels is None:
        return
    if reply.sets is None:
        raise SchemaError(f"{where}.labels", "labels need sets")
    _check_labels(f"{where}.labels", reply.labels, reply.sets.n_sets)


PROBABILITY_SUM_TOLERANCE = 1e-4  # float32 rows of up to MAX_SETS values


def _probabilities_fit_labels(reply: SetsReply, where: str) -> None:
    """One row per label, one column per set, each row summing to 1."""
    proba = reply.probabilities
    if proba is None:
        return
    name = f"{where}.probabilities"
    if reply.labels is None or reply.sets is None:
        raise SchemaError(name, "probabilities need labels")
    expected = (reply.labels.shape[0], reply.sets.n_sets)
    if proba.shape != expected:
        raise SchemaError(name, f"has shape {proba.shape}, expected {expected}")
    if proba.size > MAX_PROBABILITIES:
        raise SchemaError(name, f"{proba.size} values (points x sets), at most {MAX_PROBABILITIES}")
    if proba.size and np.abs(proba.sum(axis=1, dtype=np.float64) - 1.0).max() > (
        PROBABILITY_SUM_TOLERANCE
    ):
        raise SchemaError(name, "rows must sum to 1")


@dataclass(frozen=True, eq=False)
class SetsReply(Message):
    """The fusion queryable's reply: the latest sets, and labels at the query's points.

    ``sets`` is None while the service has no coherent sets yet; ``labels`` is present
    exactly when the query had points and there are sets (one label per point);
    ``probabilities`` (packed (m, n_sets) float32, rows summing to 1) when the query asked
    for them too.
    """

    KIND: ClassVar[str] = "sets_reply"
    RULES: ClassVar[tuple[Rule, ...]] = (_labels_fit_sets, _probabilities_fit_labels)

    sets: CoherentSets | None = wire(OrNone(Nested(CoherentSets)))
    labels: np.ndarray | None = wire(  # (m,) int64 in [0, sets.n_sets)
        OrNone(Packed(I8, cap=lambda: MAX_QUERY_POINTS)), default=None
    )
    probabilities: np.ndarray | None = wire(  # (m, sets.n_sets) float32 in [0, 1]
        OrNone(
            PackedRows(
                F4,
                cap=lambda: MAX_QUERY_POINTS,
                columns=lambda: MAX_SETS,
                checks=(unit_interval,),
            ),
            omit=True,
        ),
        default=None,
    )


@dataclass(frozen=True, eq=False)
class MissionStatus(Message):
    """The planner's view of one boat's mission, on ``fleet/planner/<boat>/status``.

    ``planner`` names the strategy that made the mission ("coherent", "unaware",
    "oracle"); ``state`` is one of MISSION_STATES ("reached" and "failed" are final, a
    "lost" boat left the fleet and the planner waits for it to return). ``t`` is the
    boat's simulated time (s) of the latest telemetry; ``time_s``, ``effort`` (m^2/s)
    and ``motor_s`` count from the mission's start. ``waypoints`` (k, 2) and ``track``
    (m, 2, the boat's positions so far, thinned) are tank metres, x east, y north.
    """

    KIND: ClassVar[str] = "mission_status"

    boat: str = wire(Id())
    planner: str = wire(OneOf(MISSION_PLANNERS))
    state: str = wire(OneOf(MISSION_STATES))
    t: float = wire(_TIME)
    stamp: float = wire(Float())
    start: tuple[float, float] = wire(Vector(2))
    goal: tuple[float, float] = wire(Vector(2))
    waypoints: np.ndarray = wire(_packed_points(lambda: MAX_WAYPOINTS))  # (k, 2)
    track: np.ndarray = wire(_packed_points(lambda: MAX_TRACK))  # (m, 2)
    time_s: float = wire(Float())
    effort: float = wire(Float())
    motor_s: float = wire(Float())
    detail: str = wire(Text(_MAX_STR), default="")

    @property
    def final(self) -> bool:
        return self.state in ("reached", "failed")

    def summary(self) -> dict[str, Any]:
        """The mission as JSON values, rounded for people: outcome, time, energy, path."""
        return {
            "planner": self.planner,
            "outcome": self.state,
            "detail": self.detail,
            "time_s": round(self.time_s, 2),
            "effort": round(self.effort, 5),
            "motor_on_s": round(self.motor_s, 2),
            "start": [round(v, 3) for v in self.start],
            "goal": [round(v, 3) for v in self.goal],
            "waypoints": np.round(self.waypoints, 3).tolist(),
            "track": np.round(self.track, 3).tolist(),
        }


def _rectangle_ordered(key: str) -> Rule:
    """The rectangle ``key`` (xmin, xmax, ymin, ymax) has xmin <= xmax and ymin <= ymax."""

    def rule(record: Any, where: str) -> None:
        xmin, xmax, ymin, ymax = box = getattr(record, key)
        if xmin > xmax or ymin > ymax:
            raise SchemaError(f"{where}.{key}", f"needs xmin <= xmax, ymin <= ymax: {box}")

    return rule


def _target_inside(claim: ObserverClaim, where: str) -> None:
    xmin, xmax, ymin, ymax = claim.rectangle
    x, y = claim.target
    if not (xmin <= x <= xmax and ymin <= y <= ymax):
        raise SchemaError(f"{where}.target", f"{claim.target} is outside the rectangle")


@dataclass(frozen=True, eq=False)
class ObserverClaim(Message):
    """Where an adaptive observer is going to look, on ``fleet/observer/<id>/claim``.

    ``target`` is the centre it flies its field of view to, ``rectangle`` (xmin, xmax, ymin,
    ymax, domain units) the field of view it will see there (a periodic axis may put xmin
    or xmax outside the domain); ``t`` is the world time it chose them at, ``stamp`` the
    wall-clock publication time. The other adaptive observers keep away from the
    rectangle (robots/adaptive_observer.py, docs/coverage.md "Live observers").
    """

    KIND: ClassVar[str] = "observer_claim"
    RULES: ClassVar[tuple[Rule, ...]] = (_rectangle_ordered("rectangle"), _target_inside)

    observer: str = wire(Id())
    seq: int = wire(Int())
    t: float = wire(_TIME)
    stamp: float = wire(Float())
    target: tuple[float, float] = wire(Vector(2))
    rectangle: tuple[float, float, float, float] = wire(Vector(4))


@dataclass(frozen=True)
class CrowdRegion(Record):
    """One coherent set of a crowd as a region: its ``label``, semantic ``kind`` (one of
    CROWD_KINDS), ``size`` (members) and ``polygon`` ((k, 2) metres, k >= 1, not closed)."""

    label: int = wire(Int(maximum=MAX_SETS - 1))
    kind: str = wire(OneOf(CROWD_KINDS))
    size: int = wire(Int(maximum=MAX_PARTICLES))
    polygon: np.ndarray = wire(
        PlainPoints(cap=lambda: MAX_POLYGON, checks=(finite, at_least_one_point))
    )


def _regions_fit_sets(message: CrowdRegions, where: str) -> None:
    """At most one region per set, each labelled with its set."""
    n_sets, regions = message.n_sets, message.regions
    if len(regions) > n_sets:
        raise SchemaError(f"{where}.regions", f"expected at most n_sets={n_sets} regions")
    for i, region in enumerate(regions):
        if region.label >= n_sets:
            raise SchemaError(f"{where}.regions[{i}].label", f"must be < n_sets={n_sets}")
    if len({r.label for r in regions}) != len(regions):
        raise SchemaError(f"{where}.regions", "two regions have the same label")


@dataclass(frozen=True, eq=False)
class CrowdRegions(Message):
    """The live crowd service's latest estimate, on ``fleet/crowd/<id>/regions``.

    Public, plain msgpack like CoherentSets: ``ids`` and ``labels`` (lists, one label per
    tracked pedestrian, in ``range(n_sets)``), ``eigenvalues``, and ``regions``, a list of
    maps ``{label, kind, size, polygon: [[x, y], ...]}`` (metres). ``t`` is the end of the
    window the estimate covers (sequence time, s), ``window_start`` its start, ``step``
    the bin it ends with, ``stamp`` the publication time (time.time()).
    """

    KIND: ClassVar[str] = "crowd_regions"
    RULES: ClassVar[tuple[Rule, ...]] = (
        _same_rows("labels"),
        _labels_below("labels"),
        _regions_fit_sets,
        _not_after("window_start", "t"),
    )

    source: str = wire(Id())
    seq: int = wire(Int())
    t: float = wire(_TIME)
    window_start: float = wire(Float())
    step: int = wire(Int())
    stamp: float = wire(Float())
    n_sets: int = wire(_N_SETS)
    ids: np.ndarray = wire(_PLAIN_IDS)  # (n,) int64, unique, non-negative
    labels: np.ndarray = wire(_PLAIN_LABELS)  # (n,) int64 in [0, n_sets)
    eigenvalues: np.ndarray = wire(_EIGENVALUES)  # (k,) float64, finite
    regions: tuple[CrowdRegion, ...] = wire(Records(CrowdRegion))


# --------------------------------------------------------------------------------------
# A sharded fusion's internal calls (estimator/sharding.py, docs/sharding.md): the reducer
# asks each shard on ``fleet/fusion/<shard id>/shard`` (a zenoh get) and the shard answers.

SHARD_OPS = (
    "status",
    "candidates",
    "reference_sums",
    "centre",
    "snapshot_sums",
    "moments",
    "scale",
    "rows",
    "assign",
    "previous_sums",
    "overlap",
    "commit",
    "restore",
    "retrack",
    "catch_up",
)
SHARD_STATUSES = ("ok", "not_ready", "missing", "refused")
MAX_SHARD_SIDE = 4096
"""Cap on a side of a shard's matrices (landmarks, features, sets)."""
MAX_SHARD_TIMES = 1024
_SIDE = lambda: MAX_SHARD_SIDE  # noqa: E731
_MATRIX = OrNone(PackedMatrix(F8, cap=_SIDE, checks=(finite,)), omit=True)
_VECTOR = OrNone(Packed(F8, cap=_SIDE, checks=(finite,)), omit=True)
_INDEX = OrNone(Packed(I8, cap=lambda: MAX_PARTICLES), omit=True)

_CALL_NEEDS = {
    "candidates": (),
    "reference_sums": ("landmarks", "projection"),
    "centre": ("mean",),
    "snapshot_sums": ("landmarks", "projection"),
    "moments": ("coefficients",),
    "scale": ("scale",),
    "rows": ("index",),
    "assign": ("centers",),
    "previous_sums": (),
    "overlap": ("centers",),
    "commit": ("centers", "mapping"),
    "status": (),
    "restore": ("landmarks", "projection", "mean"),
    "retrack": (),
    "catch_up": (),
}


def _call_complete(call: ShardCall, where: str) -> None:
    for name in _CALL_NEEDS[call.op]:
        if getattr(call, name) is None:
            raise SchemaError(f"{where}.{name}", f"missing: op {call.op!r} needs it")


def _set_labels(name: str, arr: np.ndarray) -> None:
    if arr.size and (arr.min() < 0 or arr.max() >= MAX_SETS):
        raise SchemaError(name, f"labels must be in [0, {MAX_SETS})")


@dataclass(frozen=True, eq=False)
class ShardCall(Message):
    """The reducer's call to one shard: ``op`` (one of SHARD_OPS) on the snapshot of world
    time ``t`` in the tracking that began with the reference at ``reference_t``, with the
    arrays that op needs (RULES say which). "restore" rebuilds a restarted shard from its
    saved reference: the reference landmarks, projection and feature mean, and its
    particles' last labels. "retrack": assemble the sensors' history again from world
    time ``t``, the snapshot at ``t`` the new reference (a shard whose reference is not the
    one agreed on). "catch_up": fetch the history after the shard's fused time now (it
    lacks a time its peers hold)."""

    KIND: ClassVar[str] = "shard_call"
    RULES: ClassVar[tuple[Rule, ...]] = (_call_complete,)

    op: str = wire(OneOf(SHARD_OPS))
    t: float = wire(_TIME)
    reference_t: float = wire(_TIME)
    n_sets: int = wire(_N_SETS)
    landmarks: np.ndarray | None = wire(_MATRIX, default=None)  # (m, d)
    projection: np.ndarray | None = wire(_MATRIX, default=None)  # (m, r)
    mean: np.ndarray | None = wire(_VECTOR, default=None)  # (r,)
    coefficients: np.ndarray | None = wire(_MATRIX, default=None)  # (r, k)
    scale: np.ndarray | None = wire(_VECTOR, default=None)  # (k,)
    centers: np.ndarray | None = wire(_MATRIX, default=None)  # (n_sets, k)
    against: np.ndarray | None = wire(_MATRIX, default=None)  # (n_sets, k)
    index: np.ndarray | None = wire(_INDEX, default=None)  # (s,) particle rows
    mapping: np.ndarray | None = wire(_INDEX, default=None)  # (n_sets,)
    labels: np.ndarray | None = wire(  # (the shard's particles,): a restored shard's
        OrNone(Packed(I2, cap=lambda: MAX_PARTICLES, checks=(_set_labels,)), omit=True),
        default=None,
    )


@dataclass(frozen=True, eq=False)
class ShardAnswer(Message):
    """One shard's answer to a ShardCall: ``status`` "ok" with the op's arrays, or why
    not ("not_ready": no such snapshot yet, "missing": it never had it, "refused": the
    call does not fit, ``detail`` says how). ``status`` calls answer with the shard's
    reference time, ``n`` (particles tracked), ``times`` (snapshots held, ascending) and
    ``params`` (the estimator's parameters as JSON, which the reducer's must equal), and
    ``detail`` "needs restore" from a shard restarted from its saved reference. The
    reducer checks every array's shape against its own sizes (estimator.services.shards).
    A status also carries ``count``, the snapshots the shard was handed so far (the
    reducer's measure of its progress), and ``digest``, a hash of the reference's particle
    ids (shards agree on a reference only if time, count and ids agree)."""

    KIND: ClassVar[str] = "shard_answer"

    op: str = wire(OneOf(SHARD_OPS))
    status: str = wire(OneOf(SHARD_STATUSES))
    shard: int = wire(Int(maximum=MAX_SOURCES))
    t: float = wire(_TIME)
    detail: str = wire(Text(_MAX_STR), default="")
    reference_t: float | None = wire(OrNone(_TIME, omit=True), default=None)
    n: int = wire(Int(maximum=MAX_PARTICLES), default=0)
    count: int = wire(Int(maximum=MAX_PARTICLES), default=0)
    params: str = wire(Text(_MAX_STR), default="")
    digest: str = wire(Text(_MAX_STR), default="")
    times: np.ndarray | None = wire(
        OrNone(Packed(F8, cap=lambda: MAX_SHARD_TIMES, checks=(finite,)), omit=True),
        default=None,
    )
    ranks: np.ndarray | None = wire(_INDEX, default=None)
    positions: np.ndarray | None = wire(_MATRIX, default=None)
    total: np.ndarray | None = wire(_VECTOR, default=None)
    gram: np.ndarray | None = wire(_MATRIX, default=None)
    cross: np.ndarray | None = wire(_MATRIX, default=None)
    sum_x: np.ndarray | None = wire(_VECTOR, default=None)
    sum_y: np.ndarray | None = wire(_VECTOR, default=None)
    sum_squares: np.ndarray | None = wire(_VECTOR, default=None)
    peak: np.ndarray | None = wire(_VECTOR, default=None)
    peak_index: np.ndarray | None = wire(_INDEX, default=None)
    where: np.ndarray | None = wire(_INDEX, default=None)
    values: np.ndarray | None = wire(_MATRIX, default=None)
    sums: np.ndarray | None = wire(_MATRIX, default=None)
    counts: np.ndarray | None = wire(_INDEX, default=None)
    inertia: float = wire(Float(), default=0.0)
    changed: int = wire(Int(maximum=MAX_PARTICLES), default=0)
    overlap: np.ndarray | None = wire(
        OrNone(PackedMatrix(I8, cap=lambda: MAX_SETS), omit=True), default=None
    )
    index: np.ndarray | None = wire(_INDEX, default=None)  # the shard's particle rows
    ids: np.ndarray | None = wire(_INDEX, default=None)  # their ids
    labels: np.ndarray | None = wire(
        OrNone(Packed(I2, cap=lambda: MAX_PARTICLES, checks=(_set_labels,)), omit=True),
        default=None,
    )


MESSAGES: Mapping[str, type[Message]] = MappingProxyType(
    {
        cls.KIND: cls
        for cls in (
            WorldTruth,
            ObservationBatch,
            GliderFix,
            CoherentSets,
            SetsQuery,
            SetsReply,
            MissionStatus,
            CrowdRegions,
            ShardCall,
            ShardAnswer,
            ObserverClaim,
        )
    }
)


def decode(kind: str | type[Message], payload: object) -> Message:
    """Decode ``payload`` as the message ``kind`` ("observation_batch" or the class)."""
    if isinstance(kind, type) and kind in MESSAGES.values():
        cls = kind
    elif isinstance(kind, str) and kind in MESSAGES:
        cls = MESSAGES[kind]
    else:
        raise SchemaError("kind", f"unknown message kind {short(kind)}; known: {sorted(MESSAGES)}")
    return cls.from_bytes(payload)
