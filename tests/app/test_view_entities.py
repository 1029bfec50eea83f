"""The live view's pure mapping (swarm.app.view_entities): message -> entities, no network."""

import numpy as np
import pytest

from swarm.app import view_entities as ve
from swarm.wire import colours, schemas

NAN = float("nan")


def make_sets(positions=None, **overrides):
    fields = dict(
        t=1.5,
        step=15,
        ids=np.array([0, 1, 2, 3]),
        labels=np.array([0, 1, 2, 1]),
        eigenvalues=np.array([1.0, 0.97, 0.9]),
        n_sets=3,
        n_observed=4,
        stamp=1000.0,
        source_stamps={"observer/south": 999.9, "glider/g1": 999.75},
        positions=positions,
    )
    fields.update(overrides)
    return schemas.CoherentSets(**fields)


def by_path(frame: ve.Frame) -> dict:
    return {e.path: e for e in frame.entities}


def test_sets_particles_are_coloured_with_the_set_palette_and_unknown_rows_left_out():
    positions = np.array([[0.1, 0.1], [NAN, NAN], [1.9, 0.9], [1.0, 0.5]])
    frame = ve.sets_entities(make_sets(positions))
    particles = by_path(frame)["world/sets/particles"]
    assert particles.positions.tolist() == [[0.1, 0.1], [1.9, 0.9], [1.0, 0.5]]
    assert particles.colours.tolist() == colours.set_rgb(np.array([0, 2, 1])).tolist()
    assert frame.stamp == 1000.0


def test_sets_time_series_eigenvalues_and_latency_per_source():
    entities = by_path(ve.sets_entities(make_sets()))
    assert [entities[f"plots/eigenvalues/{k}"].value for k in range(3)] == [1.0, 0.97, 0.9]
    assert entities["plots/latency_ms/observer-south"].value == pytest.approx(100.0, abs=1e-6)
    assert entities["plots/latency_ms/glider-g1"].value == pytest.approx(250.0, abs=1e-6)
    # Without positions there is nothing to put on the map.
    assert not [p for p in entities if p.startswith("world/")]


def test_region_raster_takes_the_nearest_particles_set_and_is_clear_far_from_all():
    rng = np.random.default_rng(0)
    west = rng.uniform([0.0, 0.0], [1.0, 1.0], (200, 2))
    east = rng.uniform([3.0, 0.0], [4.0, 1.0], (200, 2))
    labels = np.r_[np.zeros(200, int), np.full(200, 2)]
    raster = ve.region_raster(np.vstack([west, east]), labels, cells=40)
    rows, cols, _ = raster.rgba.shape
    assert cols == 40 and rows >= 9
    assert raster.origin[0] == pytest.approx(west[:, 0].min())

    def pixel(x, y):
        col = int((x - raster.origin[0]) / raster.cell)
        row = int((y - raster.origin[1]) / raster.cell)
        return raster.rgba[row, col]

    assert pixel(0.5, 0.5)[:3].tolist() == list(colours._rgb(colours.SET_COLOURS[0]))
    assert pixel(3.5, 0.5)[:3].tolist() == list(colours._rgb(colours.SET_COLOURS[2]))
    assert pixel(0.5, 0.5)[3] == ve.REGION_ALPHA
    assert pixel(2.0, 0.5)[3] == 0  # between the two, far from every particle
    assert ve.region_raster(np.full((3, 2), NAN), np.zeros(3, int)) is None


def test_observer_field_of_view_is_a_labelled_box():
    batch = schemas.ObservationBatch(
        observer="south",
        seq=3,
        t=0.3,
        stamp=5.0,
        ids=np.array([1, 2]),
        positions=np.array([[0.1, 0.2], [0.3, 0.4]]),
        field_of_view=(0.0, 2.0, 0.0, 0.48),
    )
    (box,) = ve.observation_entities(batch).entities
    assert box.path == "world/fov/south"
    assert box.mins.tolist() == [[0.0, 0.0]] and box.sizes.tolist() == [[2.0, 0.48]]
    assert box.labels == ("south",)


