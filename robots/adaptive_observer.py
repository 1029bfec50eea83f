"""`swarm observer --adaptive`: a live observer that flies its field of view with the
adaptive coverage policy (robots/coverage.py) and keeps away from the others' claims.

``AdaptivePilot`` is the zenoh-free logic, given to a ``robots.observer.Observer``: before
the fusion's first coherent sets the observer flies its static or bouncing field of view
as any observer; after them, at each truth the pilot flies towards the target it chose at
the previous one (speed and turn limits, battery endurance: coverage.Motion), the
observer looks, and the pilot chooses the next target from the need of the fusion's
tracked particles: coverage's needs (by default staleness only) plus a goal term
(``goal_proximity``: particles in or near the goal of a boat's mission, from the planner's
MissionStatus). Staleness is its own: each particle's last sighting, from its own batches
and from the fused positions in the sets (what the fleet saw), aged on the fleet's clock
(as of the sets' lag: the others' sightings come a step late). By default (the learned
policy, swarm bench coverage's adaptive arm) the need goes where a flow field learned from
those sightings carries each particle, as far as the catch rate measured in its own field
of view trusts that (``LearnedExpectation``); ``--policy first`` puts it where each was
last seen. Its claim (target and
rectangle) goes out on ``fleet/observer/<id>/claim``; the others' claims, while fresh and
their observer present, go to coverage.choose_target, except one that came onto its own
place (``give_way``). ``AdaptiveLink`` is the zenoh side
(robots.observer.serve's extras). docs/coverage.md "Live observers" has the rules.

Over 600 lines: the pilot, its link and its flags are one feature, in that order.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from robots import coverage
from robots.coverage import Grid, Motion, NeedWeights, Point, Policy, ViewState
from swarm.wire import keys, schemas
from swarm.wire.rejects import RejectCounter

if TYPE_CHECKING:
    import zenoh

    from swarm.wire.presence import PresenceWatcher

log = logging.getLogger(__name__)

FieldOfView = tuple[float, float, float, float]
"""(xmin, xmax, ymin, ymax), as robots.observer's."""

GRID_CELLS = 40
"""Candidate centres along the domain's longer side (the shorter in proportion, >= 4)."""

POLICIES = ("learned", "first")
"""Where the need goes (docs/coverage.md): ``learned``, the bench's adaptive arm (where a
flow field learned from the sightings carries each particle, as far as the measured catch
rate trusts it); ``first``, the first policy (where each particle was last seen)."""
STALE_ONLY = NeedWeights(confidence=0.0, stale=1.0, boundary=0.0)
"""The needs of the bench's adaptive arm (swarm/app/bench_coverage.py), the learned policy's
default: staleness only."""
FIRST_NEEDS = NeedWeights()
"""The first policy's needs: confidence, staleness and boundary, 1 each."""
CATCH_HORIZON = 10.0
"""The catch rate's bins span this many stale times (the bench's horizon is 10 of them on
every flow); older ages share the last bin."""


# --------------------------------------------------------------------------------------
# Pure pieces.


def goal_proximity(
    positions: np.ndarray, goals: np.ndarray, radius: float, period_x: float | None = None
) -> np.ndarray:
    """(n,) how much each position is in a goal region: 1 within ``radius`` of a goal
    (goals (g, 2)), falling linearly to 0 at twice the radius, 0 beyond and for NaN rows
    or no goals."""
    if not (radius > 0 and math.isfinite(radius)):
        raise ValueError(f"goal radius must be a positive number, got {radius!r}")
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    goals = np.asarray(goals, dtype=float).reshape(-1, 2)
    out = np.zeros(len(positions))
    for gx, gy in goals:
        dx = positions[:, 0] - gx
        if period_x is not None:
            dx = (dx + period_x / 2) % period_x - period_x / 2
        distance = np.hypot(dx, positions[:, 1] - gy)
        with np.errstate(invalid="ignore"):
            out = np.fmax(out, np.clip(2.0 - distance / radius, 0.0, 1.0))
    return np.nan_to_num(out, nan=0.0)


@dataclass(frozen=True)
class Heard:
    """A message of a peer and when it came (time.monotonic()); for a claim, whether its
    target ``moved`` from that of the peer's claim heard before it (a first one has not:
    nothing says it did)."""

    message: schemas.ObserverClaim | schemas.MissionStatus
    received: float
    moved: bool = False


@dataclass(frozen=True)
class Claimed:
    """A claim's target and whether it moved from the claim before it (``give_way``)."""

    target: Point
    moved: bool = False


