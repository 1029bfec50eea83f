"""The CrowdRegions message (swarm.wire.schemas) and the replay's pure part (robots.replay)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from robots.replay import Replay, ReplaySettings, scene_fov
from swarm.wire import keys, schemas
from swarm.wire.schemas import CrowdRegion, CrowdRegions, SchemaError

TRIANGLE = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


def regions_message(**changes) -> CrowdRegions:
    fields = dict(
        source="hotel",
        seq=4,
        t=244.8,
        window_start=0.0,
        step=50,
        stamp=1_700_000_000.0,
        n_sets=3,
        ids=np.array([3, 1, 7]),
        labels=np.array([0, 2, 1]),
        eigenvalues=np.array([0.9, 0.6, 0.3]),
        regions=(CrowdRegion(0, "entry", 1, TRIANGLE), CrowdRegion(2, "waiting", 1, [[1, 2]])),
    )
    fields.update(changes)
    return CrowdRegions(**fields)


def test_crowd_regions_round_trip_as_plain_msgpack():
    message = regions_message()
    data = message.to_bytes()
    assert CrowdRegions.from_bytes(data) == message
    assert schemas.decode("crowd_regions", data) == message
    plain = msgpack.unpackb(data)  # any msgpack client reads it
    assert plain["ids"] == [3, 1, 7] and plain["labels"] == [0, 2, 1]
    assert plain["regions"][0] == {
        "label": 0,
        "kind": "entry",
        "size": 1,
        "polygon": [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
    }
    assert keys.crowd_regions_key("hotel") == "fleet/crowd/hotel/regions"
    assert keys.CROWD_REGIONS.matches("fleet/crowd/hotel/regions")


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        (dict(labels=np.array([0, 3, 1])), "CrowdRegions.labels"),
        (dict(ids=np.array([1, 1, 2])), "CrowdRegions.ids"),
        (dict(window_start=300.0), "CrowdRegions.window_start"),
        (dict(source="a/b"), "CrowdRegions.source"),
        (dict(regions=(CrowdRegion(1, "exit", 2, TRIANGLE),) * 2), "CrowdRegions.regions"),
        (dict(regions=(CrowdRegion(5, "exit", 2, TRIANGLE),)), "CrowdRegions.regions[0].label"),
    ],
    ids=["label-range", "dup-ids", "start-after-t", "bad-source", "dup-regions", "region-label"],
)
def test_crowd_regions_refuse_what_does_not_fit(changes, field):
    with pytest.raises(SchemaError) as info:
        regions_message(**changes)
    assert info.value.field == field


@pytest.mark.parametrize(
    ("kind", "polygon", "words"),
    [("queue", TRIANGLE, "must be one of"), ("exit", [[0, np.nan]], "finite"),
     ("exit", np.empty((0, 2)), "at least one vertex")],
    ids=["kind", "nan", "empty"],
)  # fmt: skip
def test_a_region_checks_its_fields(kind, polygon, words):
    with pytest.raises(SchemaError, match=words):
        CrowdRegion(0, kind, 1, polygon)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda m: m["regions"].append("x"),
        lambda m: m["regions"][0].update(polygon=[[0, "a"]]),
        lambda m: m["regions"][0].update(polygon=[[0, 1, 2]]),
        lambda m: m["regions"][0].pop("kind"),
        lambda m: m["regions"][0].update(label=1.5),
        lambda m: m.update(regions={"a": 1}),
        lambda m: m.update(ids=[1, 2]),
    ],
    ids=["not-a-map", "text-vertex", "three-d", "no-kind", "float-label", "not-a-list", "short"],
)
def test_decoding_refuses_malformed_maps_with_a_schema_error(mutate):
    wire = regions_message().to_dict()
    mutate(wire)
    with pytest.raises(SchemaError) as info:
        CrowdRegions.from_bytes(msgpack.packb(wire, use_bin_type=True))
    assert "malformed message" not in info.value.problem  # a check, not a gap in them
    with pytest.raises(SchemaError):
        CrowdRegions.from_bytes(b"\x93\x01garbage")


# --------------------------------------------------------------------------------------
# The replay, without zenoh.


def test_replay_publishes_every_frame_of_the_part_in_frame_time(hotel):
    settings = ReplaySettings("cam", speed=50.0, start=100.0, end=200.0)
    replay = Replay(hotel, settings, np.random.default_rng(0))
    times = [t for t, _ in replay.frames]
    assert times[0] >= 100.0 and times[-1] < 200.0
    expected = np.unique(hotel.times[(hotel.times >= 100.0 - 1e-9) & (hotel.times < 200.0)])
    np.testing.assert_allclose(times, expected)
    np.testing.assert_allclose(replay.offsets(), (np.array(times) - times[0]) / 50.0)
    batches = list(replay.batches())
    assert [b.seq for b in batches] == list(range(len(times)))
    first = batches[0]
    rows = hotel.times == times[0]
    assert first.t == times[0] and first.observer == "cam"
    np.testing.assert_array_equal(first.ids, hotel.ids[rows])
    np.testing.assert_array_equal(first.positions, hotel.positions[rows])
    assert first.field_of_view == scene_fov(hotel)
    assert schemas.ObservationBatch.from_bytes(first.to_bytes()) == first


def test_replay_field_of_view_noise_and_misses(hotel):
    rng = np.random.default_rng(3)
    fov = (0.0, 4.5, -10.5, 0.0)
    settings = ReplaySettings("cam", fov=fov, noise=0.05, miss=0.2)
    batches = list(Replay(hotel, settings, rng).batches())
    seen = np.concatenate([b.positions for b in batches])
    assert (seen[:, 0] > -0.5).all() and (seen[:, 1] < 0.5).all()
    inside = ((hotel.positions[:, 0] >= 0) & (hotel.positions[:, 1] <= 0)).sum()
    assert 0.7 * inside < seen.shape[0] < 0.9 * inside  # about 20% missed
    assert any(b.ids.size == 0 for b in batches)  # frames with nobody in view are sent empty


def test_replay_settings_are_checked():
    with pytest.raises(ValueError, match="speed"):
        ReplaySettings("cam", speed=0.0)
    with pytest.raises(ValueError, match="--end"):
        ReplaySettings("cam", start=10.0, end=5.0)
    with pytest.raises(keys.KeyExprError):
        ReplaySettings("a/b")
