"""Adaptive coverage: aerial observers that move their field of view to where the estimate
needs data.

Pure numpy, no zenoh: the motion model of a field of view, the need map, the coordination
by claims and the policy that picks a target are functions of arrays, so they are tested
alone and shared by ``swarm bench coverage`` and a live observer.

Motion (``Motion``): the field of view is a rectangle of fixed size (``width`` x ``height``
in domain units) whose centre flies like a fixed-wing aircraft: its heading turns at most
``max_turn_rate`` rad per time unit and it moves along its heading at most ``max_speed``
domain units per time unit (slower while still turning towards the target: the speed is
scaled by the cosine of the heading error, never backwards). The centre stays where the
whole rectangle is inside the domain along an axis that does not wrap, and wraps along a
periodic one (the Bickley jet's x). Battery: an observer is aloft for ``endurance`` time
units of flight; after that it sees nothing and does not move (``aloft``).

Need (``particle_need``): each tracked particle needs data in proportion to

    w_confidence (1 - confidence) + w_stale (1 - exp(-age / stale_time)) + w_boundary b

with ``confidence`` the estimator's per-particle membership confidence (estimator
.confidence; 0 before the first estimate), ``age`` the time since the particle was last
seen (infinite if never: 1 - exp(-inf) = 1) and ``b`` the fraction of its nearest
neighbours at the reference time that carry another set's label (a set boundary). The
defaults weigh all three 1 (the first policy); the policy ``swarm bench coverage`` measures
as its adaptive arm weighs staleness only (``w_confidence = w_boundary = 0``,
docs/coverage.md says why).

Where the need goes (``need_map``, ``trusted_need_map``): at the cell where each particle
is expected now. The first policy put it where the particle was last seen (``Tracks``); the
observers can do better from what they see alone, with no flow model given:

- ``VelocityField``: a flow field learned from the observed tracks (the velocity of every
  particle seen on two snapshots in a row, averaged per grid cell with an exponential
  memory), along which every unseen particle's expected position is carried (``advance``);
- ``ReckoningGain`` and ``predicted_positions``: dead reckoning along each particle's own
  last measured velocity, with a gain per age learned from re-sightings (an ablation);
- ``CatchRate``: how far a prediction is trusted, measured by the observers: of the
  particles expected inside a field of view, the share that was seen there, per age of the
  prediction. ``trusted_need_map`` puts that share of a particle's need at its expected
  position and spreads the rest over the domain (it may be anywhere).

Coordination (``claim_overlap``, ``choose_target``): every observer shares the centre it
is flying to (its claim); a candidate centre whose rectangle overlaps another observer's
claimed rectangle by a fraction f of its area has its score multiplied by 1 - penalty f, so
two observers do not go to look at the same place. Claims are plain arrays here; over zenoh
they would travel on one key per observer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.spatial import cKDTree

from robots.flows import Bounds

Point = tuple[float, float]


@dataclass(frozen=True)
class Motion:
    """Size and limits of one field of view (see the module doc)."""

    width: float  # domain units
    height: float  # domain units
    max_speed: float  # domain units per time unit
    max_turn_rate: float  # rad per time unit
    endurance: float = math.inf  # time units aloft

    def __post_init__(self) -> None:
        for name in ("width", "height", "max_speed", "max_turn_rate", "endurance"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0 and not math.isnan(value)):
                raise ValueError(f"{name} must be a positive number, got {value!r}")

    @property
    def area(self) -> float:
        return self.width * self.height


@dataclass(frozen=True)
class ViewState:
    """Where a field of view is: its centre, heading (rad, 0 along +x) and time aloft."""

    x: float
    y: float
    heading: float = 0.0
    flown: float = 0.0

    @property
    def centre(self) -> Point:
        return (self.x, self.y)


def aloft(state: ViewState, motion: Motion) -> bool:
    """Whether the battery still flies the observer: time aloft at most the endurance (to
    rounding: an observer whose endurance is the horizon sees the last snapshot)."""
    return state.flown <= motion.endurance * (1 + 1e-9)


def centre_range(bounds: Bounds, motion: Motion) -> tuple[Point, Point]:
    """((xlo, xhi), (ylo, yhi)) where the centre may be along each axis so the rectangle
    stays inside the domain (the middle of the domain if the rectangle is wider)."""
    out = []
    for (lo, hi), half in zip(bounds, (motion.width / 2, motion.height / 2), strict=True):
        if hi - lo <= 2 * half:
            mid = (lo + hi) / 2
            out.append((mid, mid))
        else:
            out.append((lo + half, hi - half))
    return (out[0], out[1])


def displacement(a: Point, b: Point, period_x: float | None) -> tuple[float, float]:
    """b - a, the shortest way round along a periodic x."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    if period_x is not None:
        dx = (dx + period_x / 2) % period_x - period_x / 2
    return dx, dy


