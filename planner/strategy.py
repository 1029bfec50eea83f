"""The paper's flow-aware strategy: ride a coherent set, then escape to the goal.

``plan_coherent`` is a pure function from the coherent sets (``SetTracks``), the boat's
state and the goal to MAVLink mission items: a waypoint inside a set, a drift leg
(MAV_CMD_NAV_LOITER_TIME, motors off) and an escape waypoint at the goal; ``EscapeRule``
says when the ground station should end the drift. docs/planning.md has how a particle
is chosen and every parameter."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from robots import boat
from robots.boat import BoatState
from swarm.wire.mavlink import MissionItem, mavlink

__all__ = [
    "LOCAL_NED",
    "CoherentPlan",
    "EscapeRule",
    "SetTracks",
    "StrategyParams",
    "choose_drift",
    "drift_timeout",
    "local_item",
    "mission_positions",
    "plan_coherent",
]

LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME


def local_item(
    seq: int, command: int, position: tuple[float, float], params: Sequence[float]
) -> MissionItem:
    """A mission item at tank ``position`` (x east, y north) in MAV_FRAME_LOCAL_NED."""
    p = tuple(float(v) for v in params)
    return MissionItem(
        seq, LOCAL_NED, command, p, x=float(position[1]), y=float(position[0]), current=seq == 0
    )


def mission_positions(items: Sequence[MissionItem]) -> list[tuple[float, float]]:
    """The tank positions (x east, y north) of the local-frame items of a mission."""
    return [(item.y, item.x) for item in items if item.frame == LOCAL_NED]


@dataclass(frozen=True, eq=False)
class SetTracks:
    """Coherent sets with the tracks of the particles they were computed from.

    ``labels`` (n,): set of each particle; ``positions`` (T, n, 2): the particles at
    ``times`` (T,) seconds, ``positions[0]`` the reference. NaN rows are allowed in later
    samples (unobserved); they never end a drift.
    """

    labels: np.ndarray
    positions: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        labels = np.asarray(self.labels)
        positions = np.asarray(self.positions, dtype=float)
        times = np.asarray(self.times, dtype=float)
        if positions.ndim != 3 or positions.shape[2] != 2:
            raise ValueError(f"positions must have shape (T, n, 2), got {positions.shape}")
        if labels.shape != (positions.shape[1],):
            raise ValueError(f"labels must have shape ({positions.shape[1]},), got {labels.shape}")
        if times.shape != (positions.shape[0],) or not np.all(np.isfinite(times)):
            raise ValueError(f"times must be {positions.shape[0]} finite numbers")
        if np.any(np.diff(times) <= 0):
            raise ValueError("times must increase")
        if not np.all(np.isfinite(positions[0])):
            raise ValueError("reference positions (positions[0]) must be finite")
        for name, value in (("labels", labels), ("positions", positions), ("times", times)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_estimator(cls, estimator, positions, times) -> SetTracks:
        """From a fitted estimator.OnlineCoherentSets and the tracks it was fitted on."""
        return cls(np.asarray(estimator.labels_), positions, times)

    @property
    def reference(self) -> np.ndarray:
        return self.positions[0]


@dataclass(frozen=True)
class StrategyParams:
    """Tunables of the coherent strategy (metres, seconds, m/s)."""

    reach: float = 1.2
    escape_radius: float = 0.45
    interior_radius: float = 0.2
    interior_fraction: float = 0.9
    time_cost: float = 0.002
    speed: float = boat.MAX_SPEED
    acceptance_radius: float = boat.ACCEPTANCE_RADIUS
    goal_radius: float = 0.15
    min_headway: float = 0.1
    entry_radius: float = 0.25
    outer_radius: float = 0.9
    flow_margin: float = 1.25
    drift_margin: float = 1.5
    drift_slack: float = 10.0
    min_closing: float = 0.07

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        if self.speed <= 0:
            raise ValueError(f"speed must be positive, got {self.speed}")


@dataclass(frozen=True)
class CoherentPlan:
    """The chosen drift: particle index, entry point, drift time (s), predicted drift end,
    its set, and the estimated cost; ``particle`` is None for a direct mission."""

    particle: int | None
    entry: tuple[float, float] | None
    drift_time: float
    drift_end: tuple[float, float] | None
    label: int | None
    cost: float


def _interior(sets: SetTracks, candidates: np.ndarray, params: StrategyParams) -> np.ndarray:
    tree = cKDTree(sets.reference)
    keep = np.zeros(len(candidates), dtype=bool)
    for i, j in enumerate(candidates):
        near = tree.query_ball_point(sets.reference[j], params.interior_radius)
        same = np.mean(sets.labels[near] == sets.labels[j])
        keep[i] = same >= params.interior_fraction
    return keep


def _headway(direction: np.ndarray, flow: np.ndarray, speed: float) -> np.ndarray:
    """Best ground speed (m/s) along ``direction`` (m, 2) in ``flow`` (m, 2) at ``speed``
    through the water; -1 where the flow cannot be held (NaN flow: unobserved)."""
    unit = direction / np.maximum(np.linalg.norm(direction, axis=1), 1e-9)[:, None]
    along = np.einsum("ij,ij->i", unit, flow)
    across2 = np.einsum("ij,ij->i", flow, flow) - along**2
    headway = np.where(across2 <= speed**2, along + np.sqrt(np.abs(speed**2 - across2)), -1.0)
    return np.nan_to_num(headway, nan=-1.0)


def choose_drift(
    sets: SetTracks, start: tuple[float, float], goal: tuple[float, float], params: StrategyParams
) -> CoherentPlan:
    """The drift of the cheapest mission from ``start`` to ``goal`` (see the module doc)."""
    start_xy = np.asarray(start, dtype=float)
    goal_xy = np.asarray(goal, dtype=float)
    v = params.speed
    direct_distance = float(np.linalg.norm(goal_xy - start_xy))
    direct = CoherentPlan(
        None, None, 0.0, None, None, direct_distance * v + params.time_cost * (direct_distance / v)
    )
    if direct_distance <= params.escape_radius:
        return direct
    reference = sets.reference
    reach = np.linalg.norm(reference - start_xy, axis=1)
    candidates = np.flatnonzero(reach <= params.reach)
    if candidates.size == 0:
        return direct
    candidates = candidates[_interior(sets, candidates, params)]
    if candidates.size == 0:
        return direct
    tracks = sets.positions[:, candidates]  # (T, m, 2)
    to_goal = np.linalg.norm(tracks - goal_xy, axis=2)  # NaN for unobserved
    close = np.nan_to_num(to_goal, nan=np.inf) <= params.escape_radius
    close[0] = False  # a drift of zero length is the direct mission
    arrives = close.any(axis=0)
    if not arrives.any():
        return direct
    first = np.where(arrives, close.argmax(axis=0), 0)
    columns = np.arange(candidates.size)
    # Drift on to the closest approach of the pass that ``first`` begins: the rest of the
    # way the current, not the motors, brings the boat nearer the goal.
    steps = np.arange(len(sets.times))[:, None]
    passing = close & (steps >= first[None, :])
    passing &= np.cumsum(~passing & (steps > first[None, :]), axis=0) == 0
    first = np.where(arrives, np.argmin(np.where(passing, to_goal, np.inf), axis=0), 0)
    # The escape must make headway in the local flow (estimated from the track itself),
    # and so must the drive to the entry, both at the entry and where the boat starts.
    after = np.minimum(first + 1, len(sets.times) - 1)
    span = (sets.times[after] - sets.times[first - 1])[:, None]
    flow_end = (tracks[after, columns] - tracks[first - 1, columns]) / span
    # Flows are scaled by ``flow_margin``: the model's flow may be weaker than the truth.
    k = params.flow_margin
    escape_ok = _headway(goal_xy - tracks[first, columns], k * flow_end, v) >= params.min_headway
    flow_entry = k * (tracks[1] - tracks[0]) / (sets.times[1] - sets.times[0])
    nearest = int(np.argmin(np.linalg.norm(reference - start_xy, axis=1)))
    flow_start = (
        k * (sets.positions[1, nearest] - reference[nearest]) / (sets.times[1] - sets.times[0])
    )
    drive_dir = reference[candidates] - start_xy
    drive_ok = (reach[candidates] <= params.entry_radius) | (
        (_headway(drive_dir, flow_entry, v) >= params.min_headway)
        & (_headway(drive_dir, flow_start[None, :], v) >= params.min_headway)
    )
    arrives &= escape_ok & drive_ok
    drift_time = sets.times[first] - sets.times[0]
    escape = to_goal[first, columns]
    drive = reach[candidates]
    # Effort of a leg driven at ``v`` through the water: v^2 x its duration, i.e.
    # v^2 x distance / ground speed, the ground speed from the model's flow (unscaled).
    drive_speed = np.minimum(
        _headway(drive_dir, flow_entry / k, v), _headway(drive_dir, flow_start[None, :] / k, v)
    )
    escape_speed = _headway(goal_xy - tracks[first, columns], flow_end, v)
    drive_time = np.where(
        reach[candidates] <= params.entry_radius,
        0.0,
        np.maximum(drive - params.entry_radius, 0.0) / np.maximum(drive_speed, params.min_headway),
    )
    escape_time = np.maximum(escape - params.goal_radius, 0.0) / np.maximum(
        escape_speed, params.min_headway
    )
    cost = v**2 * (drive_time + escape_time) + params.time_cost * (
        drive_time + escape_time + drift_time
    )
    cost = np.where(arrives, cost, np.inf)
    best = int(np.argmin(cost))
    if not cost[best] < direct.cost:
        return direct
    j = int(candidates[best])
    end = tracks[first[best], best]
    return CoherentPlan(
        particle=j,
        entry=(float(reference[j, 0]), float(reference[j, 1])),
        drift_time=float(drift_time[best]),
        drift_end=(float(end[0]), float(end[1])),
        label=int(sets.labels[j]),
        cost=float(cost[best]),
    )


@dataclass(frozen=True)
class EscapeRule:
    """The ground station's half of the strategy: when to cut a drift short.

    While the boat drifts (motors off, so its ground velocity ``state.vx, vy`` is the local
    flow, as telemetry reports it), escape once it is within ``radius`` of the goal and
    driving at ``speed`` would make at least ``min_headway`` m/s towards it: upstream of
    the goal, not already swept past it.
    """

    radius: float = 0.45
    min_headway: float = 0.1
    speed: float = boat.MAX_SPEED
    outer_radius: float = 0.9
    min_closing: float = 0.07

    @classmethod
    def from_params(cls, params: StrategyParams) -> EscapeRule:
        return cls(
            params.escape_radius,
            params.min_headway,
            params.speed,
            params.outer_radius,
            params.min_closing,
        )

    def should_escape(self, state: BoatState, goal: tuple[float, float]) -> bool:
        """Within ``radius`` with headway; or within ``outer_radius`` with headway once the
        drift closes on the goal slower than ``min_closing`` m/s (near its closest
        approach): the true flow may carry the boat past farther off than the model said,
        and the slower the drift closes, the more it sweeps the boat sideways instead."""
        gap = boat.distance(state, goal)
        if gap > self.outer_radius:
            return False
        direction = np.array([[goal[0] - state.x, goal[1] - state.y]])
        flow = np.array([[state.vx, state.vy]])
        if _headway(direction, flow, self.speed)[0] < self.min_headway:
            return False
        closing = float(direction[0] @ flow[0]) / max(gap, 1e-9)
        return gap <= self.radius or closing <= self.min_closing


def drift_timeout(drift_time: float, params: StrategyParams) -> float:
    """LOITER_TIME param1 for a predicted drift: margin x prediction + slack (s)."""
    return drift_time * params.drift_margin + params.drift_slack


def plan_coherent(
    sets: SetTracks,
    state: BoatState,
    goal: tuple[float, float],
    params: StrategyParams = StrategyParams(),  # frozen: a shared default is safe
) -> list[MissionItem]:
    """The mission (MAVLink items, local NED) of the coherent strategy from ``state``."""
    plan = choose_drift(sets, state.position, goal, params)
    items: list[MissionItem] = []
    if plan.entry is not None:
        items.append(local_item(0, NAV_WAYPOINT, plan.entry, (0.0, params.entry_radius, 0, 0)))
        items.append(
            local_item(
                1,
                NAV_LOITER_TIME,
                plan.entry,
                (drift_timeout(plan.drift_time, params), 0.0, params.entry_radius, 0),
            )
        )
    items.append(local_item(len(items), NAV_WAYPOINT, goal, (0.0, params.goal_radius, 0, 0)))
    return items
