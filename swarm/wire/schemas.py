"""Message schemas of the swarm: the one place that says what goes over zenoh.

Every message is a msgpack map holding ``v`` (the schema version, SCHEMA_VERSION) and
``kind`` (which message it is), then its fields. Each message is a frozen dataclass that
checks its fields when built, so a process cannot publish what no one could decode, and
``from_bytes`` checks everything again, so nothing malformed gets past the boundary.
Decoding raises SchemaError, and only SchemaError, whatever the bytes: random bytes,
truncated msgpack, wrong types, a shape that does not fit the data.

Encodings, and why:

- Variable-length numeric arrays of internal messages (positions, ids) are packed maps
  ``{"dtype": "<f8", "shape": [n, 2], "data": <raw little-endian bytes>}``: 16 bytes a
  point instead of msgpack's 18 plus a list header per row, and decoding is one
  ``numpy.frombuffer`` instead of a Python loop. The dtype must be exactly the one the
  field expects; nothing is cast silently.
- ``CoherentSets`` is the public message an outside client reads: its ``t``, ``ids``,
  ``labels`` and ``eigenvalues`` are plain msgpack values (float, lists of ints, list of
  floats) so any msgpack library reads them without knowing our packing.
- Fixed 2- and 4-vectors (a glider's position, a field of view) are plain lists of
  floats: packing would cost more than it saves.

Decoders ignore map keys they do not know, so a field can be added without a new
version; removing or changing a field needs a new SCHEMA_VERSION. Every size is capped
(MAX_*) and checked before anything is allocated, so a message that declares a huge
array cannot exhaust memory. NaN is allowed only where it means "missing" (a glider's
velocity that was not sampled; a fused position that is not known), never in place of
a value that is required.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Self

import msgpack
import numpy as np

from swarm.wire import keys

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
_MAX_STR = 4096
_MAX_MAP = max(MAX_SOURCES, 64)
_MAX_ARRAY = max(MAX_PARTICLES, MAX_QUERY_POINTS)
_MAX_BIN = max(MAX_PARTICLES, MAX_QUERY_POINTS) * 2 * 8

INT64_MAX = 2**63 - 1
F8 = np.dtype("<f8")
I8 = np.dtype("<i8")


class SchemaError(ValueError):
    """A message that does not fit its schema; ``field`` says where, ``problem`` what."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


# --------------------------------------------------------------------------------------
# Field checks. Each takes the full field name ("ObservationBatch.ids") for its errors.


def _int(name: str, value: object, minimum: int = 0, maximum: int = INT64_MAX) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise SchemaError(name, f"expected an integer, got {type(value).__name__}")
    value = int(value)
    if not minimum <= value <= maximum:
        raise SchemaError(name, f"must be in [{minimum}, {maximum}], got {value}")
    return value


