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
neighbours at the reference time that carry another set's label (a set boundary). The need
is put where the particle was last known to be (``need_map``): the policy assumes no flow
model, so a particle not seen for long is looked for where it was last seen (or where it was
seeded).

Coordination (``claim_overlap``, ``choose_target``): every observer shares the centre it
is flying to (its claim); a candidate centre whose rectangle overlaps another observer's
claimed rectangle by a fraction f of its area has its score multiplied by 1 - penalty f, so
two observers do not go to look at the same place. Claims are plain arrays here; over zenoh
they would travel on one key per observer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


def static_layout(bounds: Bounds, motion: Motion, columns: int, rows: int) -> list[Point]:
    """Centres of ``columns`` x ``rows`` fields of view, one in the middle of each cell of
    a regular grid over the domain (today's deployments: one observer per quadrant)."""
    (x0, x1), (y0, y1) = bounds
    xs = x0 + (np.arange(columns) + 0.5) * (x1 - x0) / columns
    ys = y0 + (np.arange(rows) + 0.5) * (y1 - y0) / rows
    return [(float(x), float(y)) for y in ys for x in xs]
