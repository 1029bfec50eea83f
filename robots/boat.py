"""A differential-drive surface vehicle in a flow: kinematics, energy, waypoint pursuit.

``step`` moves a ``BoatState`` by a ``Command`` in the flow (pure; walls stop the boat)
and accounts its energy (effort, drag work, motor time); ``pursue`` is the flow-unaware
waypoint-following law. The equations and the energy terms are in docs/sensors.md."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from robots.flows import Flow

__all__ = [
    "ACCEPTANCE_RADIUS",
    "MAX_SPEED",
    "MAX_TURN_RATE",
    "BoatLimits",
    "BoatState",
    "Command",
    "Pursuit",
    "distance",
    "pursue",
    "step",
]

MAX_SPEED = 0.2
"""Top forward speed through the water of the tank boat (m/s)."""

MAX_TURN_RATE = 1.5
"""Default |omega| limit (rad/s). No published figure: a 0.2 m/s micro boat with a
~0.15 m wheel base turns at ~2.7 rad/s on the spot; 1.5 keeps turns gentle."""

ACCEPTANCE_RADIUS = 0.15
"""Default waypoint acceptance radius in the tank (m); ArduPilot's 2 m is a tank's half."""


def _finite(value: float, name: str) -> float:
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return number


def wrap_angle(angle: float) -> float:
    """``angle`` mapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class BoatLimits:
    """Actuator limits: forward speed through the water (m/s) and turn rate (rad/s)."""

    max_speed: float = MAX_SPEED
    max_turn_rate: float = MAX_TURN_RATE

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_turn_rate"):
            value = _finite(getattr(self, name), name)
            if value < 0:
                raise ValueError(f"{name} must be non-negative, got {value}")


@dataclass(frozen=True)
class Command:
    """What the motors are asked for: forward ``speed`` through the water (m/s) and
    ``turn_rate`` (rad/s, counter-clockwise). ``motors=False`` switches them off: the boat
    drifts whatever speed and turn rate say."""

    speed: float = 0.0
    turn_rate: float = 0.0
    motors: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "speed", _finite(self.speed, "speed"))
        object.__setattr__(self, "turn_rate", _finite(self.turn_rate, "turn_rate"))
        object.__setattr__(self, "motors", bool(self.motors))

    def limited(self, limits: BoatLimits) -> Command:
        """The command the boat can carry out: 0 <= speed <= max, |turn| <= max; zero when
        the motors are off."""
        if not self.motors:
            return DRIFT
        speed = min(max(self.speed, 0.0), limits.max_speed)
        turn = min(max(self.turn_rate, -limits.max_turn_rate), limits.max_turn_rate)
        return Command(speed, turn, True)


DRIFT = Command(0.0, 0.0, motors=False)
"""Motors off: move with the water."""


@dataclass(frozen=True)
class BoatState:
    """Where the boat is, which way it points, and what it has spent so far.

    ``vx``, ``vy``: its mean velocity over the ground during the last step (m/s), for
    telemetry. ``t``: the simulated time of this state (s).
    """

    x: float
    y: float
    heading: float = 0.0
    t: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    effort: float = 0.0
    drag_work: float = 0.0
    motor_time: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _finite(getattr(self, f.name), f.name))
        object.__setattr__(self, "heading", wrap_angle(self.heading))

    @property
    def position(self) -> tuple[float, float]:
        return (self.x, self.y)


def _clamp_to_walls(flow: Flow, x: float, y: float) -> tuple[float, float]:
    (xmin, xmax), (ymin, ymax) = flow.bounds
    px, py = flow.period
    if px is None:
        x = min(max(x, xmin), xmax)
    if py is None:
        y = min(max(y, ymin), ymax)
    if px is not None or py is not None:
        x, y = flow.wrap(np.array([[x, y]]))[0]
    return float(x), float(y)