def step_towards(
    state: ViewState,
    target: Point,
    motion: Motion,
    dt: float,
    bounds: Bounds,
    period_x: float | None = None,
) -> ViewState:
    """The state ``dt`` time units later, flying towards ``target`` within the limits.

    The heading turns by at most ``max_turn_rate dt`` towards the target; the centre then
    moves along the new heading by min(max_speed dt, distance) times the cosine of the
    remaining heading error (0 if it points away). Out of battery: unchanged."""
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    if not aloft(state, motion):
        return state
    dx, dy = displacement(state.centre, target, period_x)
    distance = math.hypot(dx, dy)
    heading = state.heading
    if distance > 0:
        error = (math.atan2(dy, dx) - heading + math.pi) % (2 * math.pi) - math.pi
        turn = max(-motion.max_turn_rate * dt, min(motion.max_turn_rate * dt, error))
        heading = (heading + turn + math.pi) % (2 * math.pi) - math.pi
        advance = min(motion.max_speed * dt, distance) * max(0.0, math.cos(error - turn))
    else:
        advance = 0.0
    x = state.x + advance * math.cos(heading)
    y = state.y + advance * math.sin(heading)
    (xlo, xhi), (ylo, yhi) = centre_range(bounds, motion)
    if period_x is not None:
        x = bounds[0][0] + (x - bounds[0][0]) % period_x
    else:
        x = min(max(x, xlo), xhi)
    y = min(max(y, ylo), yhi)
    return ViewState(x, y, heading, state.flown + dt)


def rectangle(centre: Point, motion: Motion) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of the field of view centred at ``centre`` (xmin may lie
    outside a periodic domain: ``inside`` wraps)."""
    x, y = centre
    return (
        x - motion.width / 2,
        x + motion.width / 2,
        y - motion.height / 2,
        y + motion.height / 2,
    )


def inside(
    positions: np.ndarray, centre: Point, motion: Motion, period_x: float | None = None
) -> np.ndarray:
    """Mask (n,) of the positions (n, 2) inside the field of view centred at ``centre``,
    edges included; NaN positions are outside."""
    positions = np.asarray(positions, dtype=float)
    dx = positions[:, 0] - centre[0]
    if period_x is not None:
        dx = (dx + period_x / 2) % period_x - period_x / 2
    dy = positions[:, 1] - centre[1]
    with np.errstate(invalid="ignore"):
        return (np.abs(dx) <= motion.width / 2) & (np.abs(dy) <= motion.height / 2)


def neighbour_index(reference: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """(n, k) the indices of each particle's k nearest other particles at the reference
    time (k = min(neighbours, n - 1)): computed once, used by ``boundary_fraction``."""
    reference = np.asarray(reference, dtype=float)
    k = min(neighbours + 1, len(reference))
    if k < 2:
        return np.zeros((len(reference), 0), dtype=np.intp)
    _, index = cKDTree(reference).query(reference, k=k)
    return np.asarray(index[:, 1:], dtype=np.intp)


def boundary_fraction(labels: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(n,) fraction of each particle's neighbours (``neighbour_index``) whose label
    differs from its own: 0 deep inside a set, about 0.5 on a boundary between two."""
    labels = np.asarray(labels)
    if index.shape[1] == 0:
        return np.zeros(len(labels))
    return (labels[index] != labels[:, None]).mean(axis=1)


@dataclass(frozen=True)
class NeedWeights:
    """The weights of the three needs and the time over which a particle goes stale."""

    confidence: float = 1.0
    stale: float = 1.0
    boundary: float = 1.0
    stale_time: float = 2.0  # time units