def live_claims(
    claims: Mapping[str, Heard],
    now: float,
    timeout: float,
    left: Callable[[str], bool] = lambda _: False,
) -> dict[str, Claimed]:
    """The claims that still count, by observer: received within ``timeout`` seconds of
    ``now`` and from an observer not ``left`` (its presence token gone)."""
    return {
        observer: Claimed(heard.message.target, heard.moved)
        for observer, heard in sorted(claims.items())
        if isinstance(heard.message, schemas.ObserverClaim)
        and now - heard.received <= timeout
        and not left(observer)
    }


def give_way(
    own: Claimed | None,
    observer_id: str,
    peers: Mapping[str, Claimed],
    motion: Motion,
    period_x: float | None = None,
) -> np.ndarray:
    """(m, 2) the targets of the ``peers``' claims that the observer ``observer_id``, whose
    own last claim is ``own`` (None: it has claimed nothing), keeps off (choose_target's
    claims). A place goes to whoever claimed it first: every claim counts except one that
    moved onto the observer's own (its target inside the field of view, of ``motion``'s
    size, that the observer claimed) while its own stayed, and, when both moved at once, the
    claim of a peer ranked after it (ids in order). Two observers that answer each other's
    claims of the step before at the same time would otherwise both leave a place they both
    chose, both choose the same next one, and so on (docs/coverage.md, "Live observers")."""
    targets = []
    for observer, claim in sorted(peers.items()):
        if own is not None and claim.moved and (not own.moved or observer > observer_id):
            if coverage.inside(np.array([claim.target]), own.target, motion, period_x)[0]:
                continue  # it came onto this observer's place: it is the one to give way
        targets.append(claim.target)
    return np.array(targets, dtype=float).reshape(-1, 2)


def live_goals(statuses: Mapping[str, Heard], now: float, timeout: float) -> np.ndarray:
    """(g, 2) the goals of the missions still under way (not reached or failed) whose
    status came within ``timeout`` seconds of ``now``."""
    goals = [
        heard.message.goal
        for _, heard in sorted(statuses.items())
        if isinstance(heard.message, schemas.MissionStatus)
        and not heard.message.final
        and now - heard.received <= timeout
    ]
    return np.array(goals, dtype=float).reshape(-1, 2)


def merge_ids(ids: np.ndarray, more: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the sorted union of the sorted ``ids`` and ``more``, the row of each of ``ids`` in
    it): how the memories below grow when particles they had not heard of come."""
    merged = np.union1d(ids, np.asarray(more, dtype=np.int64))
    return merged, np.searchsorted(merged, ids)


def rows_of(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """(n,) the row of each of ``wanted`` in the sorted ``ids``, -1 for one not there."""
    wanted = np.asarray(wanted, dtype=np.int64)
    if not len(ids):
        return np.full(len(wanted), -1, dtype=np.intp)
    rows = np.minimum(np.searchsorted(ids, wanted), len(ids) - 1)
    return np.where(ids[rows] == wanted, rows, -1)


class ParticleMemory:
    """What an observer knows of each particle it has heard of, by id: where it was last
    seen and when, and where it was first known (for the set boundaries)."""

    def __init__(self) -> None:
        self.ids = np.zeros(0, dtype=np.int64)  # sorted
        self.last_seen = np.zeros(0)
        self.last_position = np.zeros((0, 2))
        self.first_position = np.zeros((0, 2))

    def __len__(self) -> int:
        return len(self.ids)

    def saw(self, ids: np.ndarray, positions: np.ndarray, t: float) -> None:
        """Particles ``ids`` were at ``positions`` (NaN rows: not seen) at time ``t``."""
        ids = np.asarray(ids, dtype=np.int64)
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        seen = np.isfinite(positions).all(axis=1)
        ids, positions = ids[seen], positions[seen]
        new = np.setdiff1d(ids, self.ids)
        if new.size:
            merged, rows = merge_ids(self.ids, new)
            last_seen = np.full(len(merged), -np.inf)
            last, first = np.full((len(merged), 2), np.nan), np.full((len(merged), 2), np.nan)
            last_seen[rows], last[rows], first[rows] = (
                self.last_seen,
                self.last_position,
                self.first_position,
            )
            self.ids, self.last_seen, self.last_position, self.first_position = (
                merged,
                last_seen,
                last,
                first,
            )
        rows = np.searchsorted(self.ids, ids)
        newer = t >= self.last_seen[rows]
        self.last_seen[rows[newer]] = t
        self.last_position[rows[newer]] = positions[newer]
        unknown = np.isnan(self.first_position[rows, 0])
        self.first_position[rows[unknown]] = positions[unknown]

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """(n,) the row of each id, -1 for an id never seen."""
        return rows_of(self.ids, ids)

    def known(self, ids: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(age (n,), last positions (n, 2), first positions (n, 2)) of ``ids`` at time
        ``t``: inf and NaN rows for an id never seen."""
        rows = self.rows(ids)
        unknown = rows < 0
        age = np.where(unknown, np.inf, t - self.last_seen[rows])
        last = np.where(unknown[:, None], np.nan, self.last_position[rows])
        first = np.where(unknown[:, None], np.nan, self.first_position[rows])
        return np.maximum(age, 0.0), last, first