def test_fixes_go_to_their_roles_layer():
    fix = schemas.GliderFix(
        glider="g1", seq=1, t=0.1, stamp=2.0, position=(0.5, 0.5), velocity=(NAN, NAN)
    )
    assert ve.fix_entities(fix).paths == ("world/gliders/g1",)
    assert ve.fix_entities(fix, layer="drifters").paths == ("world/drifters/g1",)


def coherent_mission(**overrides):
    fields = dict(
        boat="1",
        planner="coherent",
        state="running",
        t=42.0,
        stamp=7.0,
        start=(0.5, 0.3),
        goal=(4.0, 0.3),
        # plan_coherent: a waypoint at the entry, the drift (LOITER_TIME) there, the goal
        waypoints=np.array([[1.0, 1.0], [1.0, 1.0], [4.0, 0.3]]),
        track=np.array([[0.5, 0.3], [0.8, 0.7], [1.1, 1.2]]),
        time_s=42.0,
        effort=0.0125,
        motor_s=12.0,
    )
    fields.update(overrides)
    return schemas.MissionStatus(**fields)


def test_drift_items_are_those_at_the_point_before_them():
    assert ve.drift_items(np.array([[1.0, 1.0], [1.0, 1.0], [4.0, 0.3]])).tolist() == [
        False,
        True,
        False,
    ]
    assert ve.drift_items(np.array([[4.0, 0.3]])).tolist() == [False]  # unaware: straight
    assert ve.drift_items(np.zeros((0, 2))).tolist() == []


def test_mission_draws_the_boat_track_waypoints_drift_goal_and_energy():
    entities = by_path(ve.mission_entities(coherent_mission()))
    boat = entities["world/boats/1/position"]
    assert boat.positions.tolist() == [[1.1, 1.2]]  # the track's last point
    assert boat.labels == ("boat 1 (coherent): running",)
    assert entities["world/boats/1/track"].strips[0].shape == (3, 2)
    waypoints = entities["world/boats/1/waypoints"]
    assert waypoints.labels == ("0: waypoint", "1: drift (motors off)", "2: waypoint")
    assert waypoints.colours[1].tolist() == list(ve.DRIFT_RGB)
    legs = entities["world/boats/1/mission"]
    assert [s.tolist() for s in legs.strips] == [[[0.5, 0.3], [1.0, 1.0]], [[1.0, 1.0], [4.0, 0.3]]]
    assert legs.colours == (ve.WAYPOINT_RGB, ve.DRIFT_RGB)
    assert legs.labels == ("drive", "drift, then escape")
    assert entities["world/goal"].positions.tolist() == [[4.0, 0.3]]
    assert entities["plots/energy/1"].value == 0.0125


def test_a_mission_without_track_or_waypoints_shows_the_boat_at_its_start():
    status = coherent_mission(state="waiting", waypoints=np.zeros((0, 2)), track=np.zeros((0, 2)))
    entities = by_path(ve.mission_entities(status))
    assert entities["world/boats/1/position"].positions.tolist() == [[0.5, 0.3]]
    assert "world/boats/1/track" not in entities and "world/boats/1/waypoints" not in entities


def test_drift_legs_are_the_track_made_while_the_motors_were_off():
    track = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.5, 0.5], [3.0, 1.0], [3.5, 1.0]])
    drifts = ve.DriftTracks()
    first = drifts.entities(coherent_mission(time_s=10.0, motor_s=10.0, track=track[:3]))
    assert "world/boats/1/drift" not in first.paths  # nothing to compare with yet
    drifting = coherent_mission(time_s=20.0, motor_s=10.0, track=track[:5])  # motors off
    (drift,) = [e for e in drifts.entities(drifting).entities if e.path.endswith("/drift")]
    assert [s.tolist() for s in drift.strips] == [track[2:5].tolist()]
    assert drift.colours == (ve.DRIFT_RGB,) and drift.draw_order == ve.BOAT_DRAW_ORDER
    driving = drifts.update(coherent_mission(time_s=30.0, motor_s=15.0, track=track))
    assert len(driving.strips) == 1  # the drift so far stays drawn, nothing added
    # Another boat is followed on its own; a new mission (its time restarts) starts afresh.
    assert drifts.update(coherent_mission(boat="2", time_s=5.0, track=track[:2])) is None
    assert drifts.update(coherent_mission(time_s=0.0, motor_s=0.0, track=track[:1])) is None
