"""What a recording (and ``swarm echo``) knows of a key, from the channel table alone.

``key_info(key)`` finds the key's channel (swarm.wire.roles.channels()) and its message
class; ``mcap_channel`` turns that into an MCAP channel: the project's own msgpack bytes
(the MCAP registry's ``msgpack`` message encoding) with a ``jsonschema`` schema derived
from the message's field table, so a viewer can show field names. Presence tokens have no
payload on the wire; a recording stores each join or leave as a msgpack ``{"alive": bool}``
(PRESENCE_SCHEMA). ``to_json`` is a decoded message as plain JSON values. No zenoh here.
docs/recording.md says why.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from swarm.wire import fields, keys, roles, schemas

MESSAGE_ENCODING = "msgpack"  # the MCAP registry's name for msgpack payloads
SCHEMA_ENCODING = "jsonschema"
SCHEMA_PREFIX = "flowswarm."
PRESENCE_SCHEMA = f"{SCHEMA_PREFIX}Presence"
LIVELINESS = "liveliness"  # channel metadata "zenoh": a presence token, not a sample


@dataclass(frozen=True)
class KeyInfo:
    """A concrete key as the channel table describes it. ``message`` is None for raw
    bytes (MAVLink), a presence token, or a key the table does not know."""

    key: str
    channel: keys.Channel | None
    message: type[schemas.Message] | None
    presence: bool

    @property
    def schema_name(self) -> str:
        if self.presence:
            return PRESENCE_SCHEMA
        return "" if self.message is None else SCHEMA_PREFIX + self.message.__name__


def _classes() -> dict[str, type[schemas.Message]]:
    return {cls.__name__: cls for cls in schemas.MESSAGES.values()}


def message_of(channel: keys.Channel, reply: bool = False) -> type[schemas.Message] | None:
    """The message published on ``channel`` (``reply``: the reply of its queryable), or
    None (raw bytes, a token). Sensor roles carry their message; the other channels name it
    in their schema column ("`CoherentSets`", "`SetsQuery` -> `SetsReply`")."""
    for role in roles.sources():
        assert role.source is not None
        if role.source.channel.pattern == channel.pattern and not reply:
            return role.source.message
    published, arrow, answered = channel.schema.partition("->")
    if bool(arrow) != reply:
        return None
    names = re.findall(r"`(\w+)`", answered if reply else published)
    return _classes().get(names[0]) if len(names) == 1 else None


def channel_of(key: str) -> keys.Channel | None:
    """The channel of a concrete key, or None if the table has none."""
    return next((c for c in roles.channels() if c.matches(key)), None)


def key_info(key: str, *, presence: bool = False) -> KeyInfo:
    """``key`` (a sample's, or with ``presence`` a liveliness token's) as the table says."""
    channel = channel_of(key)
    is_token = presence or channel is keys.PRESENCE
    message = None if is_token or channel is None else message_of(channel)
    return KeyInfo(key, channel, message, is_token)


def mcap_channel(info: KeyInfo, zenoh_encoding: str = "") -> tuple[str, dict[str, str]]:
    """(message encoding, channel metadata) of ``info``'s MCAP channel. Payloads without a
    message of ours keep the encoding zenoh gave them (e.g. ``zenoh/bytes``)."""
    metadata = {"zenoh": LIVELINESS if info.presence else "sample"}
    if info.channel is not None:
        metadata["channel"] = info.channel.name
        metadata["pattern"] = info.channel.pattern
    if zenoh_encoding:
        metadata["zenoh_encoding"] = zenoh_encoding
    if info.presence or info.message is not None:
        return MESSAGE_ENCODING, metadata
    return zenoh_encoding or "application/octet-stream", metadata


def schema_data(info: KeyInfo) -> bytes:
    """The JSON Schema (UTF-8) of ``info``'s payloads; b"" when it has none."""
    if info.presence:
        document = _object({"alive": {"type": "boolean"}}, ["alive"], PRESENCE_SCHEMA)
        document["description"] = "a presence token declared (true) or undeclared (false)"
    elif info.message is not None:
        document = json_schema(info.message)
    else:
        return b""
    return json.dumps(document, sort_keys=True).encode()


# --------------------------------------------------------------------------------------
# JSON Schema of a record's msgpack map, from its field table.


def json_schema(cls: type[fields.Record]) -> dict[str, Any]:
    """The JSON Schema of the msgpack map ``cls`` is encoded as (header included for a
    message). TypeError for a field kind it does not know: a new kind needs a line here."""
    properties: dict[str, Any] = {}
    required: list[str] = []
    if issubclass(cls, schemas.Message):
        properties["v"] = {"const": schemas.SCHEMA_VERSION}
        properties["kind"] = {"const": cls.KIND}
        required += ["v", "kind"]
    for name, kind in fields.kinds_of(cls):
        properties[name] = _kind_schema(kind)
        if not isinstance(kind, fields.OrNone | fields.Text | fields.Flag):
            required.append(name)
    document = _object(properties, required, SCHEMA_PREFIX + cls.__name__)
    if cls.__doc__:
        document["description"] = " ".join(cls.__doc__.split())
    return document