class LearnedExpectation:
    """Where an observer expects each particle it has heard of now, and how far it trusts
    that: the bench's adaptive arm (swarm bench coverage, docs/coverage.md) live and by
    particle id. From every sighting (its own batches, ``own``; the fused positions of the
    fleet in the sets, ``fleet``) it keeps the tracks (coverage.Tracks), learns the flow
    field (coverage.VelocityField, memory ``memory``) from the particles seen twice at most
    one world step apart, and carries every unseen particle's expected position along it
    at each of its own batches. The catch rate (coverage.CatchRate) is measured in its own
    field of view: of the particles expected inside it at a batch, the share it saw.

    The world step is the time between its first two batches: it is the track gap and the
    catch rate's bin width; the catch rate's bins span ``horizon`` (older ages share the
    last one). A fused position older than its last batch is carried along the field to
    that batch's time."""

    def __init__(
        self,
        grid: Grid,
        memory: float,
        horizon: float,
        period_x: float | None = None,
    ):
        self.grid, self.horizon, self.period_x = grid, horizon, period_x
        self.ids = np.zeros(0, dtype=np.int64)  # sorted
        self.tracks = coverage.seed_tracks(np.zeros((0, 2)))
        self.expected = np.zeros((0, 2))  # at time self.t; NaN: never known
        self.field = coverage.VelocityField.empty(grid, memory)
        self.catch: coverage.CatchRate | None = None  # from the second batch on
        self.step: float | None = None  # the world step (module doc)
        self.t: float | None = None  # the time of the last own batch

    def _sighting(
        self, ids: np.ndarray, positions: np.ndarray, t: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(positions (n, 2) by row, mask (n,) of the rows seen at ``t`` that are news: seen
        later than they were known), the rows grown for particles not heard of before."""
        ids = np.asarray(ids, dtype=np.int64)
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        finite = np.isfinite(positions).all(axis=1)
        ids, positions = ids[finite], positions[finite]
        new = np.setdiff1d(ids, self.ids)
        if new.size:
            merged, old = merge_ids(self.ids, new)
            n = len(merged)
            grown = coverage.Tracks(
                np.full((n, 2), np.nan), np.full(n, -np.inf), np.zeros(n, bool),
                np.full((n, 2), np.nan),
            )  # fmt: skip
            for name in ("position", "known_at", "seen", "velocity"):
                getattr(grown, name)[old] = getattr(self.tracks, name)
            expected = np.full((n, 2), np.nan)
            expected[old] = self.expected
            self.ids, self.tracks, self.expected = merged, grown, expected
        rows = np.searchsorted(self.ids, ids)
        at = np.full((len(self.ids), 2), np.nan)
        at[rows] = positions
        seen = np.zeros(len(self.ids), dtype=bool)
        seen[rows] = t > self.tracks.known_at[rows]
        return at, seen

    def _carried(self, points: np.ndarray, dt: float) -> np.ndarray:
        """``points`` carried ``dt`` along the learned field (NaN rows stay NaN)."""
        out = np.array(points, dtype=float)
        known = np.isfinite(out).all(axis=1)
        if dt > 0 and known.any():
            out[known] = self.field.advance(out[known], dt, self.grid.bounds, self.period_x)
        return out

    def own(
        self,
        ids: np.ndarray,
        positions: np.ndarray,
        t: float,
        centre: Point,
        motion: Motion,
    ) -> None:
        """The observer's own batch at ``t`` (its field of view of ``motion``'s size at
        ``centre``): the catch rate of what it expected there, then the field and the
        tracks with what it saw."""
        at, seen = self._sighting(ids, positions, t)
        dt = 0.0 if self.t is None else t - self.t
        if dt > 0 and self.step is None:
            self.step = dt
            self.catch = coverage.CatchRate.empty(dt, self.horizon)
        if dt > 0 and self.catch is not None:
            ahead = self._carried(self.expected, dt)
            hoped = coverage.inside(ahead, centre, motion, self.period_x)
            self.catch = self.catch.learn(t - self.tracks.known_at, hoped, seen)
        if dt > 0 and self.step is not None:
            self.field = self.field.learn(self.tracks, at, seen, t, dt, self.step, self.period_x)
        if dt > 0:
            self.expected = self._carried(self.expected, dt)  # with the new data
        self.expected[seen] = at[seen]
        self.tracks = coverage.observe(self.tracks, at, seen, t, self.step or 0.0, self.period_x)
        self.t = t if self.t is None else max(self.t, t)

    def fleet(self, ids: np.ndarray, positions: np.ndarray, t: float) -> None:
        """The fused positions of the fleet at ``t`` (NaN rows: nobody saw them): the field
        and the tracks with the news, their expected positions carried to the last batch."""
        at, seen = self._sighting(ids, positions, t)
        if not seen.any():
            return
        if self.step is not None:
            self.field = self.field.learn(self.tracks, at, seen, t, 0.0, self.step, self.period_x)
        lag = 0.0 if self.t is None else self.t - t
        self.expected[seen] = self._carried(at[seen], lag)
        self.tracks = coverage.observe(self.tracks, at, seen, t, self.step or 0.0, self.period_x)

    def expectation(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(expected positions (n, 2), trust (n,)) of ``ids`` at the last batch's time: NaN
        and trust 0 for a particle never known (it may be anywhere); else the catch rate at
        the time since it was last known (1 before the catch rate has data)."""
        rows = rows_of(self.ids, ids)
        known = rows >= 0
        where = np.full((len(rows), 2), np.nan)
        trust = np.zeros(len(rows))
        where[known] = self.expected[rows[known]]
        if known.any():
            t = self.t if self.t is not None else float(self.tracks.known_at[rows[known]].max())
            age = t - self.tracks.known_at[rows[known]]
            trust[known] = 1.0 if self.catch is None else self.catch.rate(age)
        return where, trust


