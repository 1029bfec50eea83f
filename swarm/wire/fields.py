"""Field kinds of the wire messages: each field of a message is declared once, with its kind.

A record (a message of swarm.wire.schemas, or a map nested in one) is a frozen dataclass
whose fields are declared ``name: type = wire(Kind(...))``. A field's kind knows how to
``check(name, value)`` a value when a record is built (and normalise it: a read-only copy
of an array, a tuple of floats), how to ``encode(value)`` it as msgpack (OMIT: no key),
and how to ``decode(name, raw)`` the raw value of a received map, checked as strictly
(``absent(name)`` when the map has no such key). ``Record`` runs the table, then the
record's ``RULES`` (checks across fields); a decoded record is made without its
constructor, so nothing is checked twice. A refusal is a SchemaError that names the field
in full ("SetsReply.sets.labels"). Size caps are callables, read when checked.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any, ClassVar, Self

import numpy as np

from swarm.wire import keys

INT64_MAX = 2**63 - 1
F8 = np.dtype("<f8")
F4 = np.dtype("<f4")
I8 = np.dtype("<i8")
I2 = np.dtype("<i2")

Cap = Callable[[], int]
"""A size cap, read when it is checked."""
ArrayCheck = Callable[[str, np.ndarray], None]
"""A check of an array's values (finite, unique ids, ...): (field name, array) -> None."""
Rule = Callable[[Any, str], None]
"""A check across a record's fields: (record, its name in errors) -> None."""

OMIT = object()
"""What ``Kind.encode`` returns for a value that is written as no key at all."""


class SchemaError(ValueError):
    """A message that does not fit its schema; ``field`` says where, ``problem`` what."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


def short(value: object, limit: int = 60) -> str:
    """repr for an error message, cut short: a hostile value must not make a huge one."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------------------
# Scalars. A msgpack scalar decodes to the Python value a record is built with, so their
# ``decode`` is their ``check``.


class Kind:
    """How one field is checked when built, encoded, and decoded from a received map."""

    def check(self, name: str, value: Any) -> Any:
        raise NotImplementedError

    def encode(self, value: Any) -> Any:
        return value

    def decode(self, name: str, raw: Any) -> Any:
        return self.check(name, raw)

    def absent(self, name: str) -> Any:
        raise SchemaError(name, "missing")


def int_within(name: str, value: int, minimum: int, maximum: int) -> int:
    if not minimum <= value <= maximum:
        raise SchemaError(name, f"must be in [{minimum}, {maximum}], got {value}")
    return value


_BOOLS = (bool, np.bool_)
_INTEGERS = (int, np.integer)
_NUMBERS = (int, float, np.integer, np.floating)


def as_float(name: str, value: object, finite: bool = True) -> float:
    """A number as a float: ints too (an outside producer may write 3 for 3.0), not bools."""
    if type(value) is not float:  # what msgpack gives needs no conversion
        if isinstance(value, _BOOLS) or not isinstance(value, _NUMBERS):
            raise SchemaError(name, f"expected a number, got {type(value).__name__}")
        try:
            value = float(value)
        except OverflowError:
            raise SchemaError(name, "integer too large for a float") from None
    if finite and not math.isfinite(value):
        raise SchemaError(name, f"must be finite, got {value}")
    return value


class Integer(Kind):
    """An int (a numpy integer becomes one; a bool is none). Bounded by a rule, if at all."""

    def check(self, name: str, value: Any) -> int:
        if type(value) is int:
            return value
        if isinstance(value, _BOOLS) or not isinstance(value, _INTEGERS):
            raise SchemaError(name, f"expected an integer, got {type(value).__name__}")
        return int(value)


class Int(Integer):
    """An int in [minimum, maximum]."""

    def __init__(self, minimum: int = 0, maximum: int = INT64_MAX):
        self.minimum, self.maximum = minimum, maximum

    def check(self, name: str, value: Any) -> int:
        return int_within(name, super().check(name, value), self.minimum, self.maximum)


