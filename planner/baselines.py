"""Baselines for the flow-aware planner: a flow-unaware boat and an energy-optimal oracle.

``plan_unaware`` steers straight at the goal; ``plan_oracle`` knows the true steady flow
and finds the least-effort path by graph search on a grid (docs/planning.md has the edge
cost and the speed margins)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from planner.strategy import NAV_WAYPOINT, local_item
from robots import boat
from robots.boat import BoatState
from robots.flows import Flow
from swarm.wire.mavlink import MissionItem, mavlink

__all__ = [
    "NEIGHBOURS",
    "OracleParams",
    "OraclePath",
    "edge_cost",
    "oracle_path",
    "plan_oracle",
    "plan_unaware",
]

DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
MISSION_FRAME = mavlink.MAV_FRAME_MISSION

NEIGHBOURS = tuple(
    (di, dj)
    for di in range(-2, 3)
    for dj in range(-2, 3)
    if (di, dj) != (0, 0) and math.gcd(abs(di), abs(dj)) == 1
)
"""The 16 neighbour offsets (cells): gcd 1 excludes the straight and diagonal doubles."""


def plan_unaware(
    state: BoatState, goal: tuple[float, float], *, goal_radius: float = 0.15
) -> list[MissionItem]:
    """Straight at the goal at full speed: one waypoint."""
    del state  # the boat goes from wherever it is
    return [local_item(0, NAV_WAYPOINT, goal, (0.0, goal_radius, 0, 0))]


@dataclass(frozen=True)
class OracleParams:
    cell: float = 0.1
    time_cost: float = 0.002
    max_speed: float = boat.MAX_SPEED
    min_speed: float = 0.02
    speed_gain: float = 1.3
    goal_radius: float = 0.15
    acceptance_radius: float = boat.ACCEPTANCE_RADIUS

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")


def edge_cost(
    length: np.ndarray, direction: np.ndarray, flow: np.ndarray, time_cost: float, max_speed: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per edge: (cost, ground speed s, |w| through the water); cost inf where infeasible.

    ``length`` (m,), ``direction`` (m, 2) unit vectors, ``flow`` (m, 2).
    """
    along = np.einsum("ij,ij->i", direction, flow)
    f2 = np.einsum("ij,ij->i", flow, flow)
    disc = along**2 - f2 + max_speed**2
    root = np.sqrt(np.maximum(disc, 0.0))
    low, high = np.maximum(along - root, 1e-9), along + root
    feasible = (disc >= 0) & (high > 1e-9)
    s = np.clip(np.sqrt(time_cost + f2), low, np.maximum(high, low))
    w2 = s**2 - 2 * s * along + f2
    cost = np.where(feasible, (length / s) * (time_cost + w2), np.inf)
    return cost, s, np.sqrt(np.maximum(w2, 0.0))


@dataclass(frozen=True)
class OraclePath:
    """The oracle's path: ``points`` (k, 2) cell centres from start to goal, and per edge
    the planned ground ``speed`` and through-water ``water_speed`` (k - 1,); ``cost`` the
    total edge cost (inf when the goal is unreachable)."""

    points: np.ndarray
    speed: np.ndarray
    water_speed: np.ndarray
    cost: float

    @property
    def planned_effort(self) -> float:
        """The effort E of the plan flown exactly: sum over edges of (l / s) |w|^2."""
        if not math.isfinite(self.cost):
            return math.inf
        lengths = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return float(np.sum(lengths / self.speed * self.water_speed**2))


