"""The optional confidence of the sets message and the probabilities of the query reply:
round trips with and without them, what old producers and old clients see, and refusals."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from support.wire_examples import sets_example

from swarm.wire import schemas as S
from swarm.wire.schemas import CoherentSets, SchemaError, SetsQuery, SetsReply

CONFIDENCE = np.array([0.9, 0.0, 1.0, 0.25], dtype=np.float32)


def test_sets_round_trip_with_and_without_confidence():
    with_it = sets_example(confidence=CONFIDENCE)
    back = CoherentSets.from_bytes(with_it.to_bytes())
    np.testing.assert_array_equal(back.confidence, CONFIDENCE)
    assert back.confidence.dtype == np.float32 and back == with_it
    without = sets_example()
    assert "confidence" not in msgpack.unpackb(without.to_bytes())  # no key, not nil
    assert CoherentSets.from_bytes(without.to_bytes()).confidence is None


def test_an_old_producers_map_decodes_and_an_old_client_reads_the_rest():
    raw = msgpack.unpackb(sets_example(confidence=CONFIDENCE).to_bytes())
    assert raw["labels"] == [0, 0, 1, 1]  # what a plain msgpack client reads is unchanged
    del raw["confidence"]
    old = CoherentSets.from_bytes(msgpack.packb(raw, use_bin_type=True))
    assert old.confidence is None and old == sets_example()


@pytest.mark.parametrize(
    ("confidence", "problem"),
    [
        ([0.5, 0.5, 1.5, 0.0], "must be in [0, 1]"),
        ([0.5, np.nan, 1.0, 0.0], "must be in [0, 1]"),
        ([-0.1, 0.5, 1.0, 0.0], "must be in [0, 1]"),
        ([0.5, 0.5, 1.0], "has 3 rows but ids has 4"),
    ],
)
def test_a_bad_confidence_is_refused_when_built_and_when_decoded(confidence, problem):
    with pytest.raises(SchemaError, match=problem.replace("[", r"\[")) as built:
        sets_example(confidence=confidence)
    assert built.value.field == "CoherentSets.confidence"
    raw = msgpack.unpackb(sets_example().to_bytes())
    arr = np.asarray(confidence, dtype="<f4")
    raw["confidence"] = {"dtype": "<f4", "shape": [arr.size], "data": arr.tobytes()}
    with pytest.raises(SchemaError, match=problem.replace("[", r"\[")):
        CoherentSets.from_bytes(msgpack.packb(raw, use_bin_type=True))


def test_a_confidence_of_another_dtype_is_refused_on_the_wire():
    raw = msgpack.unpackb(sets_example().to_bytes())
    arr = np.full(4, 0.5, dtype="<f8")
    raw["confidence"] = {"dtype": "<f8", "shape": [4], "data": arr.tobytes()}
    with pytest.raises(SchemaError, match="must be '<f4'"):
        CoherentSets.from_bytes(msgpack.packb(raw, use_bin_type=True))


def test_a_query_asks_for_probabilities_and_an_old_query_does_not():
    assert SetsQuery.from_bytes(SetsQuery(points=[[0.5, 0.5]]).to_bytes()).probabilities is False
    assert "probabilities" not in msgpack.unpackb(SetsQuery().to_bytes())
    asked = SetsQuery(points=[[0.5, 0.5]], probabilities=True)
    assert SetsQuery.from_bytes(asked.to_bytes()).probabilities is True
    with pytest.raises(SchemaError, match="expected true or false"):
        SetsQuery(probabilities=1)
    raw = msgpack.unpackb(asked.to_bytes())
    raw["probabilities"] = "yes"
    with pytest.raises(SchemaError, match=r"SetsQuery\.probabilities: expected true or false"):
        SetsQuery.from_bytes(msgpack.packb(raw, use_bin_type=True))


PROBA = np.array([[0.8, 0.2], [0.3, 0.7]], dtype=np.float32)


def test_a_reply_round_trips_its_probabilities():
    reply = SetsReply(sets=sets_example(), labels=[0, 1], probabilities=PROBA)
    back = SetsReply.from_bytes(reply.to_bytes())
    np.testing.assert_array_equal(back.probabilities, PROBA)
    plain = SetsReply(sets=sets_example(), labels=[0, 1])
    assert "probabilities" not in msgpack.unpackb(plain.to_bytes())
    assert SetsReply.from_bytes(plain.to_bytes()).probabilities is None


@pytest.mark.parametrize(
    ("fields", "problem"),
    [
        (dict(labels=None), "probabilities need labels"),
        (dict(labels=[0]), r"has shape \(2, 2\), expected \(1, 2\)"),
        (dict(probabilities=np.array([[0.8, 0.3], [0.3, 0.7]])), "rows must sum to 1"),
        (dict(probabilities=np.array([[1.2, -0.2], [0.3, 0.7]])), r"must be in \[0, 1\]"),
        (dict(probabilities=np.ones((2, 2, 1))), r"expected shape \(n, m\)"),
    ],
)
def test_bad_probabilities_are_refused(fields, problem):
    values = dict(sets=sets_example(), labels=[0, 1], probabilities=PROBA, **{})
    values.update(fields)
    with pytest.raises(SchemaError, match=problem):
        SetsReply(**values)


def test_probabilities_are_capped(monkeypatch):
    monkeypatch.setattr(S, "MAX_PROBABILITIES", 3)
    with pytest.raises(SchemaError, match=r"4 values \(points x sets\), at most 3"):
        SetsReply(sets=sets_example(), labels=[0, 1], probabilities=PROBA)