class Float(Kind):
    """A finite number, held as a float."""

    def check(self, name: str, value: Any) -> float:
        return as_float(name, value)


class Time(Kind):
    """A time (s): finite and within +-limit, so that every consumer can key, subtract and
    integrate times without overflow or runaway loops."""

    def __init__(self, limit: float):
        self.limit = limit

    def check(self, name: str, value: Any) -> float:
        t = as_float(name, value)
        if not abs(t) <= self.limit:
            raise SchemaError(name, f"must be within +-{self.limit:g} s, got {t:g}")
        return t


class Vector(Kind):
    """A fixed number of floats (a position, a field of view), held as a tuple and sent as
    a plain list: all finite, or with ``nan_ok`` all NaN for "missing"."""

    def __init__(self, size: int, *, nan_ok: bool = False):
        self.size, self.nan_ok = size, nan_ok

    def check(self, name: str, value: Any) -> tuple[float, ...]:
        size = self.size
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list | tuple):
            raise SchemaError(name, f"expected {size} numbers, got {type(value).__name__}")
        if len(value) != size:
            raise SchemaError(name, f"expected {size} numbers, got {len(value)}")
        if not all(type(x) is float for x in value):  # name the first that is no number
            for i, x in enumerate(value):
                as_float(f"{name}[{i}]", x, finite=False)
        out = tuple(map(float, value))
        nans = sum(map(math.isnan, out))
        if self.nan_ok and nans == size:
            return out
        if nans or any(map(math.isinf, out)):
            missing = " (all NaN means missing)" if self.nan_ok else ""
            raise SchemaError(name, f"must be finite{missing}, got {list(out)}")
        return out

    def encode(self, value: tuple[float, ...]) -> list[float]:
        return list(value)


class Id(Kind):
    """The id of a process or vehicle: a chunk of a zenoh key (swarm.wire.keys)."""

    def check(self, name: str, value: Any) -> str:
        try:
            return keys.validate_id(value, "id")
        except keys.KeyExprError as exc:
            raise SchemaError(name, str(exc)) from None


class OneOf(Kind):
    """One of a few names."""

    def __init__(self, choices: tuple[str, ...]):
        self.choices = choices

    def check(self, name: str, value: Any) -> str:
        if value not in self.choices:
            raise SchemaError(name, f"must be one of {self.choices}, got {short(value)}")
        return value


class Text(Kind):
    """Free text of at most ``max_len`` characters; a map that has none (nil, or no key)
    holds the empty text."""

    def __init__(self, max_len: int):
        self.max_len = max_len

    def check(self, name: str, value: Any) -> str:
        if not isinstance(value, str) or len(value) > self.max_len:
            raise SchemaError(name, f"expected a string of at most {self.max_len} chars")
        return value

    def decode(self, name: str, raw: Any) -> str:
        return self.check(name, raw or "")

    def absent(self, name: str) -> str:
        return ""


class SourceStamps(Kind):
    """{source name: finite stamp} of at most ``cap`` sources, held read-only."""

    def __init__(self, *, cap: Cap, name_max: int):
        self.cap, self.name_max = cap, name_max

    def check(self, name: str, value: Any) -> Mapping[str, float]:
        if not isinstance(value, Mapping):
            raise SchemaError(
                name, f"expected a map of source -> stamp, got {type(value).__name__}"
            )
        cap = self.cap()
        if len(value) > cap:
            raise SchemaError(name, f"holds {len(value)} sources, at most {cap}")
        out: dict[str, float] = {}
        for source, stamp in value.items():
            if not isinstance(source, str) or not 0 < len(source) <= self.name_max:
                raise SchemaError(
                    name, f"source names must be strings of 1 to {self.name_max} characters"
                )
            out[source] = as_float(f"{name}[{source!r}]", stamp)
        return MappingProxyType(out)

    def encode(self, value: Mapping[str, float]) -> dict[str, float]:
        return dict(value)