def oracle_path(
    flow: Flow,
    start: tuple[float, float],
    goal: tuple[float, float],
    params: OracleParams = OracleParams(),
    t: float = 0.0,
) -> OraclePath:
    """The energy-optimal grid path in the (steady) ``flow`` frozen at time ``t``."""
    (xmin, xmax), (ymin, ymax) = flow.bounds
    nx = max(1, round((xmax - xmin) / params.cell))
    ny = max(1, round((ymax - ymin) / params.cell))
    hx, hy = (xmax - xmin) / nx, (ymax - ymin) / ny
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    centres = np.stack((xmin + (ii + 0.5) * hx, ymin + (jj + 0.5) * hy), axis=-1).reshape(-1, 2)
    index = (ii * ny + jj).ravel()
    sources, targets, costs, speeds, waters = [], [], [], [], []
    for di, dj in NEIGHBOURS:
        i2, j2 = ii.ravel() + di, jj.ravel() + dj
        ok = (i2 >= 0) & (i2 < nx) & (j2 >= 0) & (j2 < ny)
        a, b = index[ok], (i2 * ny + j2)[ok]
        delta = centres[b] - centres[a]
        length = np.hypot(delta[:, 0], delta[:, 1])
        direction = delta / length[:, None]
        f = flow.velocity(0.5 * (centres[a] + centres[b]), t)
        cost, s, w = edge_cost(length, direction, f, params.time_cost, params.max_speed)
        keep = np.isfinite(cost)
        sources.append(a[keep])
        targets.append(b[keep])
        costs.append(cost[keep])
        speeds.append(s[keep])
        waters.append(w[keep])
    src, dst = np.concatenate(sources), np.concatenate(targets)
    n = nx * ny
    graph = coo_matrix((np.concatenate(costs), (src, dst)), shape=(n, n)).tocsr()
    edge_of = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(src, dst, strict=True))}
    all_speed, all_water = np.concatenate(speeds), np.concatenate(waters)

    def cell_of(p: tuple[float, float]) -> int:
        i = min(max(int((p[0] - xmin) / hx), 0), nx - 1)
        j = min(max(int((p[1] - ymin) / hy), 0), ny - 1)
        return i * ny + j

    s0, g0 = cell_of(start), cell_of(goal)
    dist, pred = dijkstra(graph, indices=s0, return_predecessors=True)
    if not math.isfinite(dist[g0]):
        return OraclePath(centres[[s0]], np.empty(0), np.empty(0), math.inf)
    path = [g0]
    while path[-1] != s0:
        path.append(int(pred[path[-1]]))
    path.reverse()
    edges = [edge_of[(a, b)] for a, b in itertools.pairwise(path)]
    return OraclePath(centres[path], all_speed[edges], all_water[edges], float(dist[g0]))


def plan_oracle(
    flow: Flow,
    state: BoatState,
    goal: tuple[float, float],
    params: OracleParams = OracleParams(),
) -> list[MissionItem]:
    """The oracle's mission: speed changes and waypoints along ``oracle_path``."""
    path = oracle_path(flow, state.position, goal, params, state.t)
    points = list(path.points[1:])
    items: list[MissionItem] = []
    if len(points) == 0:
        return [local_item(0, NAV_WAYPOINT, goal, (0.0, params.goal_radius, 0, 0))]
    # Merge runs of edges with the same direction (and similar speed) into one leg.
    legs: list[tuple[np.ndarray, float]] = []
    previous = path.points[0]
    last_direction = None
    for point, water in zip(points, path.water_speed, strict=True):
        delta = point - previous
        direction = tuple(np.round(delta / np.hypot(*delta), 6))
        if legs and direction == last_direction:
            legs[-1] = (point, max(legs[-1][1], float(water)))
        else:
            legs.append((point, float(water)))
        last_direction, previous = direction, point
    legs[-1] = (np.asarray(goal, dtype=float), legs[-1][1])
    for k, (point, water) in enumerate(legs):
        speed = min(max(params.speed_gain * water + params.min_speed, 0.0), params.max_speed)
        items.append(
            MissionItem(
                len(items), MISSION_FRAME, DO_CHANGE_SPEED, (1.0, speed, -1.0, 0.0),
                current=not items,
            )
        )  # fmt: skip
        radius = params.goal_radius if k == len(legs) - 1 else params.acceptance_radius
        items.append(local_item(len(items), NAV_WAYPOINT, tuple(point), (0.0, radius, 0, 0)))
    return items