def _float(name: str, value: object, finite: bool = True) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(
        value, int | float | np.integer | np.floating
    ):
        raise SchemaError(name, f"expected a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise SchemaError(name, "integer too large for a float") from None
    if finite and not math.isfinite(value):
        raise SchemaError(name, f"must be finite, got {value}")
    return value


def _time(name: str, value: object) -> float:
    """A world (or simulated) time: finite and within +-MAX_TIME seconds."""
    t = _float(name, value)
    if not abs(t) <= MAX_TIME:
        raise SchemaError(name, f"must be within +-{MAX_TIME:g} s, got {t:g}")
    return t


def _id(name: str, value: object) -> str:
    try:
        return keys.validate_id(value, "id")
    except keys.KeyExprError as exc:
        raise SchemaError(name, str(exc)) from None


def _floats(name: str, value: object, size: int, nan_ok: bool = False) -> tuple[float, ...]:
    """A fixed-size vector of floats: finite, or (with nan_ok) all NaN for "missing"."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, list | tuple):
        raise SchemaError(name, f"expected {size} numbers, got {type(value).__name__}")
    if len(value) != size:
        raise SchemaError(name, f"expected {size} numbers, got {len(value)}")
    out = tuple(_float(f"{name}[{i}]", x, finite=False) for i, x in enumerate(value))
    nans = sum(math.isnan(x) for x in out)
    if nan_ok and nans == size:
        return out
    if nans or any(math.isinf(x) for x in out):
        missing = " (all NaN means missing)" if nan_ok else ""
        raise SchemaError(name, f"must be finite{missing}, got {list(out)}")
    return out


def _array(
    name: str, value: object, dtype: np.dtype, tail: tuple[int, ...], cap: int
) -> np.ndarray:
    """A read-only copy of ``value`` as ``dtype`` with shape ``(n, *tail)``, n <= cap.

    Kinds must fit: integers may become floats, but nothing becomes an integer that was
    not one (a float id is a bug upstream), and bools, strings and objects are refused.
    """
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError, OverflowError) as exc:
        raise SchemaError(name, f"not an array ({exc})") from None
    if arr.size == 0:
        arr = arr.reshape((0, *tail)) if arr.ndim <= 1 else arr
        arr = arr.astype(dtype)
    kinds = "iu" if dtype.kind == "i" else "iuf"
    if arr.dtype.kind not in kinds:
        want = "integers" if dtype.kind == "i" else "real numbers"
        raise SchemaError(name, f"expected {want}, got dtype {arr.dtype}")
    shape = ("n", *tail)
    if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail:
        raise SchemaError(name, f"expected shape {_shape_text(shape)}, got {arr.shape}")
    if arr.shape[0] > cap:
        raise SchemaError(name, f"holds {arr.shape[0]} rows, at most {cap}")
    if dtype.kind == "i" and arr.size:
        if arr.dtype.kind == "u" and arr.max() > INT64_MAX:
            raise SchemaError(name, "values do not fit in int64")
    out = np.array(arr, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


def _short(value: object, limit: int = 60) -> str:
    """repr for an error message, cut short: a hostile value must not make a huge one."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _shape_text(shape: tuple[object, ...]) -> str:
    return "(" + ", ".join(map(str, shape)) + (",)" if len(shape) == 1 else ")")


def _finite(name: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        raise SchemaError(name, "must be finite (no NaN or inf)")


def _finite_or_nan_rows(name: str, arr: np.ndarray) -> None:
    """Each row all finite, or all NaN ("not known"); never inf, never half a row."""
    if np.isinf(arr).any():
        raise SchemaError(name, "holds inf (a NaN row marks a missing value)")
    nan = np.isnan(arr)
    if (nan.any(axis=1) != nan.all(axis=1)).any():
        raise SchemaError(name, "a row is partly NaN: not finite (a missing row is all NaN)")


def _particle_ids(name: str, value: object) -> np.ndarray:
    ids = _array(name, value, I8, (), MAX_PARTICLES)
    if ids.size and ids.min() < 0:
        raise SchemaError(name, f"ids must be non-negative, got {int(ids.min())}")
    if np.unique(ids).size != ids.size:
        raise SchemaError(name, "ids must be unique")
    return ids


def _rows_match(name: str, arr: np.ndarray, ids_name: str, n: int) -> None:
    if arr.shape[0] != n:
        raise SchemaError(name, f"has {arr.shape[0]} rows but {ids_name} has {n}")


def _points(name: str, value: object, cap: int) -> np.ndarray:
    """An (n, 2) float64 array of finite points (positions, waypoints, a polygon)."""
    points = _array(name, value, F8, (2,), cap)
    _finite(name, points)
    return points


def _labels(name: str, value: object, n_sets: int, cap: int, rows: int | None = None) -> np.ndarray:
    """(n,) int64 set labels in [0, n_sets); with ``rows``, one per id."""
    labels = _array(name, value, I8, (), cap)
    if rows is not None:
        _rows_match(name, labels, "ids", rows)
    if labels.size and (labels.min() < 0 or labels.max() >= n_sets):
        raise SchemaError(name, f"must be in [0, n_sets={n_sets})")
    return labels


def _estimate(
    c: str, ids: object, n_sets: object, labels: object, eigenvalues: object
) -> dict[str, Any]:
    """The checked ``ids``, ``n_sets``, ``labels`` and ``eigenvalues`` of an estimate."""
    ids = _particle_ids(f"{c}.ids", ids)
    n_sets = _int(f"{c}.n_sets", n_sets, minimum=1, maximum=MAX_SETS)
    labels = _labels(f"{c}.labels", labels, n_sets, MAX_PARTICLES, rows=ids.size)
    eigenvalues = _array(f"{c}.eigenvalues", eigenvalues, F8, (), MAX_EIGENVALUES)
    _finite(f"{c}.eigenvalues", eigenvalues)
    return {"ids": ids, "n_sets": n_sets, "labels": labels, "eigenvalues": eigenvalues}


def _one_of(name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise SchemaError(name, f"must be one of {choices}, got {_short(value)}")


def _set(obj: object, **values: Any) -> None:
    for key, value in values.items():
        object.__setattr__(obj, key, value)


# --------------------------------------------------------------------------------------
# Wire helpers.


def _pack_array(arr: np.ndarray) -> dict[str, Any]:
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def _unpack_array(name: str, obj: object, dtype: np.dtype, ndim: int, cap: int) -> np.ndarray:
    """Decode a packed array map; checks dtype, shape and byte count, allocates nothing."""
    if not isinstance(obj, dict):
        raise SchemaError(
            name, f"expected a packed array {{dtype, shape, data}}, got {type(obj).__name__}"
        )
    for part in ("dtype", "shape", "data"):
        if part not in obj:
            raise SchemaError(f"{name}.{part}", "missing")
    if obj["dtype"] != dtype.str:
        raise SchemaError(f"{name}.dtype", f"must be {dtype.str!r}, got {_short(obj['dtype'])}")
    shape = obj["shape"]
    if not isinstance(shape, list) or len(shape) != ndim:
        raise SchemaError(f"{name}.shape", f"expected a list of {ndim} sizes, got {_short(shape)}")
    for i, size in enumerate(shape):
        if type(size) is not int or size < 0:
            raise SchemaError(
                f"{name}.shape", f"sizes must be non-negative ints, got {_short(shape)}"
            )
        if size > cap:
            raise SchemaError(f"{name}.shape", f"size {size} in axis {i} exceeds cap {cap}")
    data = obj["data"]
    if not isinstance(data, bytes):
        raise SchemaError(f"{name}.data", f"expected bytes, got {type(data).__name__}")
    needed = math.prod(shape) * dtype.itemsize
    if len(data) != needed:
        raise SchemaError(
            f"{name}.data", f"holds {len(data)} bytes, shape {shape} of {dtype.str} needs {needed}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _plain_list(name: str, obj: object, dtype: np.dtype, cap: int) -> np.ndarray:
    """A plain msgpack list of ints (dtype int64) or numbers (float64), at most cap long."""
    if not isinstance(obj, list):
        raise SchemaError(name, f"expected a list, got {type(obj).__name__}")
    if len(obj) > cap:
        raise SchemaError(name, f"holds {len(obj)} values, at most {cap}")
    allowed = {int} if dtype.kind == "i" else {int, float}
    if not set(map(type, obj)) <= allowed:  # one C-level pass; find the culprit only on error
        i, x = next((i, x) for i, x in enumerate(obj) if type(x) not in allowed)
        want = "an integer" if dtype.kind == "i" else "a number"
        raise SchemaError(f"{name}[{i}]", f"expected {want}, got {type(x).__name__}")
    try:
        return np.array(obj, dtype=dtype)
    except OverflowError:
        raise SchemaError(name, f"values do not fit in {dtype}") from None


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


def _plain_estimate(f: _Fields) -> dict[str, np.ndarray]:
    """``ids``, ``labels`` and ``eigenvalues`` of a public message (plain msgpack lists)."""
    return {
        "ids": _plain_list(f.name("ids"), f["ids"], I8, MAX_PARTICLES),
        "labels": _plain_list(f.name("labels"), f["labels"], I8, MAX_PARTICLES),
        "eigenvalues": _plain_list(f.name("eigenvalues"), f["eigenvalues"], F8, MAX_EIGENVALUES),
    }


class _Fields:
    """The fields of one wire map, after its header is checked; errors name ``where.field``."""

    def __init__(self, obj: object, kind: str, where: str):
        if not isinstance(obj, dict):
            raise SchemaError(where, f"expected a msgpack map, got {type(obj).__name__}")
        self.obj, self.where = obj, where
        v = self["v"]
        if type(v) is not int:
            raise SchemaError(self.name("v"), f"expected an integer, got {type(v).__name__}")
        if v != SCHEMA_VERSION:
            raise SchemaError(
                self.name("v"), f"unsupported version {v}; this build reads {SCHEMA_VERSION}"
            )
        if self["kind"] != kind:
            raise SchemaError(self.name("kind"), f"expected {kind!r}, got {_short(self['kind'])}")

    def name(self, key: str) -> str:
        return f"{self.where}.{key}"

    def __getitem__(self, key: str) -> Any:
        if key not in self.obj:
            raise SchemaError(self.name(key), "missing")
        return self.obj[key]

    def get(self, key: str) -> Any:
        return self.obj.get(key)

    def array(self, key: str, dtype: np.dtype, ndim: int, cap: int) -> np.ndarray:
        return _unpack_array(self.name(key), self[key], dtype, ndim, cap)

    def optional_array(self, key: str, dtype: np.dtype, ndim: int, cap: int) -> np.ndarray | None:
        value = self.get(key)
        return None if value is None else _unpack_array(self.name(key), value, dtype, ndim, cap)


# --------------------------------------------------------------------------------------
# Messages.


class Message:
    """Base of every message: versioned msgpack encoding and checked decoding."""

    KIND: ClassVar[str]

    def _wire(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """The msgpack map this message is encoded as."""
        return {"v": SCHEMA_VERSION, "kind": self.KIND, **self._wire()}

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
        try:
            return cls._from_wire(_Fields(obj, cls.KIND, where))
        except SchemaError as exc:
            if where != cls.__name__ and exc.field.startswith(cls.__name__ + "."):
                raise SchemaError(where + exc.field[len(cls.__name__) :], exc.problem) from None
            raise

    # Arrays make dataclass equality ambiguous; two messages are equal when they encode
    # the same.
    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.to_bytes() == other.to_bytes()

    def __hash__(self) -> int:
        return hash(self.to_bytes())


@dataclass(frozen=True, eq=False)
class WorldTruth(Message):
    """Ground truth of the simulated world (simulation only: never fused)."""

    KIND: ClassVar[str] = "world_truth"

    t: float
    step: int
    ids: np.ndarray  # (n,) int64, unique, non-negative
    positions: np.ndarray  # (n, 2) float64, finite

    def __post_init__(self) -> None:
        c = type(self).__name__
        ids = _particle_ids(f"{c}.ids", self.ids)
        positions = _points(f"{c}.positions", self.positions, MAX_PARTICLES)
        _rows_match(f"{c}.positions", positions, "ids", ids.size)
        _set(
            self,
            t=_time(f"{c}.t", self.t),
            step=_int(f"{c}.step", self.step),
            ids=ids,
            positions=positions,
        )

    def _wire(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "step": self.step,
            "ids": _pack_array(self.ids),
            "positions": _pack_array(self.positions),
        }

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        return cls(
            t=f["t"],
            step=f["step"],
            ids=f.array("ids", I8, 1, MAX_PARTICLES),
            positions=f.array("positions", F8, 2, MAX_PARTICLES),
        )


@dataclass(frozen=True, eq=False)
class ObservationBatch(Message):
    """The particles one aerial observer saw at world time ``t``.

    ``stamp`` is the wall-clock time of publication (time.time()), for latency; the
    field of view is (xmin, xmax, ymin, ymax) so the fusion knows which particles were
    looked for and not seen.
    """

    KIND: ClassVar[str] = "observation_batch"

    observer: str
    seq: int
    t: float
    stamp: float
    ids: np.ndarray  # (n,) int64, unique, non-negative
    positions: np.ndarray  # (n, 2) float64, finite
    field_of_view: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        c = type(self).__name__
        ids = _particle_ids(f"{c}.ids", self.ids)
        positions = _points(f"{c}.positions", self.positions, MAX_PARTICLES)
        _rows_match(f"{c}.positions", positions, "ids", ids.size)
        fov = _floats(f"{c}.field_of_view", self.field_of_view, 4)
        if fov[0] > fov[1] or fov[2] > fov[3]:
            raise SchemaError(f"{c}.field_of_view", f"needs xmin <= xmax, ymin <= ymax: {fov}")
        _set(
            self,
            observer=_id(f"{c}.observer", self.observer),
            seq=_int(f"{c}.seq", self.seq),
            t=_time(f"{c}.t", self.t),
            stamp=_float(f"{c}.stamp", self.stamp),
            ids=ids,
            positions=positions,
            field_of_view=fov,
        )

    def _wire(self) -> dict[str, Any]:
        return {
            "observer": self.observer,
            "seq": self.seq,
            "t": self.t,
            "stamp": self.stamp,
            "ids": _pack_array(self.ids),
            "positions": _pack_array(self.positions),
            "field_of_view": list(self.field_of_view),
        }

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        return cls(
            observer=f["observer"],
            seq=f["seq"],
            t=f["t"],
            stamp=f["stamp"],
            ids=f.array("ids", I8, 1, MAX_PARTICLES),
            positions=f.array("positions", F8, 2, MAX_PARTICLES),
            field_of_view=f["field_of_view"],
        )


@dataclass(frozen=True, eq=False)
class GliderFix(Message):
    """One glider's position and the flow velocity it sampled there.

    ``velocity`` is (NaN, NaN) when the glider has no flow sample yet (missing).
    """

    KIND: ClassVar[str] = "glider_fix"

    glider: str
    seq: int
    t: float
    stamp: float
    position: tuple[float, float]
    velocity: tuple[float, float]

    def __post_init__(self) -> None:
        c = type(self).__name__
        _set(
            self,
            glider=_id(f"{c}.glider", self.glider),
            seq=_int(f"{c}.seq", self.seq),
            t=_time(f"{c}.t", self.t),
            stamp=_float(f"{c}.stamp", self.stamp),
            position=_floats(f"{c}.position", self.position, 2),
            velocity=_floats(f"{c}.velocity", self.velocity, 2, nan_ok=True),
        )

    def _wire(self) -> dict[str, Any]:
        return {
            "glider": self.glider,
            "seq": self.seq,
            "t": self.t,
            "stamp": self.stamp,
            "position": list(self.position),
            "velocity": list(self.velocity),
        }

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        return cls(
            glider=f["glider"],
            seq=f["seq"],
            t=f["t"],
            stamp=f["stamp"],
            position=f["position"],
            velocity=f["velocity"],
        )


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
    """

    KIND: ClassVar[str] = "coherent_sets"

    t: float
    step: int
    ids: np.ndarray  # (n,) int64, unique, non-negative
    labels: np.ndarray  # (n,) int64 in [0, n_sets)
    eigenvalues: np.ndarray  # (k,) float64, finite
    n_sets: int
    n_observed: int
    stamp: float
    source_stamps: Mapping[str, float] = field(default_factory=dict)
    positions: np.ndarray | None = None  # (n, 2) float64, NaN rows = not known

    def __post_init__(self) -> None:
        c = type(self).__name__
        estimate = _estimate(c, self.ids, self.n_sets, self.labels, self.eigenvalues)
        ids = estimate["ids"]
        positions = None
        if self.positions is not None:
            positions = _array(f"{c}.positions", self.positions, F8, (2,), MAX_PARTICLES)
            _finite_or_nan_rows(f"{c}.positions", positions)
            _rows_match(f"{c}.positions", positions, "ids", ids.size)
        _set(
            self,
            t=_time(f"{c}.t", self.t),
            step=_int(f"{c}.step", self.step),
            **estimate,
            n_observed=_int(f"{c}.n_observed", self.n_observed, maximum=ids.size),
            stamp=_float(f"{c}.stamp", self.stamp),
            source_stamps=_source_stamps(f"{c}.source_stamps", self.source_stamps),
            positions=positions,
        )

    def _wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "t": self.t,
            "step": self.step,
            "ids": self.ids.tolist(),
            "labels": self.labels.tolist(),
            "eigenvalues": self.eigenvalues.tolist(),
            "n_sets": self.n_sets,
            "n_observed": self.n_observed,
            "stamp": self.stamp,
            "source_stamps": dict(self.source_stamps),
        }
        if self.positions is not None:
            out["positions"] = _pack_array(self.positions)
        return out

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        return cls(
            t=f["t"],
            step=f["step"],
            **_plain_estimate(f),
            n_sets=f["n_sets"],
            n_observed=f["n_observed"],
            stamp=f["stamp"],
            source_stamps=f["source_stamps"],
            positions=f.optional_array("positions", F8, 2, MAX_PARTICLES),
        )

    def labels_by_id(self) -> dict[int, int]:
        """``{particle id: label}``, for consumers that look particles up by id."""
        return dict(zip(self.ids.tolist(), self.labels.tolist(), strict=True))


def _source_stamps(name: str, value: object) -> Mapping[str, float]:
    if not isinstance(value, Mapping):
        raise SchemaError(name, f"expected a map of source -> stamp, got {type(value).__name__}")
    if len(value) > MAX_SOURCES:
        raise SchemaError(name, f"holds {len(value)} sources, at most {MAX_SOURCES}")
    out: dict[str, float] = {}
    for source, stamp in value.items():
        if not isinstance(source, str) or not 0 < len(source) <= MAX_SOURCE_NAME:
            raise SchemaError(
                name, f"source names must be strings of 1 to {MAX_SOURCE_NAME} characters"
            )
        out[source] = _float(f"{name}[{source!r}]", stamp)
    return MappingProxyType(out)


@dataclass(frozen=True, eq=False)
class SetsQuery(Message):
    """A query to ``fleet/fusion/query``: the latest sets, plus labels at ``points``.

    The label of a point is the set its nearest fused particle belongs to (the fusion
    service's ``predict``).
    """

    KIND: ClassVar[str] = "sets_query"

    points: np.ndarray | None = None  # (m, 2) float64, finite

    def __post_init__(self) -> None:
        if self.points is not None:
            name = f"{type(self).__name__}.points"
            _set(self, points=_points(name, self.points, MAX_QUERY_POINTS))

    def _wire(self) -> dict[str, Any]:
        return {"points": None if self.points is None else _pack_array(self.points)}

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        return cls(points=f.optional_array("points", F8, 2, MAX_QUERY_POINTS))


@dataclass(frozen=True, eq=False)
class SetsReply(Message):
    """The fusion queryable's reply: the latest sets, and labels at the query's points.

    ``sets`` is None while the service has no coherent sets yet; ``labels`` is present
    exactly when the query had points and there are sets (one label per point).
    """

    KIND: ClassVar[str] = "sets_reply"

    sets: CoherentSets | None
    labels: np.ndarray | None = None  # (m,) int64 in [0, sets.n_sets)

    def __post_init__(self) -> None:
        name = f"{type(self).__name__}"
        if self.sets is not None and not isinstance(self.sets, CoherentSets):
            raise SchemaError(f"{name}.sets", f"expected CoherentSets, got {type(self.sets)}")
        if self.labels is not None:
            if self.sets is None:
                raise SchemaError(f"{name}.labels", "labels need sets")
            labels = _labels(f"{name}.labels", self.labels, self.sets.n_sets, MAX_QUERY_POINTS)
            _set(self, labels=labels)

    def _wire(self) -> dict[str, Any]:
        return {
            "sets": None if self.sets is None else self.sets.to_dict(),
            "labels": None if self.labels is None else _pack_array(self.labels),
        }

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        sets = f.get("sets")
        return cls(
            sets=None if sets is None else CoherentSets._from_dict(sets, f.name("sets")),
            labels=f.optional_array("labels", I8, 1, MAX_QUERY_POINTS),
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

    boat: str
    planner: str
    state: str
    t: float
    stamp: float
    start: tuple[float, float]
    goal: tuple[float, float]
    waypoints: np.ndarray  # (k, 2) float64, finite
    track: np.ndarray  # (m, 2) float64, finite
    time_s: float
    effort: float
    motor_s: float
    detail: str = ""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _one_of(f"{c}.planner", self.planner, MISSION_PLANNERS)
        _one_of(f"{c}.state", self.state, MISSION_STATES)
        if not isinstance(self.detail, str) or len(self.detail) > _MAX_STR:
            raise SchemaError(f"{c}.detail", f"expected a string of at most {_MAX_STR} chars")
        waypoints = _points(f"{c}.waypoints", self.waypoints, MAX_WAYPOINTS)
        track = _points(f"{c}.track", self.track, MAX_TRACK)
        _set(
            self,
            boat=_id(f"{c}.boat", self.boat),
            t=_time(f"{c}.t", self.t),
            stamp=_float(f"{c}.stamp", self.stamp),
            start=_floats(f"{c}.start", self.start, 2),
            goal=_floats(f"{c}.goal", self.goal, 2),
            time_s=_float(f"{c}.time_s", self.time_s),
            effort=_float(f"{c}.effort", self.effort),
            motor_s=_float(f"{c}.motor_s", self.motor_s),
            waypoints=waypoints,
            track=track,
        )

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

    def _wire(self) -> dict[str, Any]:
        return {
            "boat": self.boat,
            "planner": self.planner,
            "state": self.state,
            "t": self.t,
            "stamp": self.stamp,
            "start": list(self.start),
            "goal": list(self.goal),
            "waypoints": _pack_array(self.waypoints),
            "track": _pack_array(self.track),
            "time_s": self.time_s,
            "effort": self.effort,
            "motor_s": self.motor_s,
            "detail": self.detail,
        }

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        return cls(
            boat=f["boat"],
            planner=f["planner"],
            state=f["state"],
            t=f["t"],
            stamp=f["stamp"],
            start=f["start"],
            goal=f["goal"],
            waypoints=f.array("waypoints", F8, 2, MAX_WAYPOINTS),
            track=f.array("track", F8, 2, MAX_TRACK),
            time_s=f["time_s"],
            effort=f["effort"],
            motor_s=f["motor_s"],
            detail=f.get("detail") or "",
        )


# Crowd regions (appended): the live crowd service's coherent sets as regions of the scene.
CROWD_KINDS = ("entry", "exit", "waiting", "other")
MAX_POLYGON = 4096


@dataclass(frozen=True)
class CrowdRegion:
    """One coherent set of a crowd as a region: its ``label``, semantic ``kind`` (one of
    CROWD_KINDS), ``size`` (members) and ``polygon`` ((k, 2) metres, k >= 1, not closed)."""

    label: int
    kind: str
    size: int
    polygon: np.ndarray

    def __post_init__(self) -> None:
        c = type(self).__name__
        _one_of(f"{c}.kind", self.kind, CROWD_KINDS)
        polygon = _points(f"{c}.polygon", self.polygon, MAX_POLYGON)
        if polygon.shape[0] == 0:
            raise SchemaError(f"{c}.polygon", "needs at least one vertex")
        _set(
            self,
            label=_int(f"{c}.label", self.label, maximum=MAX_SETS - 1),
            size=_int(f"{c}.size", self.size, maximum=MAX_PARTICLES),
            polygon=polygon,
        )

    def wire(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "kind": self.kind,
            "size": self.size,
            "polygon": self.polygon.tolist(),
        }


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

    source: str
    seq: int
    t: float
    window_start: float
    step: int
    stamp: float
    n_sets: int
    ids: np.ndarray  # (n,) int64, unique, non-negative
    labels: np.ndarray  # (n,) int64 in [0, n_sets)
    eigenvalues: np.ndarray  # (k,) float64, finite
    regions: tuple[CrowdRegion, ...]

    def __post_init__(self) -> None:
        c = type(self).__name__
        estimate = _estimate(c, self.ids, self.n_sets, self.labels, self.eigenvalues)
        n_sets = estimate["n_sets"]
        if not isinstance(self.regions, list | tuple) or len(self.regions) > n_sets:
            raise SchemaError(f"{c}.regions", f"expected at most n_sets={n_sets} regions")
        regions = []
        for i, region in enumerate(self.regions):
            if not isinstance(region, CrowdRegion):
                raise SchemaError(f"{c}.regions[{i}]", f"expected a CrowdRegion, got "
                                  f"{type(region).__name__}")  # fmt: skip
            if region.label >= n_sets:
                raise SchemaError(f"{c}.regions[{i}].label", f"must be < n_sets={n_sets}")
            regions.append(region)
        if len({r.label for r in regions}) != len(regions):
            raise SchemaError(f"{c}.regions", "two regions have the same label")
        window_start = _float(f"{c}.window_start", self.window_start)
        t = _time(f"{c}.t", self.t)
        if window_start > t:
            raise SchemaError(f"{c}.window_start", f"after t ({window_start} > {t})")
        _set(
            self,
            source=_id(f"{c}.source", self.source),
            seq=_int(f"{c}.seq", self.seq),
            t=t,
            window_start=window_start,
            step=_int(f"{c}.step", self.step),
            stamp=_float(f"{c}.stamp", self.stamp),
            **estimate,
            regions=tuple(regions),
        )

    def _wire(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "seq": self.seq,
            "t": self.t,
            "window_start": self.window_start,
            "step": self.step,
            "stamp": self.stamp,
            "n_sets": self.n_sets,
            "ids": self.ids.tolist(),
            "labels": self.labels.tolist(),
            "eigenvalues": self.eigenvalues.tolist(),
            "regions": [r.wire() for r in self.regions],
        }

    @classmethod
    def _from_wire(cls, f: _Fields) -> Self:
        raw = f["regions"]
        if not isinstance(raw, list):
            raise SchemaError(f.name("regions"), f"expected a list, got {type(raw).__name__}")
        regions = []
        for i, item in enumerate(raw):
            name = f"{f.name('regions')}[{i}]"
            if not isinstance(item, dict):
                raise SchemaError(name, f"expected a map, got {type(item).__name__}")
            for part in ("label", "kind", "size", "polygon"):
                if part not in item:
                    raise SchemaError(f"{name}.{part}", "missing")
            polygon = item["polygon"]
            if not isinstance(polygon, list) or len(polygon) > MAX_POLYGON:
                raise SchemaError(f"{name}.polygon", f"expected a list of at most {MAX_POLYGON}")
            for j, vertex in enumerate(polygon):
                if not isinstance(vertex, list) or len(vertex) != 2:
                    raise SchemaError(f"{name}.polygon[{j}]", "expected [x, y]")
                for x in vertex:
                    _float(f"{name}.polygon[{j}]", x, finite=False)
            try:
                regions.append(
                    CrowdRegion(
                        label=item["label"],
                        kind=item["kind"],
                        size=item["size"],
                        polygon=np.array(polygon, dtype=F8).reshape(-1, 2),
                    )
                )
            except SchemaError as exc:
                raise SchemaError(name + exc.field[len("CrowdRegion") :], exc.problem) from None
        return cls(
            source=f["source"],
            seq=f["seq"],
            t=f["t"],
            window_start=f["window_start"],
            step=f["step"],
            stamp=f["stamp"],
            n_sets=f["n_sets"],
            **_plain_estimate(f),
            regions=tuple(regions),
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
        raise SchemaError("kind", f"unknown message kind {_short(kind)}; known: {sorted(MESSAGES)}")
    return cls.from_bytes(payload)