def particle_need(
    confidence: np.ndarray | None,
    age: np.ndarray,
    boundary: np.ndarray | None,
    weights: NeedWeights = NeedWeights(),
) -> np.ndarray:
    """(n,) need of every particle (module doc). ``confidence`` None: no estimate yet (0);
    ``age`` in time units, inf for never seen; ``boundary`` None: no labels yet (0)."""
    age = np.asarray(age, dtype=float)
    if np.any(age < 0) or np.any(np.isnan(age)):
        raise ValueError("age must be >= 0 (inf for never seen)")
    need = weights.stale * -np.expm1(-age / weights.stale_time)
    if confidence is not None:
        need = need + weights.confidence * (1.0 - np.clip(np.asarray(confidence, float), 0, 1))
    if boundary is not None:
        need = need + weights.boundary * np.asarray(boundary, dtype=float)
    return need


@dataclass(frozen=True)
class Grid:
    """Candidate centres: the cell centres of an nx x ny grid over the domain."""

    bounds: Bounds
    nx: int
    ny: int

    @property
    def cell(self) -> tuple[float, float]:
        (x0, x1), (y0, y1) = self.bounds
        return ((x1 - x0) / self.nx, (y1 - y0) / self.ny)

    def centres(self) -> np.ndarray:
        """(nx, ny, 2) cell centres."""
        (x0, _), (y0, _) = self.bounds
        hx, hy = self.cell
        gx, gy = np.meshgrid(
            x0 + (np.arange(self.nx) + 0.5) * hx,
            y0 + (np.arange(self.ny) + 0.5) * hy,
            indexing="ij",
        )
        return np.stack([gx, gy], axis=-1)


def need_map(
    positions: np.ndarray, need: np.ndarray, grid: Grid, period_x: float | None = None
) -> np.ndarray:
    """(nx, ny) need summed per cell at the particles' last known ``positions`` (rows with
    NaN are dropped; positions outside the domain go to the nearest cell, wrapped along a
    periodic x)."""
    positions = np.asarray(positions, dtype=float)
    keep = np.isfinite(positions).all(axis=1)
    (x0, _), (y0, _) = grid.bounds
    hx, hy = grid.cell
    ix = np.floor((positions[keep, 0] - x0) / hx).astype(np.int64)
    ix = ix % grid.nx if period_x is not None else np.clip(ix, 0, grid.nx - 1)
    iy = np.clip(np.floor((positions[keep, 1] - y0) / hy).astype(np.int64), 0, grid.ny - 1)
    return np.bincount(
        ix * grid.ny + iy, weights=np.asarray(need, float)[keep], minlength=grid.nx * grid.ny
    ).reshape(grid.nx, grid.ny)


def window_scores(
    needs: np.ndarray, grid: Grid, motion: Motion, period_x: float | None = None
) -> np.ndarray:
    """(nx, ny) the need inside a field of view centred on every cell (a box sum of the
    need map over the cells the rectangle covers; wrapped along a periodic x)."""
    hx, hy = grid.cell
    size = (max(1, round(motion.width / hx)) | 1, max(1, round(motion.height / hy)) | 1)
    modes = ("wrap" if period_x is not None else "constant", "constant")
    return uniform_filter(needs, size=size, mode=modes) * (size[0] * size[1])


def claim_overlap(
    candidates: np.ndarray, claims: np.ndarray, motion: Motion, period_x: float | None = None
) -> np.ndarray:
    """(...,) the largest fraction of a candidate rectangle's area (centres (..., 2))
    covered by the rectangle of any claimed centre (claims (m, 2)); 0 with no claims.
    All rectangles have the size of ``motion``."""
    candidates = np.asarray(candidates, dtype=float)
    claims = np.asarray(claims, dtype=float).reshape(-1, 2)
    overlap = np.zeros(candidates.shape[:-1])
    for cx, cy in claims:
        dx = candidates[..., 0] - cx
        if period_x is not None:
            dx = (dx + period_x / 2) % period_x - period_x / 2
        dy = candidates[..., 1] - cy
        share = np.clip(1 - np.abs(dx) / motion.width, 0, 1) * np.clip(
            1 - np.abs(dy) / motion.height, 0, 1
        )
        overlap = np.maximum(overlap, share)
    return overlap