@dataclass(frozen=True)
class AdaptiveSettings:
    """The policy of an adaptive observer (the flags; docs/coverage.md "Live observers")."""

    max_speed: float  # domain units per world time unit
    max_turn_rate: float  # rad per world time unit
    endurance: float = math.inf  # world time units aloft
    flies: str = "learned"  # one of POLICIES
    weights: NeedWeights = STALE_ONLY
    goal_weight: float = 1.0
    goal_radius: float = 0.2  # domain units
    policy: Policy = field(default_factory=Policy)
    grid: tuple[int, int] | None = None  # None: GRID_CELLS along the longer side
    claim_timeout: float = 3.0  # wall-clock s
    period_x: float | None = None

    def __post_init__(self) -> None:
        if self.flies not in POLICIES:
            raise ValueError(f"the policy must be one of {', '.join(POLICIES)}, got {self.flies!r}")
        for name in ("goal_weight", "claim_timeout", "goal_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        if not self.goal_radius > 0:
            raise ValueError(f"goal_radius must be positive, got {self.goal_radius!r}")
        for name in ("confidence", "stale", "boundary"):
            value = getattr(self.weights, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"the {name} weight must be a non-negative number, got {value}")
        for name, value in (
            ("stale_time", self.weights.stale_time),
            ("reach_time", self.policy.reach_time),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if self.grid is not None and min(self.grid) < 1:
            raise ValueError(f"the grid needs at least 1 x 1 cells, got {self.grid}")


def default_grid(bounds: coverage.Bounds) -> tuple[int, int]:
    """GRID_CELLS cells along the longer side of the domain, the other in proportion."""
    (x0, x1), (y0, y1) = bounds
    w, h = x1 - x0, y1 - y0
    if w >= h:
        return GRID_CELLS, max(4, round(GRID_CELLS * h / w))
    return max(4, round(GRID_CELLS * w / h)), GRID_CELLS


@dataclass
class _Sets:
    """What the observer keeps of the fusion's latest sets."""

    t: float
    ids: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray | None
    lag: float | None = None  # world time from t to the first batch after them (``need``)
    neighbours: np.ndarray | None = None  # coverage.neighbour_index of the known rows
    known: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))