class Flag(Kind):
    """A bool; written as no key when False, so a map without it (an older producer's)
    reads as False."""

    def check(self, name: str, value: Any) -> bool:
        if not isinstance(value, _BOOLS):
            raise SchemaError(name, f"expected true or false, got {type(value).__name__}")
        return bool(value)

    def encode(self, value: bool) -> Any:
        return True if value else OMIT

    def absent(self, name: str) -> bool:
        return False


class OrNone(Kind):
    """``kind``, or None: nil on the wire, or no key (a producer that never sets it). With
    ``omit``, None is written as no key instead of nil."""

    def __init__(self, kind: Kind, *, omit: bool = False):
        self.kind, self.omit = kind, omit

    def check(self, name: str, value: Any) -> Any:
        return None if value is None else self.kind.check(name, value)

    def encode(self, value: Any) -> Any:
        if value is None:
            return OMIT if self.omit else None
        return self.kind.encode(value)

    def decode(self, name: str, raw: Any) -> Any:
        return None if raw is None else self.kind.decode(name, raw)

    def absent(self, name: str) -> None:
        return None


# --------------------------------------------------------------------------------------
# Arrays: (n, *tail) of one dtype, at most ``cap`` rows, held read-only.


def _shape_text(shape: tuple[object, ...]) -> str:
    return "(" + ", ".join(map(str, shape)) + (",)" if len(shape) == 1 else ")")


def _check_tail(name: str, arr: np.ndarray, tail: tuple[int, ...]) -> None:
    if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail:
        raise SchemaError(name, f"expected shape {_shape_text(('n', *tail))}, got {arr.shape}")