@dataclass(frozen=True)
class Policy:
    """How a target is chosen: ``penalty`` on claimed overlap, and the travel time
    ``reach_time`` (time units) at which a target's score is halved (near targets first)."""

    penalty: float = 1.0
    reach_time: float = 2.0


def choose_target(
    state: ViewState,
    scores: np.ndarray,
    grid: Grid,
    motion: Motion,
    claims: np.ndarray,
    policy: Policy = Policy(),
    period_x: float | None = None,
) -> Point:
    """The candidate centre of highest score (1 - penalty overlap) / (1 + travel /
    reach_time), travel = distance / max_speed; ties go to the first cell. Candidates are
    the grid's cell centres moved into the centre range of the domain."""
    centres = grid.centres()
    (xlo, xhi), (ylo, yhi) = centre_range(grid.bounds, motion)
    if period_x is None:
        centres[..., 0] = np.clip(centres[..., 0], xlo, xhi)
    centres[..., 1] = np.clip(centres[..., 1], ylo, yhi)
    dx = centres[..., 0] - state.x
    if period_x is not None:
        dx = (dx + period_x / 2) % period_x - period_x / 2
    travel = np.hypot(dx, centres[..., 1] - state.y) / motion.max_speed
    value = scores * (1 - policy.penalty * claim_overlap(centres, claims, motion, period_x))
    value = value / (1 + travel / policy.reach_time)
    i, j = np.unravel_index(int(np.argmax(value)), value.shape)
    return (float(centres[i, j, 0]), float(centres[i, j, 1]))


def wrapped_difference(a: np.ndarray, b: np.ndarray, period_x: float | None = None) -> np.ndarray:
    """(..., 2) b - a, the shortest way round along a periodic x (``displacement`` for
    arrays)."""
    out = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    if period_x is not None:
        out[..., 0] = (out[..., 0] + period_x / 2) % period_x - period_x / 2
    return out


def into_domain(positions: np.ndarray, bounds: Bounds, period_x: float | None = None) -> np.ndarray:
    """(..., 2) copy of ``positions`` with a periodic x wrapped into [xmin, xmin + period)
    and every other coordinate clipped into the domain (its walls are streamlines: a
    predicted particle stops at a wall rather than leaving the domain)."""
    out = np.array(positions, dtype=float)
    (x0, x1), (y0, y1) = bounds
    if period_x is not None:
        out[..., 0] = x0 + np.mod(out[..., 0] - x0, period_x)
        out[..., 0][out[..., 0] >= x0 + period_x] = x0  # np.mod can round up to the period
    else:
        out[..., 0] = np.clip(out[..., 0], x0, x1)
    out[..., 1] = np.clip(out[..., 1], y0, y1)
    return out


@dataclass(frozen=True)
class Tracks:
    """What the observers know of every particle: where it was last known to be (seeded or
    seen) and when, whether an observer has ever seen it, and its velocity at its last
    sighting (NaN unless it was also seen at the sighting just before: a velocity is measured
    only along a track, two sightings at most ``track_gap`` apart)."""

    position: np.ndarray  # (n, 2) domain units
    known_at: np.ndarray  # (n,) time units
    seen: np.ndarray  # (n,) bool
    velocity: np.ndarray  # (n, 2) domain units per time unit; NaN: none measured

    def age(self, t: float) -> np.ndarray:
        """(n,) time since each particle was last seen; inf if never (a seeded position
        is known, but it is no sighting: the need's staleness counts from the first)."""
        return np.where(self.seen, t - self.known_at, np.inf)