def _object(properties: dict[str, Any], required: list[str], title: str) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties, "required": required}


def _array(items: dict[str, Any], size: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": items}
    if size is not None:
        out["minItems"] = out["maxItems"] = size
    return out


def _number(dtype: np.dtype) -> dict[str, Any]:
    return {"type": "integer" if dtype.kind == "i" else "number"}


def _kind_schema(kind: fields.Kind) -> dict[str, Any]:
    if isinstance(kind, fields.Int):
        return {"type": "integer", "minimum": kind.minimum, "maximum": kind.maximum}
    if isinstance(kind, fields.Integer):
        return {"type": "integer"}
    if isinstance(kind, fields.Time):
        return {"type": "number", "minimum": -kind.limit, "maximum": kind.limit}
    if isinstance(kind, fields.Float):
        return {"type": "number"}
    if isinstance(kind, fields.Vector):
        return _array({"type": "number"}, kind.size)
    if isinstance(kind, fields.Id):
        return {"type": "string", "maxLength": keys.MAX_ID_LENGTH}
    if isinstance(kind, fields.OneOf):
        return {"type": "string", "enum": list(kind.choices)}
    if isinstance(kind, fields.Text):
        return {"type": "string", "maxLength": kind.max_len}
    if isinstance(kind, fields.SourceStamps):
        return {"type": "object", "additionalProperties": {"type": "number"}}
    if isinstance(kind, fields.OrNone):
        return {"anyOf": [_kind_schema(kind.kind), {"type": "null"}]}
    if isinstance(kind, fields.Flag):
        return {"type": "boolean"}
    if isinstance(kind, fields.Packed | fields.PackedRows):
        axes = 2 if isinstance(kind, fields.PackedRows) else 1 + len(kind.tail)
        shape = _array({"type": "integer", "minimum": 0}, axes)
        data = {"description": f"raw bytes (msgpack bin): the {kind.dtype.str} values, row-major"}
        packed = _object(
            {"dtype": {"const": kind.dtype.str}, "shape": shape, "data": data},
            ["dtype", "shape", "data"],
            f"packed {kind.dtype.str} array",
        )
        return packed
    if isinstance(kind, fields.PlainList):
        return _array(_number(kind.dtype))
    if isinstance(kind, fields.PlainPoints):
        return _array(_array({"type": "number"}, 2))
    if isinstance(kind, fields.Nested):
        return json_schema(kind.record)
    if isinstance(kind, fields.Records):
        return _array(json_schema(kind.record))
    raise TypeError(f"no JSON Schema for field kind {type(kind).__name__}")


# --------------------------------------------------------------------------------------
# Presence events and the JSON form of a message.


def presence_payload(alive: bool) -> bytes:
    return msgpack.packb({"alive": bool(alive)})


def presence_alive(payload: bytes) -> bool:
    """Whether a recorded presence event is a join; SchemaError if it is not one."""
    try:
        obj = msgpack.unpackb(payload)
    except Exception as exc:  # msgpack raises many types
        raise schemas.SchemaError("presence", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("alive"), bool):
        raise schemas.SchemaError("presence", 'expected {"alive": true|false}')
    return obj["alive"]


def to_json(value: Any) -> Any:
    """A decoded message (or any field value) as JSON values: arrays as lists, NaN and inf
    as null (JSON has neither), nested records as maps."""
    if isinstance(value, fields.Record):
        out = {"kind": value.KIND} if isinstance(value, schemas.Message) else {}
        for name, _ in fields.kinds_of(type(value)):
            out[name] = to_json(getattr(value, name))
        return out
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, bytes):
        return value.hex()
    return value


# --------------------------------------------------------------------------------------
# Key expressions (as this project writes them: ``*`` one whole chunk, ``**`` any number).


def key_intersects(a: str, b: str) -> bool:
    """Whether some concrete key matches both key expressions ``a`` and ``b``."""
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return _intersects(a[1:], b) or _intersects(a, b[1:])
    if b[0] == "**":
        return _intersects(a, b[1:]) or _intersects(a[1:], b)
    if a[0] == b[0] or "*" in (a[0], b[0]):
        return _intersects(a[1:], b[1:])
    return False


def owner_prefix(presence_key: str) -> str:
    """``fleet/<role>/<id>/**``: the keys of the process whose token is ``presence_key``."""
    role, process_id = keys.presence_from_key(presence_key)
    return f"{keys.ROOT}/{role}/{process_id}/**"


def known_patterns() -> list[str]:
    """Every channel of the table as a key expression (ids as ``*``)."""
    return [c.wildcard() for c in roles.channels()]
