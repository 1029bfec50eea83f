"""The channel table as a recording sees it: every key's message, its JSON Schema (every
example message fits its schema), presence events, key expressions and the JSON form."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
from support.wire_examples import message_examples, sets_example

from swarm.wire import keys, recording, roles, schemas
from swarm.wire.fields import SchemaError


def test_every_channel_has_a_message_a_reply_or_is_raw():
    for channel in roles.channels():
        published = recording.message_of(channel)
        reply = recording.message_of(channel, reply=True)
        if "->" in channel.schema:
            assert reply is not None and published is None, channel.name
        elif channel in (keys.PRESENCE, keys.BOAT_MAVLINK_IN, keys.BOAT_MAVLINK_OUT):
            assert published is None, channel.name
        else:
            assert published is not None, channel.name
    assert recording.message_of(keys.FUSION_QUERY, reply=True) is schemas.SetsReply
    assert recording.message_of(keys.OBSERVER_HISTORY, reply=True) is schemas.ObservationBatch


def test_key_info_of_concrete_keys():
    assert recording.key_info("fleet/fusion/sets").message is schemas.CoherentSets
    assert recording.key_info("fleet/drifter/d1/fix").message is schemas.GliderFix
    info = recording.key_info("fleet/presence/observer/o1")
    assert info.presence and info.schema_name == recording.PRESENCE_SCHEMA
    raw = recording.key_info("fleet/boat/1/mavlink/out")
    assert raw.message is None and raw.schema_name == ""
    assert recording.mcap_channel(raw, "zenoh/bytes")[0] == "zenoh/bytes"
    assert recording.key_info("elsewhere/x").channel is None
    encoding, metadata = recording.mcap_channel(recording.key_info("fleet/fusion/sets"))
    assert encoding == "msgpack" and metadata["channel"] == keys.FUSION_SETS.name


def _fits(value, schema, where="$"):
    """A small JSON Schema check (the keywords json_schema writes), for the test only."""
    if "anyOf" in schema:
        errors = [e for s in schema["anyOf"] if (e := _errors(value, s, where))]
        assert len(errors) < len(schema["anyOf"]), errors
        return
    if "const" in schema:
        assert value == schema["const"], where
    if "enum" in schema:
        assert value in schema["enum"], where
    kind = schema.get("type")
    types = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    if kind in types:
        assert isinstance(value, types[kind]), (where, value)
    if kind == "integer":
        assert type(value) is int, where
        assert schema.get("minimum", -math.inf) <= value <= schema.get("maximum", math.inf)
    if kind == "number":
        assert type(value) in (int, float), where
    if kind == "object":
        for name in schema.get("required", []):
            assert name in value, f"{where}.{name} missing"
        for name, item in value.items():
            sub = schema.get("properties", {}).get(name, schema.get("additionalProperties"))
            assert sub is not None, f"{where}.{name} is in no schema"
            _fits(item, sub, f"{where}.{name}")
    if kind == "array":
        assert schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf)
        for i, item in enumerate(value):
            _fits(item, schema["items"], f"{where}[{i}]")


def _errors(value, schema, where):
    try:
        _fits(value, schema, where)
    except AssertionError as exc:
        return str(exc) or where
    return None


@pytest.mark.parametrize("name", sorted(message_examples()))
def test_every_example_message_fits_its_json_schema(name):
    payload = message_examples()[name]
    raw = msgpack.unpackb(payload)
    cls = schemas.MESSAGES[raw["kind"]]
    document = json.loads(json.dumps(recording.json_schema(cls)))  # plain JSON
    assert document["title"] == f"flowswarm.{cls.__name__}"
    _fits(raw, document)


def test_a_map_that_breaks_the_schema_is_caught_by_the_check():
    document = recording.json_schema(schemas.CoherentSets)
    raw = msgpack.unpackb(sets_example().to_bytes())
    del raw["labels"]
    with pytest.raises(AssertionError):
        _fits(raw, document)


def test_presence_events_round_trip_and_refuse_other_bytes():
    assert recording.presence_alive(recording.presence_payload(True)) is True
    assert recording.presence_alive(recording.presence_payload(False)) is False
    for bad in (b"", b"\xc1", msgpack.packb({"alive": 1}), msgpack.packb([True])):
        with pytest.raises(SchemaError):
            recording.presence_alive(bad)


@pytest.mark.parametrize(
    ("a", "b", "meet"),
    [
        ("fleet/**", "fleet/fusion/sets", True),
        ("**", "fleet/presence/observer/o1", True),
        ("fleet/observer/*/observations", "fleet/observer/o1/observations", True),
        ("fleet/observer/**", "fleet/observer/o1/**", True),
        ("fleet/observer/**", "fleet/glider/g1/**", False),
        ("fleet/*/sets", "fleet/fusion/query", False),
        ("fleet/fusion", "fleet/fusion/sets", False),
        ("fleet/fusion/**", "fleet/fusion", True),
    ],
)
def test_key_intersects(a, b, meet):
    assert recording.key_intersects(a, b) is meet
    assert recording.key_intersects(b, a) is meet


def test_to_json_gives_plain_values_with_null_for_nan():
    out = recording.to_json(sets_example())
    assert out["kind"] == "coherent_sets" and out["labels"] == [0, 0, 1, 1]
    assert out["positions"][1] == [None, None]
    json.dumps(out, allow_nan=False)  # no NaN left
    assert recording.to_json(np.array([1.5, np.inf])) == [1.5, None]