def seed_tracks(positions: np.ndarray, t: float = 0.0) -> Tracks:
    """Tracks of particles whose positions at time ``t`` are known (the seeding), none seen
    and no velocity yet."""
    positions = np.array(positions, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 2 or not np.isfinite(positions).all():
        raise ValueError(f"seed positions must be finite (n, 2), got shape {positions.shape}")
    n = len(positions)
    return Tracks(positions, np.full(n, float(t)), np.zeros(n, dtype=bool), np.full((n, 2), np.nan))


def observe(
    tracks: Tracks,
    positions: np.ndarray,
    seen: np.ndarray,
    t: float,
    track_gap: float,
    period_x: float | None = None,
) -> Tracks:
    """The tracks after a snapshot at time ``t`` in which the particles ``seen`` (mask (n,))
    were at ``positions`` (n, 2; rows of the others are ignored). A seen particle whose
    previous known position is at most ``track_gap`` old (the seeding counts: it is exact)
    gets the velocity between the two; any other seen particle has none until it is seen
    again at the next snapshot."""
    seen = np.asarray(seen, dtype=bool)
    gap = t - tracks.known_at
    if np.any(gap[seen] <= 0):
        raise ValueError(f"a sighting at t = {t} is not after the last one")
    position, velocity = tracks.position.copy(), tracks.velocity.copy()
    new = np.asarray(positions, dtype=float)[seen]
    tracked = gap[seen] <= track_gap * (1 + 1e-9)
    step = wrapped_difference(position[seen], new, period_x) / gap[seen][:, None]
    velocity[seen] = np.where(tracked[:, None], step, np.nan)
    position[seen] = new
    known_at = tracks.known_at.copy()
    known_at[seen] = t
    return Tracks(position, known_at, tracks.seen | seen, velocity)


def _age_bins(bin_width: float, horizon: float) -> int:
    """How many bins of ``bin_width`` cover the ages 0..horizon (the last also holds every
    older age)."""
    if not (bin_width > 0 and horizon > 0):
        raise ValueError(f"bin_width and horizon must be positive, got {bin_width!r}, {horizon!r}")
    return math.ceil(horizon / bin_width) + 1


def _age_bin(age: np.ndarray, bin_width: float, bins: int) -> np.ndarray:
    """The bin of each age: the nearest multiple of ``bin_width``, the last for older."""
    return np.floor(np.minimum(np.asarray(age) / bin_width, bins - 1) + 0.5).astype(np.intp)


def _per_age(
    age: np.ndarray, bin_width: float, used: np.ndarray, values: np.ndarray, at_zero: float
) -> np.ndarray:
    """A curve over age from the ``values`` of the ``used`` bins: ``at_zero`` at age 0,
    linear between bins, held past the last one (and for an infinite age)."""
    ages = np.concatenate([[0.0], used * bin_width])
    curve = np.concatenate([[at_zero], values])
    return np.interp(np.where(np.isfinite(age), age, ages[-1]), ages, curve)


@dataclass(frozen=True)
class ReckoningGain:
    """How far a particle moves along its last measured velocity, learned from the
    observers' own re-sightings (no flow model).

    A particle last seen at age 0 with velocity v and seen again ``age`` later, having
    moved D, is one sample of the regression D ~ g(age) v (along a periodic axis D winds
    round as often as takes it nearest to where v, held, would have carried the particle).
    Per age bin (``bin_width`` wide, the last bin also holds every older age) the
    least-squares gain is g = sum(D . v) / sum(|v|^2): g(age) = age if velocities hold (a
    jet's core), less if they turn (a gyre), negative if particles come back. A bin is used
    once it holds ``min_pairs`` samples; between used bins g is interpolated linearly from
    g(0) = 0, and past the last used bin it is held (no extrapolation: a prediction older
    than anything measured moves no further)."""

    bin_width: float  # time units
    sum_dv: np.ndarray  # (bins,) sum of D . v
    sum_vv: np.ndarray  # (bins,) sum of |v|^2
    count: np.ndarray  # (bins,) samples
    min_pairs: int = 20

    @classmethod
    def empty(cls, bin_width: float, horizon: float, min_pairs: int = 20) -> ReckoningGain:
        bins = _age_bins(bin_width, horizon)
        return cls(bin_width, np.zeros(bins), np.zeros(bins), np.zeros(bins, np.int64), min_pairs)

    def learn(
        self, tracks: Tracks, positions: np.ndarray, seen: np.ndarray, t: float,
        period_x: float | None = None,
    ) -> ReckoningGain:  # fmt: skip
        """The gain with the samples of one snapshot added: every particle ``seen`` now
        that had a velocity at its last sighting (``tracks`` from before the snapshot)."""
        use = np.asarray(seen, dtype=bool) & np.isfinite(tracks.velocity).all(axis=1)
        if not use.any():
            return self
        v = tracks.velocity[use]
        age = t - tracks.known_at[use]
        # Along a periodic axis the winding is ambiguous: take the one nearest to where the
        # velocity, held, would have carried the particle.
        held = tracks.position[use] + age[:, None] * v
        moved = age[:, None] * v + wrapped_difference(held, np.asarray(positions)[use], period_x)
        size = len(self.count)
        index = _age_bin(age, self.bin_width, size)
        return replace(
            self,
            sum_dv=self.sum_dv + np.bincount(index, (moved * v).sum(axis=1), size),
            sum_vv=self.sum_vv + np.bincount(index, (v * v).sum(axis=1), size),
            count=self.count + np.bincount(index, minlength=size),
        )

    def gain(self, age: np.ndarray) -> np.ndarray:
        """g(age) (time units; the module of D ~ g v), 0 at age 0 and with no data."""
        age = np.asarray(age, dtype=float)
        used = np.flatnonzero((self.count >= self.min_pairs) & (self.sum_vv > 0))
        if used.size == 0:
            return np.zeros_like(age)
        return _per_age(age, self.bin_width, used, self.sum_dv[used] / self.sum_vv[used], 0.0)


@dataclass(frozen=True)
class CatchRate:
    """How far a prediction can be trusted, measured by the observers: of the particles
    predicted inside some field of view at a snapshot, the fraction that was seen there,
    per bin of the prediction's age (time since the position was last known; bins as in
    ``ReckoningGain``). Before ``min_pairs`` samples a bin is unused; between used bins the
    rate is interpolated from 1 at age 0, and past the last used bin it is held."""

    bin_width: float  # time units
    predicted: np.ndarray  # (bins,) predictions inside a field of view
    caught: np.ndarray  # (bins,) of them, seen
    min_pairs: int = 20

    @classmethod
    def empty(cls, bin_width: float, horizon: float, min_pairs: int = 20) -> CatchRate:
        bins = _age_bins(bin_width, horizon)
        return cls(bin_width, np.zeros(bins, np.int64), np.zeros(bins, np.int64), min_pairs)

    def learn(self, age: np.ndarray, predicted_inside: np.ndarray, seen: np.ndarray) -> CatchRate:
        """The rate with one snapshot added: ``age`` (n,) of each prediction, whether it
        fell inside a field of view, whether the particle was seen."""
        inside_ = np.asarray(predicted_inside, dtype=bool)
        size = len(self.predicted)
        index = _age_bin(np.asarray(age)[inside_], self.bin_width, size)
        hit = np.asarray(seen, dtype=bool)[inside_]
        return replace(
            self,
            predicted=self.predicted + np.bincount(index, minlength=size),
            caught=self.caught + np.bincount(index[hit], minlength=size),
        )

    def rate(self, age: np.ndarray) -> np.ndarray:
        """(n,) the fraction of predictions of that age that are caught: 1 with no data."""
        age = np.asarray(age, dtype=float)
        used = np.flatnonzero(self.predicted >= self.min_pairs)
        if used.size == 0:
            return np.ones_like(age)
        return _per_age(age, self.bin_width, used, self.caught[used] / self.predicted[used], 1.0)


def trusted_need_map(
    positions: np.ndarray,
    need: np.ndarray,
    trust: np.ndarray,
    grid: Grid,
    period_x: float | None = None,
) -> np.ndarray:
    """(nx, ny) the expected need per cell: each particle's need times the trust in its
    predicted position goes to that position's cell (``need_map``), the rest is spread
    evenly over the domain (a particle that may be anywhere)."""
    need = np.asarray(need, dtype=float)
    trust = np.clip(np.asarray(trust, dtype=float), 0.0, 1.0)
    placed = need_map(positions, need * trust, grid, period_x)
    return placed + (need * (1.0 - trust)).sum() / (grid.nx * grid.ny)


def predicted_positions(
    tracks: Tracks,
    gain: ReckoningGain,
    t: float,
    bounds: Bounds,
    period_x: float | None = None,
) -> np.ndarray:
    """(n, 2) where each particle is expected at time ``t`` by dead reckoning: its last
    known position plus g(age) times its velocity at that sighting (``ReckoningGain``);
    a particle without a measured velocity is expected where it was last known. Kept in the
    domain (``into_domain``)."""
    velocity = np.nan_to_num(tracks.velocity, nan=0.0)
    moved = gain.gain(t - tracks.known_at)[:, None] * velocity
    return into_domain(tracks.position + moved, bounds, period_x)


@dataclass(frozen=True)
class VelocityField:
    """A flow model learned from the observations alone: the velocity of the particles seen
    on two snapshots in a row (``observe``'s tracked steps), averaged per cell of ``grid``
    at the midpoint of each step, every sample's weight decaying as exp(-age / memory). A
    cell with no sample has velocity 0 (a particle there is held where it was)."""

    grid: Grid
    sum_wv: np.ndarray  # (nx, ny, 2) weighted sum of velocities
    sum_w: np.ndarray  # (nx, ny) sum of weights
    memory: float  # time units

    @classmethod
    def empty(cls, grid: Grid, memory: float) -> VelocityField:
        if not memory > 0:
            raise ValueError(f"memory must be positive, got {memory!r}")
        return cls(grid, np.zeros((grid.nx, grid.ny, 2)), np.zeros((grid.nx, grid.ny)), memory)

    def _cells(self, points: np.ndarray, period_x: float | None) -> tuple[np.ndarray, np.ndarray]:
        (x0, _), (y0, _) = self.grid.bounds
        hx, hy = self.grid.cell
        ix = np.floor((points[:, 0] - x0) / hx).astype(np.int64)
        ix = ix % self.grid.nx if period_x is not None else np.clip(ix, 0, self.grid.nx - 1)
        iy = np.clip(np.floor((points[:, 1] - y0) / hy).astype(np.int64), 0, self.grid.ny - 1)
        return ix, iy

    def learn(
        self, tracks: Tracks, positions: np.ndarray, seen: np.ndarray, t: float,
        dt: float, track_gap: float, period_x: float | None = None,
    ) -> VelocityField:  # fmt: skip
        """The field ``dt`` later, with the tracked steps of one snapshot at time ``t``
        added (``tracks`` from before it)."""
        seen = np.asarray(seen, dtype=bool)
        gap = t - tracks.known_at
        use = seen & (gap <= track_gap * (1 + 1e-9))
        decay = math.exp(-dt / self.memory)
        sum_wv, sum_w = self.sum_wv * decay, self.sum_w * decay
        if use.any():
            start = tracks.position[use]
            step = wrapped_difference(start, np.asarray(positions, dtype=float)[use], period_x)
            ix, iy = self._cells(start + step / 2, period_x)
            np.add.at(sum_wv, (ix, iy), step / gap[use][:, None])
            np.add.at(sum_w, (ix, iy), 1.0)
        return replace(self, sum_wv=sum_wv, sum_w=sum_w)

    def velocity(self, points: np.ndarray, period_x: float | None = None) -> np.ndarray:
        """(n, 2) the learned velocity at ``points`` (their cell's mean; 0 without data)."""
        ix, iy = self._cells(np.asarray(points, dtype=float), period_x)
        weight = self.sum_w[ix, iy]
        out = np.zeros((len(ix), 2))
        has = weight > 0
        out[has] = self.sum_wv[ix[has], iy[has]] / weight[has, None]
        return out

    def advance(
        self, points: np.ndarray, dt: float, bounds: Bounds, period_x: float | None = None
    ) -> np.ndarray:
        """(n, 2) ``points`` carried ``dt`` along the learned field (a midpoint step), kept
        in the domain."""
        points = np.asarray(points, dtype=float)
        half = into_domain(points + dt / 2 * self.velocity(points, period_x), bounds, period_x)
        return into_domain(points + dt * self.velocity(half, period_x), bounds, period_x)


def static_layout(bounds: Bounds, motion: Motion, columns: int, rows: int) -> list[Point]:
    """Centres of ``columns`` x ``rows`` fields of view, one in the middle of each cell of
    a regular grid over the domain (today's deployments: one observer per quadrant)."""
    (x0, x1), (y0, y1) = bounds
    xs = x0 + (np.arange(columns) + 0.5) * (x1 - x0) / columns
    ys = y0 + (np.arange(rows) + 0.5) * (y1 - y0) / rows
    return [(float(x), float(y)) for y in ys for x in xs]