def as_array(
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
    _check_tail(name, arr, tail)
    if arr.shape[0] > cap:
        raise SchemaError(name, f"holds {arr.shape[0]} rows, at most {cap}")
    if dtype.kind == "i" and arr.size:
        if arr.dtype.kind == "u" and arr.max() > INT64_MAX:
            raise SchemaError(name, "values do not fit in int64")
    out = np.array(arr, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


def pack_array(arr: np.ndarray) -> dict[str, Any]:
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def unpack_array(name: str, obj: object, dtype: np.dtype, ndim: int, cap: int) -> np.ndarray:
    """A packed array map as a read-only view of its bytes; dtype, shape and byte count are
    checked first, so a declared size allocates nothing."""
    if not isinstance(obj, dict):
        raise SchemaError(
            name, f"expected a packed array {{dtype, shape, data}}, got {type(obj).__name__}"
        )
    for part in ("dtype", "shape", "data"):
        if part not in obj:
            raise SchemaError(f"{name}.{part}", "missing")
    if obj["dtype"] != dtype.str:
        raise SchemaError(f"{name}.dtype", f"must be {dtype.str!r}, got {short(obj['dtype'])}")
    shape = obj["shape"]
    if not isinstance(shape, list) or len(shape) != ndim:
        raise SchemaError(f"{name}.shape", f"expected a list of {ndim} sizes, got {short(shape)}")
    for i, size in enumerate(shape):
        if type(size) is not int or size < 0:
            raise SchemaError(
                f"{name}.shape", f"sizes must be non-negative ints, got {short(shape)}"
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
    return np.frombuffer(data, dtype=dtype).reshape(shape)  # bytes are immutable: read-only


def plain_list(name: str, obj: object, dtype: np.dtype, cap: int) -> np.ndarray:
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
        arr = np.fromiter(obj, dtype=dtype, count=len(obj))
    except OverflowError:
        raise SchemaError(name, f"values do not fit in {dtype}") from None
    arr.flags.writeable = False
    return arr


class Array(Kind):
    """An (n, *tail) array of ``dtype``, n <= cap, held read-only; ``checks`` then look at
    its values. How it is written is the subclass's."""

    def __init__(
        self,
        dtype: np.dtype,
        tail: tuple[int, ...] = (),
        *,
        cap: Cap,
        checks: Sequence[ArrayCheck] = (),
    ):
        self.dtype, self.tail, self.cap, self.checks = dtype, tail, cap, tuple(checks)

    def check(self, name: str, value: Any) -> np.ndarray:
        return self._checked(name, as_array(name, value, self.dtype, self.tail, self.cap()))

    def _checked(self, name: str, arr: np.ndarray) -> np.ndarray:
        for check in self.checks:
            check(name, arr)
        return arr


class Packed(Array):
    """An internal array, sent as ``{"dtype", "shape", "data": raw little-endian bytes}``:
    16 bytes a point, and one ``frombuffer`` to decode."""

    def encode(self, value: np.ndarray) -> dict[str, Any]:
        return pack_array(value)

    def decode(self, name: str, raw: Any) -> np.ndarray:
        arr = unpack_array(name, raw, self.dtype, 1 + len(self.tail), self.cap())
        _check_tail(name, arr, self.tail)
        return self._checked(name, arr)


class PackedMatrix(Array):
    """An internal (rows, columns) array of any two sizes up to the cap each, packed: the
    m x m partial sums of a sharded fusion, whose sizes the receiver checks against its
    own (swarm/wire/schemas.py)."""

    def __init__(self, dtype: np.dtype, *, cap: Cap, checks: Sequence[ArrayCheck] = ()):
        super().__init__(dtype, (), cap=cap, checks=checks)

    def check(self, name: str, value: Any) -> np.ndarray:
        arr = np.asarray(value)
        if arr.ndim != 2:
            raise SchemaError(name, f"expected a 2-D array, got shape {arr.shape}")
        cap = self.cap()
        if max(arr.shape) > cap:
            raise SchemaError(name, f"shape {arr.shape} exceeds cap {cap}")
        flat = as_array(name, arr.reshape(-1), self.dtype, (), arr.size)
        return self._checked(name, flat.reshape(arr.shape))

    def encode(self, value: np.ndarray) -> dict[str, Any]:
        return pack_array(value)

    def decode(self, name: str, raw: Any) -> np.ndarray:
        return self._checked(name, unpack_array(name, raw, self.dtype, 2, self.cap()))


class PackedRows(Array):
    """A packed (n, m) array whose column count m (at most ``columns``) is the record's to
    check against its other fields (a rule): one row per point, one column per set."""

    def __init__(
        self, dtype: np.dtype, *, cap: Cap, columns: Cap, checks: Sequence[ArrayCheck] = ()
    ):
        super().__init__(dtype, (), cap=cap, checks=checks)
        self.columns = columns

    def check(self, name: str, value: Any) -> np.ndarray:
        shape = np.shape(value)
        if len(shape) != 2:
            raise SchemaError(name, f"expected shape (n, m), got {shape}")
        self._check_columns(name, shape[1])
        return self._checked(name, as_array(name, value, self.dtype, (shape[1],), self.cap()))

    def encode(self, value: np.ndarray) -> dict[str, Any]:
        return pack_array(value)

    def decode(self, name: str, raw: Any) -> np.ndarray:
        arr = unpack_array(name, raw, self.dtype, 2, self.cap())
        self._check_columns(name, arr.shape[1])
        return self._checked(name, arr)

    def _check_columns(self, name: str, columns: int) -> None:
        if columns > self.columns():
            raise SchemaError(name, f"holds {columns} columns, at most {self.columns()}")


class PlainList(Array):
    """A public array of one axis, sent as a plain msgpack list any client reads."""

    def __init__(self, dtype: np.dtype, *, cap: Cap, checks: Sequence[ArrayCheck] = ()):
        super().__init__(dtype, (), cap=cap, checks=checks)

    def encode(self, value: np.ndarray) -> list[Any]:
        return value.tolist()

    def decode(self, name: str, raw: Any) -> np.ndarray:
        return self._checked(name, plain_list(name, raw, self.dtype, self.cap()))


class PlainPoints(Array):
    """Public (n, 2) float64 points, sent as a plain list of ``[x, y]`` lists."""

    def __init__(self, *, cap: Cap, checks: Sequence[ArrayCheck] = ()):
        super().__init__(F8, (2,), cap=cap, checks=checks)

    def encode(self, value: np.ndarray) -> list[list[float]]:
        return value.tolist()

    def decode(self, name: str, raw: Any) -> np.ndarray:
        cap = self.cap()
        if not isinstance(raw, list) or len(raw) > cap:
            raise SchemaError(name, f"expected a list of at most {cap}")
        for j, point in enumerate(raw):
            if not isinstance(point, list) or len(point) != 2:
                raise SchemaError(f"{name}[{j}]", "expected [x, y]")
            for x in point:
                as_float(f"{name}[{j}]", x, finite=False)
        arr = np.array(raw, dtype=F8).reshape(-1, 2)
        arr.flags.writeable = False
        return self._checked(name, arr)


def finite(name: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        raise SchemaError(name, "must be finite (no NaN or inf)")


def unit_interval(name: str, arr: np.ndarray) -> None:
    """Every value in [0, 1] (NaN is not)."""
    if arr.size and not ((arr >= 0.0) & (arr <= 1.0)).all():
        raise SchemaError(name, "must be in [0, 1] (no NaN)")


def finite_or_nan_rows(name: str, arr: np.ndarray) -> None:
    """Each row all finite, or all NaN ("not known"); never inf, never half a row."""
    if np.isinf(arr).any():
        raise SchemaError(name, "holds inf (a NaN row marks a missing value)")
    nan = np.isnan(arr)
    if (nan != nan[:, :1]).any():  # a column unlike the row's first (faster than any/all)
        raise SchemaError(name, "a row is partly NaN: not finite (a missing row is all NaN)")


def particle_ids(name: str, arr: np.ndarray) -> None:
    """Non-negative and unique."""
    if arr.size and arr.min() < 0:
        raise SchemaError(name, f"ids must be non-negative, got {int(arr.min())}")
    # Ids usually arrive sorted (the world numbers its particles): one pass proves them
    # unique. Others are sorted: numpy's hashing np.unique is ~10 times slower.
    if arr.size > 1 and not (arr[1:] > arr[:-1]).all():
        ordered = np.sort(arr)
        if (ordered[1:] == ordered[:-1]).any():
            raise SchemaError(name, "ids must be unique")


def at_least_one_point(name: str, arr: np.ndarray) -> None:
    if arr.shape[0] == 0:
        raise SchemaError(name, "needs at least one vertex")


# --------------------------------------------------------------------------------------
# Records: a map of fields, nested in a message (Nested, Records) or a message itself.


class Nested(Kind):
    """One record inside another, as its own map."""

    def __init__(self, record: type[Record]):
        self.record = record

    def check(self, name: str, value: Any) -> Record:
        if not isinstance(value, self.record):
            raise SchemaError(name, f"expected {self.record.__name__}, got {type(value)}")
        return value

    def encode(self, value: Record) -> dict[str, Any]:
        return value.to_dict()

    def decode(self, name: str, raw: Any) -> Record:
        return self.record._from_dict(raw, name)


class Records(Kind):
    """A list of records, each its own map; held as a tuple."""

    def __init__(self, record: type[Record]):
        self.record = record

    def check(self, name: str, value: Any) -> tuple[Record, ...]:
        if not isinstance(value, list | tuple):
            raise SchemaError(name, f"expected a list, got {type(value).__name__}")
        for i, item in enumerate(value):
            if not isinstance(item, self.record):
                raise SchemaError(
                    f"{name}[{i}]", f"expected a {self.record.__name__}, got {type(item).__name__}"
                )
        return tuple(value)

    def encode(self, value: tuple[Record, ...]) -> list[dict[str, Any]]:
        return [item.to_dict() for item in value]

    def decode(self, name: str, raw: Any) -> tuple[Record, ...]:
        if not isinstance(raw, list):
            raise SchemaError(name, f"expected a list, got {type(raw).__name__}")
        return tuple(self.record._from_dict(item, f"{name}[{i}]") for i, item in enumerate(raw))


_KIND = "swarm.wire.kind"  # the key of a field's kind in its dataclass metadata


def wire(kind: Kind, **options: Any) -> Any:
    """Declare a record's field of ``kind``; ``options`` are dataclasses.field's
    (``default``, ``default_factory``)."""
    return dataclasses.field(metadata={_KIND: kind}, **options)


# Per record class, computed once (the dataclass's fields exist only after its decorator).
_KINDS: dict[type, tuple[tuple[str, Kind], ...]] = {}
_ENCODERS: dict[type, tuple[tuple[str, Callable[[Any], Any] | None], ...]] = {}


def kinds_of(cls: type) -> tuple[tuple[str, Kind], ...]:
    """(field name, kind) of every field of the record class ``cls``, in declaration order."""
    kinds = _KINDS.get(cls)
    if kinds is None:
        out = []
        for f in dataclasses.fields(cls):
            if _KIND not in f.metadata:
                raise TypeError(f"{cls.__name__}.{f.name} is not declared with wire(kind)")
            out.append((f.name, f.metadata[_KIND]))
        kinds = _KINDS[cls] = tuple(out)
    return kinds


def _encoders(cls: type) -> tuple[tuple[str, Callable[[Any], Any] | None], ...]:
    """(field name, its kind's encode) of ``cls``; None where a value is written as it is
    (the scalars): skipping that call halves the encoding time of a small message."""
    encoders = _ENCODERS.get(cls)
    if encoders is None:
        encoders = _ENCODERS[cls] = tuple(
            (key, None if type(kind).encode is Kind.encode else kind.encode)
            for key, kind in kinds_of(cls)
        )
    return encoders


class Record:
    """Base of a frozen dataclass whose fields are all declared with ``wire(kind)``."""

    RULES: ClassVar[tuple[Rule, ...]] = ()
    """Checks across fields, run in order once every field is checked."""

    def __post_init__(self) -> None:
        where = type(self).__name__
        for key, kind in kinds_of(type(self)):
            object.__setattr__(self, key, kind.check(f"{where}.{key}", getattr(self, key)))
        self._check_rules(where)

    def _check_rules(self, where: str) -> None:
        for rule in self.RULES:
            rule(self, where)

    def to_dict(self) -> dict[str, Any]:
        """The msgpack map of the fields, in declaration order."""
        return self._write_fields({})

    def _write_fields(self, out: dict[str, Any]) -> dict[str, Any]:
        for key, encode in _encoders(type(self)):
            value = getattr(self, key)
            if encode is not None:
                value = encode(value)
                if value is OMIT:
                    continue
            out[key] = value
        return out

    @classmethod
    def _from_dict(cls, obj: object, where: str) -> Self:
        """Decode one map; errors name ``where`` ("CrowdRegions.regions[2]")."""
        if not isinstance(obj, dict):
            raise SchemaError(where, f"expected a map, got {type(obj).__name__}")
        return cls._from_fields(obj, where)

    @classmethod
    def _from_fields(cls, obj: dict[str, Any], where: str) -> Self:
        """The record of a map whose header (if any) is checked; keys it does not know are
        ignored, so that a field can be added without a new schema version."""
        record = object.__new__(cls)  # every field is checked here, by its kind's decode
        for key, kind in kinds_of(cls):
            name = f"{where}.{key}"
            value = kind.decode(name, obj[key]) if key in obj else kind.absent(name)
            object.__setattr__(record, key, value)
        record._check_rules(where)
        return record