def step(
    state: BoatState,
    command: Command,
    flow: Flow,
    t: float,
    dt: float,
    limits: BoatLimits = BoatLimits(),  # frozen: a shared default is safe
) -> BoatState:
    """The boat ``dt`` seconds after ``state`` at time ``t`` under ``command`` (held constant).

    One classical RK4 step of the position (the heading advances exactly, theta + omega s
    at each stage), then the walls. The command is limited first (``Command.limited``).
    """
    t = _finite(t, "t")
    dt = _finite(dt, "dt")
    if dt < 0:
        raise ValueError(f"dt must be non-negative, got {dt}")
    cmd = command.limited(limits)
    u, omega = cmd.speed, cmd.turn_rate
    x0, y0, theta0 = state.x, state.y, state.heading

    def rate(x: float, y: float, s: float) -> tuple[float, float]:
        f = flow.velocity(np.array([[x, y]]), t + s)[0]
        theta = theta0 + omega * s
        return u * math.cos(theta) + f[0], u * math.sin(theta) + f[1]

    half = 0.5 * dt
    k1 = rate(x0, y0, 0.0)
    k2 = rate(x0 + half * k1[0], y0 + half * k1[1], half)
    k3 = rate(x0 + half * k2[0], y0 + half * k2[1], half)
    k4 = rate(x0 + dt * k3[0], y0 + dt * k3[1], dt)
    sixth = dt / 6.0
    x1 = x0 + sixth * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
    y1 = y0 + sixth * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
    x1, y1 = _clamp_to_walls(flow, x1, y1)
    vx, vy = state.vx, state.vy
    if dt > 0:
        moved = [x1 - x0, y1 - y0]
        for axis, period in enumerate(flow.period):
            if period is not None:  # across a periodic seam, the short way round
                moved[axis] = (moved[axis] + 0.5 * period) % period - 0.5 * period
        vx, vy = moved[0] / dt, moved[1] / dt
    return BoatState(
        x=x1,
        y=y1,
        heading=theta0 + omega * dt,
        t=t + dt,
        vx=vx,
        vy=vy,
        effort=state.effort + u * u * dt,
        drag_work=state.drag_work + u * u * u * dt,
        motor_time=state.motor_time + (dt if cmd.motors else 0.0),
    )


def distance(state: BoatState, target: tuple[float, float]) -> float:
    """Distance (m) from the boat to ``target``."""
    return math.hypot(target[0] - state.x, target[1] - state.y)


@dataclass(frozen=True)
class Pursuit:
    """Gains of the waypoint-following law.

    lookahead = clip(lookahead_time * speed, min_lookahead, max_lookahead) along the leg;
    turn_rate = heading_gain * heading error (then limited); speed = cruise * max(0, cos
    error).
    """

    lookahead_time: float = 1.5
    min_lookahead: float = 0.1
    max_lookahead: float = 1.0
    heading_gain: float = 2.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = _finite(getattr(self, f.name), f.name)
            if value < 0:
                raise ValueError(f"{f.name} must be non-negative, got {value}")
        if self.min_lookahead > self.max_lookahead:
            raise ValueError(
                f"min_lookahead ({self.min_lookahead}) must not exceed "
                f"max_lookahead ({self.max_lookahead})"
            )

    def lookahead(self, speed: float) -> float:
        return min(max(self.lookahead_time * speed, self.min_lookahead), self.max_lookahead)


def carrot(
    state: BoatState,
    target: tuple[float, float],
    previous: tuple[float, float] | None,
    lookahead: float,
) -> tuple[float, float]:
    """The point to steer at: ``lookahead`` past the boat's projection on the leg
    ``previous`` -> ``target``, never beyond the target; the target itself without a leg
    or when it is within the lookahead."""
    tx, ty = target
    if previous is None or distance(state, target) <= lookahead:
        return (tx, ty)
    px, py = previous
    lx, ly = tx - px, ty - py
    length = math.hypot(lx, ly)
    if length < 1e-9:
        return (tx, ty)
    ux, uy = lx / length, ly / length
    along = (state.x - px) * ux + (state.y - py) * uy
    ahead = min(max(along, 0.0) + lookahead, length)
    return (px + ahead * ux, py + ahead * uy)


def pursue(
    state: BoatState,
    target: tuple[float, float],
    *,
    previous: tuple[float, float] | None = None,
    speed: float = MAX_SPEED,
    limits: BoatLimits = BoatLimits(),
    gains: Pursuit = Pursuit(),
) -> Command:
    """The command that steers the boat toward ``target`` at cruise ``speed`` (limited)."""
    cruise = min(max(_finite(speed, "speed"), 0.0), limits.max_speed)
    cx, cy = carrot(state, target, previous, gains.lookahead(cruise))
    if math.hypot(cx - state.x, cy - state.y) < 1e-9:
        return Command(0.0, 0.0, True)
    error = wrap_angle(math.atan2(cy - state.y, cx - state.x) - state.heading)
    turn = gains.heading_gain * error
    forward = cruise * max(0.0, math.cos(error))
    return Command(forward, turn, True).limited(limits)