class AdaptivePilot:
    """Flies one observer's field of view by the coverage policy (the module doc); the
    ``robots.observer.Observer`` it is given to asks it where to look (``fly``) and tells
    it what it saw (``saw``).

    ``take_sets``, ``take_claim`` and ``take_status`` feed it what came over zenoh (from
    the thread that senses); ``claim()`` is the claim to publish after a batch (None while
    landed). ``clock`` (monotonic seconds) judges the age of claims and statuses.
    """

    def __init__(
        self,
        observer_id: str,
        size: tuple[float, float],
        bounds: coverage.Bounds,
        adaptive: AdaptiveSettings,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.observer_id, self.bounds = observer_id, bounds
        self.adaptive, self.clock = adaptive, clock
        self.motion = Motion(
            width=size[0],
            height=size[1],
            max_speed=adaptive.max_speed,
            max_turn_rate=adaptive.max_turn_rate,
            endurance=adaptive.endurance,
        )
        self.grid = Grid(bounds, *(adaptive.grid or default_grid(bounds)))
        self.claims: dict[str, Heard] = {}
        self.statuses: dict[str, Heard] = {}
        self.left: Callable[[str], bool] = lambda _: False  # set by the link (presence)
        self.claim_seq = 0
        self.restart()

    def restart(self) -> None:
        """Back to the start (the world restarted): the static phase, a full battery."""
        self.memory = ParticleMemory()
        a = self.adaptive
        self.learned = LearnedExpectation(
            self.grid, a.weights.stale_time, CATCH_HORIZON * a.weights.stale_time, a.period_x
        )
        self.sets: _Sets | None = None
        self.state: ViewState | None = None  # None: the static phase
        self.centre: Point | None = None  # where the field of view is now
        self.target: Point | None = None
        self.flown = 0.0
        self.last_t: float | None = None
        self.landed_logged = False
        self.claimed: Claimed | None = None  # its last claim (give_way)

    # ------------------------------------------------------------------ inputs

    def take_sets(self, sets: schemas.CoherentSets) -> None:
        if sets.positions is not None:
            self.memory.saw(sets.ids, sets.positions, sets.t)
            self.learned.fleet(sets.ids, sets.positions, sets.t)
        previous = self.sets
        self.sets = _Sets(sets.t, sets.ids, sets.labels, sets.confidence)
        if previous is not None and np.array_equal(previous.ids, sets.ids):
            self.sets.neighbours, self.sets.known = previous.neighbours, previous.known

    def take_claim(self, claim: schemas.ObserverClaim) -> bool:
        """Keep ``claim``; False (ignored) if it is this observer's own."""
        if claim.observer == self.observer_id:
            return False
        before = self.claims.get(claim.observer)
        moved = False  # a first claim: nothing says it moved
        if before is not None and isinstance(before.message, schemas.ObserverClaim):
            same = before.message.seq == claim.seq  # the same claim heard again
            moved = before.moved if same else tuple(before.message.target) != tuple(claim.target)
        self.claims[claim.observer] = Heard(claim, self.clock(), moved)
        return True

    def take_status(self, status: schemas.MissionStatus) -> None:
        self.statuses[status.boat] = Heard(status, self.clock())

    # ------------------------------------------------------------------ flying

    @property
    def aloft(self) -> bool:
        return self.flown <= self.motion.endurance * (1 + 1e-9)

    def fly(self, t: float, static: FieldOfView) -> FieldOfView:
        """The field of view at world time ``t``: ``static`` (the observer's own, fixed or
        bouncing) until the first sets, then where the policy flew it since the last call;
        a rectangle of no area where it came down once landed. The battery drains either
        way."""
        dt = 0.0 if self.last_t is None else t - self.last_t
        self.last_t = t
        if dt > 0:
            if self.state is not None and self.target is not None and self.aloft:
                state = coverage.step_towards(
                    self.state, self.target, self.motion, dt, self.bounds, self.adaptive.period_x
                )
                self.state = ViewState(state.x, state.y, state.heading)  # the battery is ours
            self.flown += dt
        if self.state is None and self.aloft:
            xmin, xmax, ymin, ymax = static
            self.centre = ((xmin + xmax) / 2, (ymin + ymax) / 2)
        elif self.state is not None:
            self.centre = self.state.centre
        assert self.centre is not None
        if not self.aloft:
            if not self.landed_logged:
                log.info(
                    "observer %s: endurance of %g time units spent at t=%g, landed: it sees "
                    "nothing from now on",
                    self.observer_id,
                    self.motion.endurance,
                    t,
                )
                self.landed_logged = True
            x, y = self.centre
            return (x, x, y, y)
        if self.state is None:
            return static
        return coverage.rectangle(self.state.centre, self.motion)

    def saw(self, batch: schemas.ObservationBatch) -> None:
        """What the observer saw at ``batch.t``; then the next target is chosen."""
        if not self.aloft:
            return
        self.memory.saw(batch.ids, batch.positions, batch.t)
        assert self.centre is not None  # fly() came first
        self.learned.own(batch.ids, batch.positions, batch.t, self.centre, self.motion)
        scores = self.need(batch.t)
        if scores is None:
            return
        if self.state is None:  # the first sets: from here on the policy flies it
            assert self.centre is not None
            self.state = ViewState(*self.centre)
            log.info(
                "observer %s: sets received, flying adaptively from (%.3g, %.3g)",
                self.observer_id,
                *self.centre,
            )
        if not np.any(scores > 0):  # nothing is needed anywhere: hold where it is
            self.target = self.state.centre
            return
        self.target = coverage.choose_target(
            self.state,
            scores,
            self.grid,
            self.motion,
            self.peer_claims(),
            self.adaptive.policy,
            self.adaptive.period_x,
        )

    def need(self, t: float) -> np.ndarray | None:
        """(nx, ny) the window scores of the need at ``t`` (None before the first sets)."""
        sets = self.sets
        if sets is None:
            return None
        a = self.adaptive
        # The ages on the fleet's clock: what the others saw comes only with the sets, a
        # world step or more after they saw it, so at t their views would look staler than
        # its own and draw it there (docs/coverage.md, "Live observers"). So the ages are
        # taken as of t less the sets' lag (how old they were at the first batch after
        # them); its own sightings since count as age 0.
        if sets.lag is None:
            sets.lag = max(0.0, t - sets.t)
        age, last, first = self.memory.known(sets.ids, t - sets.lag)
        boundary = self.boundary(sets, first) if a.weights.boundary > 0 else None
        need = coverage.particle_need(sets.confidence, age, boundary, a.weights)
        goals = live_goals(self.statuses, self.clock(), a.claim_timeout)
        wanted = a.goal_weight > 0 and len(goals) > 0
        if a.flies == "first":  # every need at the last-seen positions, fully trusted
            if wanted:
                need = need + a.goal_weight * goal_proximity(last, goals, a.goal_radius, a.period_x)
            needs = coverage.need_map(last, need, self.grid, a.period_x)
        else:  # where the learned field expects them, as far as the catch rate trusts it
            where, trust = self.learned.expectation(sets.ids)
            needs = coverage.trusted_need_map(where, need, trust, self.grid, a.period_x)
            if wanted:  # the goal's need: at the particles expected near a goal
                near = a.goal_weight * goal_proximity(where, goals, a.goal_radius, a.period_x)
                needs = needs + coverage.need_map(where, near, self.grid, a.period_x)
        return coverage.window_scores(needs, self.grid, self.motion, a.period_x)

    def boundary(self, sets: _Sets, first: np.ndarray) -> np.ndarray:
        """(n,) the set-boundary fraction of the sets' particles, among their 8 nearest
        neighbours at the first position the observer knew for each (0 for the unknown);
        the index is rebuilt when more of them become known."""
        known = np.flatnonzero(np.isfinite(first).all(axis=1))
        if sets.neighbours is None or len(known) > len(sets.known):
            sets.known = known
            sets.neighbours = coverage.neighbour_index(first[known])
        boundary = np.zeros(len(sets.ids))
        if len(sets.known):
            boundary[sets.known] = coverage.boundary_fraction(
                sets.labels[sets.known], sets.neighbours
            )
        return boundary

    def peer_claims(self) -> np.ndarray:
        """(m, 2) the targets of the others' claims that count now and that it gives way to
        (``give_way``)."""
        peers = live_claims(self.claims, self.clock(), self.adaptive.claim_timeout, self.left)
        return give_way(self.claimed, self.observer_id, peers, self.motion, self.adaptive.period_x)

    def claim(self, stamp: float | None = None) -> schemas.ObserverClaim | None:
        """Where it is going to look (where it is, in the static phase); None while landed
        or before the first truth."""
        if not self.aloft or self.centre is None or self.last_t is None:
            return None
        target = self.target if self.target is not None else self.centre
        claim = schemas.ObserverClaim(
            observer=self.observer_id,
            seq=self.claim_seq,
            t=self.last_t,
            stamp=time.time() if stamp is None else stamp,
            target=target,
            rectangle=coverage.rectangle(target, self.motion),
        )
        self.claim_seq += 1
        moved = self.claimed is not None and self.claimed.target != target
        self.claimed = Claimed(target, moved)
        return claim


# --------------------------------------------------------------------------------------
# The zenoh side.


class LatestByKey:
    """A mailbox for a zenoh callback: the newest payload per key, taken all at once."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._payloads: dict[str, bytes] = {}

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            self._payloads[key] = payload

    def take(self) -> dict[str, bytes]:
        with self._lock:
            out, self._payloads = self._payloads, {}
            return out


class AdaptiveLink:
    """robots.observer.serve's extras for an AdaptivePilot: subscribes to the sets, the claims
    and the mission statuses and watches the observers' presence (``attach``), feeds what
    came to the observer before each truth (``before``), publishes its claim after each
    batch (``after``). A malformed message is counted and logged, never fatal."""

    def __init__(self, observer: AdaptivePilot):
        from swarm.wire.mailbox import LatestPayload

        self.observer = observer
        self.sets = LatestPayload()
        self.claims = LatestByKey()
        self.statuses = LatestByKey()
        self.rejections = RejectCounter(log, "rejected message")
        self.heard: dict[str, int] = {}  # claims taken, by peer
        self.published = 0
        self._publisher: zenoh.Publisher | None = None
        self._watcher: PresenceWatcher | None = None

    def attach(self, session: zenoh.Session) -> Callable[[], None]:
        from swarm.wire.presence import PresenceWatcher, Process

        def mailbox_for(box: LatestByKey) -> Callable[[zenoh.Sample], None]:
            def on_sample(sample: zenoh.Sample) -> None:
                try:
                    box.put(str(sample.key_expr), sample.payload.to_bytes())
                except Exception:  # never let a callback raise into zenoh
                    log.exception("callback failed")

            return on_sample

        def on_sets(sample: zenoh.Sample) -> None:
            try:
                self.sets.put(sample.payload.to_bytes())
            except Exception:
                log.exception("sets callback failed")

        oid = self.observer.observer_id
        self._watcher = watcher = PresenceWatcher(session, role="observer")

        def left(observer: str) -> bool:
            process = Process("observer", observer)
            return watcher.changed_at(process) is not None and not watcher.is_live(process)

        self.observer.left = left
        declared = [
            session.declare_subscriber(keys.FUSION_SETS_KEY, on_sets),
            session.declare_subscriber(keys.ALL_OBSERVER_CLAIMS, mailbox_for(self.claims)),
            session.declare_subscriber(keys.ALL_MISSION_STATUS, mailbox_for(self.statuses)),
        ]
        self._publisher = session.declare_publisher(
            keys.observer_claim_key(oid), encoding=schemas.ENCODING
        )
        log.info(
            "observer %s adaptive: field of view %.3g x %.3g, speed %g, turn rate %g rad, "
            "endurance %g (per world time unit), claims on %s",
            oid,
            self.observer.motion.width,
            self.observer.motion.height,
            self.observer.motion.max_speed,
            self.observer.motion.max_turn_rate,
            self.observer.motion.endurance,
            keys.observer_claim_key(oid),
        )

        def detach() -> None:
            for subscriber in declared:
                subscriber.undeclare()
            if self._publisher is not None:
                self._publisher.undeclare()
            watcher.close()
            log.info(
                "observer %s adaptive: %d claims published, claims heard %s, rejected %s",
                oid,
                self.published,
                dict(sorted(self.heard.items())),
                self.rejections.counts,
            )

        return detach

    def before(self) -> None:
        payload = self.sets.take(0.0)
        if payload is not None:
            try:
                self.observer.take_sets(schemas.CoherentSets.from_bytes(payload))
            except schemas.SchemaError as exc:
                self.rejections.reject("malformed_sets", exc)
        for key, payload in self.claims.take().items():
            try:
                sender = keys.observer_from_claim_key(key)
                claim = schemas.ObserverClaim.from_bytes(payload)
            except (keys.KeyExprError, schemas.SchemaError) as exc:
                self.rejections.reject("malformed_claim", f"on {key}: {exc}")
                continue
            if claim.observer != sender:
                self.rejections.reject(
                    "malformed_claim", f"on {key}: claim of observer {claim.observer!r}"
                )
                continue
            if self.observer.take_claim(claim) and sender not in self.heard:
                log.info("observer %s: first claim from observer %s", self.oid, sender)
            if sender != self.oid:
                self.heard[sender] = self.heard.get(sender, 0) + 1
        for key, payload in self.statuses.take().items():
            try:
                status = schemas.MissionStatus.from_bytes(payload)
            except schemas.SchemaError as exc:
                self.rejections.reject("malformed_status", f"on {key}: {exc}")
                continue
            self.observer.take_status(status)

    @property
    def oid(self) -> str:
        return self.observer.observer_id

    def after(self, batch: schemas.ObservationBatch) -> None:
        claim = self.observer.claim()
        if claim is not None and self._publisher is not None:
            self._publisher.put(claim.to_bytes())
            self.published += 1


# --------------------------------------------------------------------------------------
# The flags (robots.observer adds them and calls ``settings_from_args``).


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = AdaptiveSettings(max_speed=1.0, max_turn_rate=1.0)
    group = parser.add_argument_group(
        "adaptive coverage (--adaptive; docs/coverage.md); speeds and times in domain units "
        "and world time units"
    )
    group.add_argument(
        "--adaptive",
        action="store_true",
        help="fly the field of view (of --fov's size, from its centre) to where the fusion's "
        "estimate needs data once its first sets arrive; needs --flow or --domain",
    )
    group.add_argument(
        "--max-speed",
        type=float,
        default=0.5,
        metavar="UNITS_PER_TIME",
        help="top speed of the field of view's centre (default: 0.5)",
    )
    group.add_argument(
        "--max-turn-rate",
        type=float,
        default=math.pi,
        metavar="RAD_PER_TIME",
        help=f"fastest turn of its heading (default: {math.pi:.4g}, pi)",
    )
    group.add_argument(
        "--endurance",
        type=float,
        default=None,
        metavar="TIME",
        help="battery: world time aloft from its first truth, after which it lands and sees "
        "nothing (default: unlimited)",
    )
    group.add_argument(
        "--policy",
        choices=POLICIES,
        default=d.flies,
        help="where each particle's need goes: learned (as swarm bench coverage's adaptive "
        "arm: where a flow field learned from what this observer and the fleet saw carries "
        "it, in proportion to the catch rate measured in its field of view) or first (the "
        f"first policy: where it was last seen) (default: {d.flies})",
    )
    group.add_argument(
        "--weights",
        type=float,
        nargs=4,
        default=None,
        metavar=("CONFIDENCE", "STALE", "BOUNDARY", "GOAL"),
        help="weights of the four needs: low confidence, unseen for long, set boundary, near "
        "a boat's goal (default: 0 1 0 1 with --policy learned, 1 1 1 1 with first)",
    )
    group.add_argument(
        "--stale-time",
        type=float,
        default=d.weights.stale_time,
        metavar="TIME",
        help=f"world time over which an unseen particle goes stale (default: "
        f"{d.weights.stale_time:g})",
    )
    group.add_argument(
        "--reach-time",
        type=float,
        default=d.policy.reach_time,
        metavar="TIME",
        help=f"travel time that halves a target's score (default: {d.policy.reach_time:g})",
    )
    group.add_argument(
        "--goal-radius",
        type=float,
        default=d.goal_radius,
        metavar="UNITS",
        help=f"a boat's goal region: full need within it, none beyond twice it "
        f"(default: {d.goal_radius:g}, the planner's --radius)",
    )
    group.add_argument(
        "--grid",
        type=int,
        nargs=2,
        default=None,
        metavar=("NX", "NY"),
        help=f"candidate centres (default: {GRID_CELLS} along the domain's longer side)",
    )
    group.add_argument(
        "--claim-timeout",
        type=float,
        default=d.claim_timeout,
        metavar="SECONDS",
        help=f"wall time after which a peer's claim or a mission's goal not heard again "
        f"stops counting (default: {d.claim_timeout:g})",
    )


def stray_flags(args: argparse.Namespace) -> list[str]:
    """The adaptive flags given a value other than their default without --adaptive (a
    mistake: they would do nothing)."""
    parser = argparse.ArgumentParser(add_help=False)
    add_arguments(parser)
    defaults = vars(parser.parse_args([]))
    return [
        "--" + dest.replace("_", "-")
        for dest, default in defaults.items()
        if dest != "adaptive" and getattr(args, dest) != default
    ]


def settings_from_args(args: argparse.Namespace, period_x: float | None) -> AdaptiveSettings:
    """The AdaptiveSettings the flags ask for; ValueError naming the flag."""
    weights = args.weights
    if weights is None:  # the policy's own needs, and the goal's 1
        needs = STALE_ONLY if args.policy == "learned" else FIRST_NEEDS
        weights = (needs.confidence, needs.stale, needs.boundary, 1.0)
    confidence, stale, boundary, goal = weights
    positive = [
        ("--max-speed", args.max_speed),
        ("--max-turn-rate", args.max_turn_rate),
        ("--stale-time", args.stale_time),
        ("--reach-time", args.reach_time),
        ("--goal-radius", args.goal_radius),
    ]
    if args.endurance is not None:
        positive.append(("--endurance", args.endurance))
    for flag, value in positive:
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag} must be a positive number, got {value}")
    for flag, value in (("--weights", min(weights)), ("--claim-timeout", args.claim_timeout)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{flag} must be non-negative numbers, got {value}")
    if args.grid is not None and min(args.grid) < 1:
        raise ValueError(f"--grid needs at least 1 x 1 cells, got {args.grid}")
    endurance = math.inf if args.endurance is None else args.endurance
    return AdaptiveSettings(
        max_speed=args.max_speed,
        max_turn_rate=args.max_turn_rate,
        endurance=endurance,
        flies=args.policy,
        weights=NeedWeights(confidence, stale, boundary, args.stale_time),
        goal_weight=goal,
        goal_radius=args.goal_radius,
        policy=Policy(reach_time=args.reach_time),
        grid=None if args.grid is None else (args.grid[0], args.grid[1]),
        claim_timeout=args.claim_timeout,
        period_x=period_x,
    )
