"""What the live view draws: a decoded message -> the entities to log, as plain data.

Pure functions, no zenoh and no viewer library: each ``*_entities`` function takes one
message of the channel table (swarm.wire.schemas) and returns a :class:`Frame` (the
message's publication stamp and the entities it updates); swarm.app.view turns them into
rerun archetypes and logs them. Sets are coloured with swarm.wire.colours, as in every
figure. Entity paths: ``world/...`` is the map (x east, y north), ``plots/...`` the time
series; docs/view.md says what each one is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from swarm.wire import colours, schemas

# The map: everything under it is drawn north up (the shell flips y there once: the viewer's
# 2-D views draw y downwards, as images are).
MAP = "world"
PLOTS = "plots"
EIGENVALUES = f"{PLOTS}/eigenvalues"
LATENCY = f"{PLOTS}/latency_ms"
ENERGY = f"{PLOTS}/energy"

REGION_CELLS = 96  # cells along the longer side of the sets' bounding box
REGION_ALPHA = 90  # of 255: the particles stay visible through their region
REGION_DRAW_ORDER = -20.0  # below everything else on the map
BOAT_DRAW_ORDER = 50.0  # boats, their tracks, missions and the goal: above the particles
FOV_RGB = (90, 90, 90)
GLIDER_RGB = (0, 0, 0)
BOAT_RGB = (20, 20, 20)
TRACK_RGB = (60, 60, 60)
WAYPOINT_RGB = (120, 120, 120)
DRIFT_RGB = (0, 170, 200)  # a drift leg (motors off): not a set colour of tab10's first 3
GOAL_RGB = (200, 0, 0)

RGB = tuple[int, int, int]


@dataclass(frozen=True, eq=False)
class Points:
    """2-D points; ``radius`` in screen points (the map's scale differs by flow)."""

    path: str
    positions: np.ndarray  # (n, 2)
    colours: np.ndarray  # (n, 3) uint8
    radius: float = 2.0
    labels: tuple[str, ...] | None = None
    draw_order: float | None = None  # None: the viewer's default for its kind


@dataclass(frozen=True, eq=False)
class Lines:
    """Line strips, one colour and label each; ``radius`` in screen points."""

    path: str
    strips: tuple[np.ndarray, ...]  # each (m, 2)
    colours: tuple[RGB, ...]
    radius: float = 1.0
    labels: tuple[str, ...] | None = None
    draw_order: float | None = None


@dataclass(frozen=True, eq=False)
class Boxes:
    path: str
    mins: np.ndarray  # (k, 2)
    sizes: np.ndarray  # (k, 2)
    colour: RGB
    labels: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class Raster:
    """An RGBA image laid on the map: pixel (col, row) covers ``origin + (col, row) * cell``."""

    path: str
    rgba: np.ndarray  # (rows, cols, 4) uint8, row 0 at the lowest y
    origin: tuple[float, float]
    cell: float


@dataclass(frozen=True)
class Scalar:
    path: str
    value: float


Entity = Points | Lines | Boxes | Raster | Scalar


@dataclass(frozen=True)
class Frame:
    """The entities one message updates, at its publication ``stamp`` (time.time())."""

    stamp: float
    entities: tuple[Entity, ...]

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(e.path for e in self.entities)


def _rgb_rows(rgb: RGB, n: int) -> np.ndarray:
    return np.tile(np.array(rgb, dtype=np.uint8), (n, 1))


def _segment(name: str) -> str:
    """A name as one entity path segment (source names hold a '/': observer/south)."""
    return name.replace("/", "-")


# --------------------------------------------------------------------------------------
# The fusion's sets.


def region_raster(
    positions: np.ndarray, labels: np.ndarray, cells: int = REGION_CELLS
) -> Raster | None:
    """Each set's region: every cell of a grid over the particles takes the set of its
    nearest particle (as the fusion's ``predict`` labels a point), and cells farther from
    every particle than about two particle spacings stay transparent. None without
    particles. Rows whose positions hold NaN (not known) are left out."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    labels = np.asarray(labels, dtype=np.int64)
    known = np.isfinite(positions).all(axis=1)
    points, labels = positions[known], labels[known]
    if points.shape[0] == 0:
        return None
    lo = points.min(axis=0)
    span = np.maximum(points.max(axis=0) - lo, 1e-9)
    cell = float(span.max()) / cells
    cols, rows = (max(math.ceil(float(s) / cell), 1) for s in span)
    xs = lo[0] + (np.arange(cols) + 0.5) * cell
    ys = lo[1] + (np.arange(rows) + 0.5) * cell
    centres = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)  # row-major: y rows
    distance, nearest = cKDTree(points).query(centres)
    spacing = math.sqrt(float(span[0] * span[1]) / points.shape[0]) if min(span) > 1e-9 else cell
    reach = max(2.0 * spacing, 1.5 * cell)
    rgba = np.zeros((rows * cols, 4), dtype=np.uint8)
    rgba[:, :3] = colours.set_rgb(labels[nearest])
    rgba[:, 3] = np.where(distance <= reach, REGION_ALPHA, 0)
    return Raster(
        f"{MAP}/sets/regions", rgba.reshape(rows, cols, 4), (float(lo[0]), float(lo[1])), cell
    )


def sets_entities(sets: schemas.CoherentSets) -> Frame:
    """The fused particles coloured by set, each set's region, the dominant eigenvalues and
    the fusion's latency per source (its publication stamp minus the stamp of that source's
    latest message it fused: how old each source's data is when the sets come out)."""
    out: list[Entity] = []
    if sets.positions is not None:
        known = np.isfinite(sets.positions).all(axis=1)
        out.append(
            Points(
                f"{MAP}/sets/particles",
                sets.positions[known],
                colours.set_rgb(sets.labels[known]),
                radius=2.5,
            )
        )
        region = region_raster(sets.positions, sets.labels)
        if region is not None:
            out.append(region)
    out += [Scalar(f"{EIGENVALUES}/{k}", float(v)) for k, v in enumerate(sets.eigenvalues)]
    out += latency_entities(sets.stamp, sets.source_stamps)
    return Frame(sets.stamp, tuple(out))


def latency_entities(stamp: float, source_stamps: Mapping[str, float]) -> list[Scalar]:
    return [
        Scalar(f"{LATENCY}/{_segment(source)}", (stamp - source_stamp) * 1000.0)
        for source, source_stamp in sorted(source_stamps.items())
    ]


# --------------------------------------------------------------------------------------
# Sensors.


def observation_entities(batch: schemas.ObservationBatch) -> Frame:
    """The observer's field of view (xmin, xmax, ymin, ymax) as a labelled box."""
    xmin, xmax, ymin, ymax = batch.field_of_view
    box = Boxes(
        f"{MAP}/fov/{batch.observer}",
        np.array([[xmin, ymin]]),
        np.array([[xmax - xmin, ymax - ymin]]),
        FOV_RGB,
        (batch.observer,),
    )
    return Frame(batch.stamp, (box,))


def fix_entities(fix: schemas.GliderFix, layer: str = "gliders") -> Frame:
    """A glider's (or, in ``layer="drifters"``, a drifter's) position, labelled."""
    point = Points(
        f"{MAP}/{layer}/{fix.glider}",
        np.array([fix.position], dtype=float),
        _rgb_rows(GLIDER_RGB, 1),
        radius=4.0,
        labels=(fix.glider,),
    )
    return Frame(fix.stamp, (point,))


# --------------------------------------------------------------------------------------
# Boats.


def drift_items(waypoints: np.ndarray) -> np.ndarray:
    """(k,) bool: which waypoints of a mission are drifts (motors off).

    The coherent planner's drift is a LOITER_TIME item at the entry point right after the
    waypoint that reaches it (planner.strategy.plan_coherent), and the mission status lists
    the items' positions in order, so a drift is an item at the same point as the one
    before it."""
    waypoints = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    out = np.zeros(waypoints.shape[0], dtype=bool)
    if waypoints.shape[0] > 1:
        out[1:] = np.all(np.isclose(waypoints[1:], waypoints[:-1], rtol=0.0, atol=1e-6), axis=1)
    return out


def mission_entities(status: schemas.MissionStatus) -> Frame:
    """One boat: where it is, its track, its current mission's waypoints and legs (a drift
    marked), the goal, and its energy (``effort``, m^2/s) as a time series."""
    base = f"{MAP}/boats/{status.boat}"
    track = status.track
    here = track[-1] if track.shape[0] else np.asarray(status.start, dtype=float)
    out: list[Entity] = [
        Points(
            f"{base}/position",
            np.array([here], dtype=float),
            _rgb_rows(BOAT_RGB, 1),
            radius=5.0,
            labels=(f"boat {status.boat} ({status.planner}): {status.state}",),
            draw_order=BOAT_DRAW_ORDER,
        )
    ]
    if track.shape[0] >= 2:
        out.append(
            Lines(f"{base}/track", (track,), (TRACK_RGB,), radius=1.0, draw_order=BOAT_DRAW_ORDER)
        )
    waypoints = status.waypoints
    if waypoints.shape[0]:
        drift = drift_items(waypoints)
        out.append(
            Points(
                f"{base}/waypoints",
                waypoints,
                np.where(drift[:, None], DRIFT_RGB, WAYPOINT_RGB).astype(np.uint8),
                radius=4.0,
                labels=tuple(
                    f"{k}: drift (motors off)" if d else f"{k}: waypoint"
                    for k, d in enumerate(drift)
                ),
                draw_order=BOAT_DRAW_ORDER,
            )
        )
        out.append(mission_legs(f"{base}/mission", np.asarray(status.start), waypoints, drift))
    out.append(
        Points(
            f"{MAP}/goal",
            np.array([status.goal], dtype=float),
            _rgb_rows(GOAL_RGB, 1),
            radius=6.0,
            labels=("goal",),
            draw_order=BOAT_DRAW_ORDER,
        )
    )
    out.append(Scalar(f"{ENERGY}/{status.boat}", float(status.effort)))
    return Frame(status.stamp, tuple(out))


def mission_legs(path: str, start: np.ndarray, waypoints: np.ndarray, drift: np.ndarray) -> Lines:
    """The planned legs start -> each waypoint; the leg that leaves a drift point (the boat
    drifts with the set, then escapes to the next waypoint) is drawn in the drift colour."""
    points = np.vstack([np.asarray(start, dtype=float).reshape(1, 2), waypoints])
    strips, rgb, labels = [], [], []
    for k in range(waypoints.shape[0]):
        if drift[k]:
            continue  # no leg: the drift starts where the previous item ended
        leaving_drift = k > 0 and drift[k - 1]
        strips.append(points[k : k + 2])
        rgb.append(DRIFT_RGB if leaving_drift else WAYPOINT_RGB)
        labels.append("drift, then escape" if leaving_drift else "drive")
    return Lines(
        path, tuple(strips), tuple(rgb), radius=1.0, labels=tuple(labels),
        draw_order=BOAT_DRAW_ORDER,
    )  # fmt: skip


class DriftTracks:
    """Where each boat has drifted, from its mission statuses: between two statuses its
    mission time went on while its motors ran no longer (``motor_s`` unchanged), so the track
    it made in between was a drift. Kept per boat, over its mission (a new mission, whose
    time restarts, starts afresh). Not thread-safe: one worker draws every status."""

    def __init__(self) -> None:
        self._last: dict[str, schemas.MissionStatus] = {}
        self._strips: dict[str, list[np.ndarray]] = {}

    def entities(self, status: schemas.MissionStatus) -> Frame:
        """mission_entities, plus the boat's drift legs so far on its track."""
        frame = mission_entities(status)
        drift = self.update(status)
        return frame if drift is None else Frame(frame.stamp, (*frame.entities, drift))

    def update(self, status: schemas.MissionStatus) -> Lines | None:
        previous = self._last.get(status.boat)
        self._last[status.boat] = status
        strips = self._strips.setdefault(status.boat, [])
        if previous is None or status.time_s < previous.time_s:
            strips.clear()
        elif (
            status.time_s > previous.time_s
            and status.motor_s <= previous.motor_s
            and previous.track.shape[0]
            and status.track.shape[0] >= previous.track.shape[0]
        ):
            # The track points since the previous status, from its last one on.
            strips.append(status.track[previous.track.shape[0] - 1 :])
        if not strips:
            return None
        return Lines(
            f"{MAP}/boats/{status.boat}/drift",
            tuple(strips),
            (DRIFT_RGB,) * len(strips),
            radius=2.5,  # unlabelled: the drift waypoint's label names the colour
            draw_order=BOAT_DRAW_ORDER,
        )
