"""Reference trajectories for the leader's offset point (pure, time is an argument)."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple


class PathSample(NamedTuple):
    """Reference offset point at one time: position [m], velocity [m/s], tangent heading.

    ``heading_rad`` / ``heading_rate_rad_s`` are the path's tangent direction
    and its rate (world frame): the formation frame when bearings turn with
    the leader.
    """

    hx_m: float
    hy_m: float
    hvx_m_s: float
    hvy_m_s: float
    heading_rad: float
    heading_rate_rad_s: float


def _check_speed_and_ramp(speed_m_s: float, ramp_s: float) -> None:
    """The checks every path with a smooth start makes of its speed and ramp (ValueError)."""
    if not speed_m_s >= 0:
        raise ValueError(f"speed_m_s must be >= 0 m/s, got {speed_m_s}")
    if not ramp_s > 0:
        raise ValueError(f"ramp_s must be > 0 s, got {ramp_s}")


@dataclass(frozen=True, slots=True)
class CirclePath:
    """A circle followed at constant speed after a smooth start.

    The speed ramps from 0 to ``speed_m_s`` over ``ramp_s`` with a
    smoothstep profile (continuous acceleration), so the leader starts at
    rest. ``start_angle_rad`` is the polar angle of the start point about
    the centre; ``counter_clockwise`` the direction.
    """

    centre_x_m: float
    centre_y_m: float
    radius_m: float
    speed_m_s: float
    ramp_s: float
    start_angle_rad: float = 0.0
    counter_clockwise: bool = True

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ValueError(f"radius_m must be > 0 m, got {self.radius_m}")
        _check_speed_and_ramp(self.speed_m_s, self.ramp_s)

    def sample(self, t_s: float) -> PathSample:
        s, speed = _ramped_distance(t_s, self.speed_m_s, self.ramp_s)
        sign = 1.0 if self.counter_clockwise else -1.0
        angle = self.start_angle_rad + sign * s / self.radius_m
        c, sn = math.cos(angle), math.sin(angle)
        heading = angle + sign * 0.5 * math.pi
        return PathSample(
            hx_m=self.centre_x_m + self.radius_m * c,
            hy_m=self.centre_y_m + self.radius_m * sn,
            hvx_m_s=speed * math.cos(heading),
            hvy_m_s=speed * math.sin(heading),
            heading_rad=math.remainder(heading, math.tau),
            heading_rate_rad_s=sign * speed / self.radius_m,
        )


def _ramped_distance(t_s: float, speed_m_s: float, ramp_s: float) -> tuple[float, float]:
    """Distance [m] and speed [m/s] at ``t_s`` after a start from rest: a smoothstep ramp to
    ``speed_m_s`` over ``ramp_s`` (continuous acceleration), then that speed for ever."""
    v, ramp = speed_m_s, ramp_s
    if t_s <= 0.0:
        return 0.0, 0.0
    if t_s >= ramp:
        return v * (0.5 * ramp + t_s - ramp), v
    x = t_s / ramp
    return v * ramp * (x**3 - 0.5 * x**4), v * (3 * x * x - 2 * x**3)


@dataclass(frozen=True, slots=True)
class LinePath:
    """A straight line from ``start`` along ``heading_rad``, after the same smooth start as a circle."""

    start_x_m: float
    start_y_m: float
    heading_rad: float
    speed_m_s: float
    ramp_s: float

    def __post_init__(self) -> None:
        _check_speed_and_ramp(self.speed_m_s, self.ramp_s)

    def sample(self, t_s: float) -> PathSample:
        s, speed = _ramped_distance(t_s, self.speed_m_s, self.ramp_s)
        c, sn = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return PathSample(self.start_x_m + s * c, self.start_y_m + s * sn, speed * c, speed * sn,
                          math.remainder(self.heading_rad, math.tau), 0.0)


class LemniscatePath:
    """Bernoulli's lemniscate (a figure eight) of half-width ``half_width_m`` about ``centre``,
    turned by ``rotation_rad``, started at its crossing point from rest and followed at a constant
    speed after the smooth start, for ever.

    The curve is ``(a cos u, a sin u cos u) / (1 + sin^2 u)``; an arc-length table (built once)
    maps distance to ``u``, and position, heading and curvature come from the curve at ``u``, so
    the heading rate is smooth (``speed * curvature``). Its sharpest turn, at the two tips, has a
    radius of ``a / 3``.
    """

    def __init__(self, centre_x_m: float, centre_y_m: float, half_width_m: float, speed_m_s: float,
                 ramp_s: float, rotation_rad: float = 0.0, samples: int = 4096) -> None:
        if not half_width_m > 0:
            raise ValueError(f"half_width_m must be > 0 m, got {half_width_m}")
        _check_speed_and_ramp(speed_m_s, ramp_s)
        self.centre_x_m, self.centre_y_m, self.half_width_m = float(centre_x_m), float(centre_y_m), float(half_width_m)
        self.speed_m_s, self.ramp_s, self.rotation_rad = float(speed_m_s), float(ramp_s), float(rotation_rad)
        self._cos, self._sin = math.cos(rotation_rad), math.sin(rotation_rad)
        # u from pi/2 (the crossing point) over one whole loop.
        self._u = [0.5 * math.pi + math.tau * k / samples for k in range(samples + 1)]
        self._arc = [0.0]
        x0, y0 = self._curve(self._u[0])
        for u in self._u[1:]:
            x, y = self._curve(u)
            self._arc.append(self._arc[-1] + math.hypot(x - x0, y - y0))
            x0, y0 = x, y
        self.length_m = self._arc[-1]

    def _key(self) -> tuple[float, ...]:
        return (self.centre_x_m, self.centre_y_m, self.half_width_m, self.speed_m_s, self.ramp_s, self.rotation_rad,
                float(len(self._u)))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LemniscatePath) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def _curve(self, u: float) -> tuple[float, float]:
        """The unrotated curve about the origin."""
        sn, c = math.sin(u), math.cos(u)
        k = self.half_width_m / (1.0 + sn * sn)
        return k * c, k * sn * c

    def sample(self, t_s: float) -> PathSample:
        s, speed = _ramped_distance(t_s, self.speed_m_s, self.ramp_s)
        s = math.fmod(s, self.length_m)
        k = min(max(bisect.bisect_right(self._arc, s) - 1, 0), len(self._arc) - 2)
        f = (s - self._arc[k]) / (self._arc[k + 1] - self._arc[k])
        u = self._u[k] + f * (self._u[k + 1] - self._u[k])
        h = 1e-4  # central differences in u: tangent and curvature of the curve itself
        xm, ym = self._curve(u - h)
        x, y = self._curve(u)
        xp, yp = self._curve(u + h)
        dx, dy = (xp - xm) / (2 * h), (yp - ym) / (2 * h)
        ddx, ddy = (xp - 2 * x + xm) / (h * h), (yp - 2 * y + ym) / (h * h)
        norm = math.hypot(dx, dy)
        curvature = (dx * ddy - dy * ddx) / norm**3
        tx, ty = dx / norm, dy / norm
        wx, wy = self._cos * x - self._sin * y, self._sin * x + self._cos * y  # turned by rotation_rad
        vx, vy = self._cos * tx - self._sin * ty, self._sin * tx + self._cos * ty
        return PathSample(self.centre_x_m + wx, self.centre_y_m + wy, speed * vx, speed * vy,
                          math.atan2(vy, vx), speed * curvature)


def _smooth_distance(t_s: float, length_m: float, speed_m_s: float, ramp_s: float) -> tuple[float, float]:
    """Distance [m] and speed [m/s] along a path of ``length_m`` at ``t_s`` after the start:
    smoothstep ramp up over ``ramp_s``, cruise, smoothstep ramp down, stop at the end."""
    if length_m <= 0.0 or t_s <= 0.0:
        return 0.0, 0.0
    v = min(speed_m_s, length_m / ramp_s)  # a short path never reaches full speed
    total = length_m / v + ramp_s
    if t_s >= total:
        return length_m, 0.0
    if t_s < ramp_s:
        x = t_s / ramp_s
        return v * ramp_s * (x**3 - 0.5 * x**4), v * (3 * x * x - 2 * x**3)
    if t_s > total - ramp_s:
        y = (total - t_s) / ramp_s
        return length_m - v * ramp_s * (y**3 - 0.5 * y**4), v * (3 * y * y - 2 * y**3)
    return 0.5 * v * ramp_s + v * (t_s - ramp_s), v


class WaypointPath:
    """A smooth reference through waypoints: a centripetal Catmull-Rom spline from
    ``start`` through every waypoint (so it passes exactly through each, with a continuous
    tangent), followed at ``speed_m_s`` with smooth acceleration from rest and to rest at the
    last one; with ``stop_s``, also to rest at every waypoint, waiting there ``stop_s``.

    Parameters
    ----------
    start : (x_m, y_m)
        Where the offset point is when the path begins [m, world frame].
    waypoints : sequence of (x_m, y_m)
        At least one; one that repeats the point before it adds no leg (it is reached with that
        point), and waypoints that are all the start give a path that stays there.
    speed_m_s, ramp_s : float
        Cruise speed and the duration of the start and stop ramps.
    t_start_s : float
        Time at which the path begins; ``sample`` takes absolute time.
    samples_per_segment : int
        Resolution of the arc-length table (built once).
    stop_s : float or None
        None: pass through the waypoints; else stop at each for this long [s].

    Raises
    ------
    ValueError
        On no waypoint, a non-finite coordinate, or a non-positive speed or ramp.
    """

    def __init__(self, start: tuple[float, float], waypoints: Sequence[tuple[float, float]], speed_m_s: float,
                 t_start_s: float, ramp_s: float = 2.0, samples_per_segment: int = 64,
                 stop_s: float | None = None) -> None:
        points: list[tuple[float, float]] = [(float(start[0]), float(start[1]))]
        given: list[tuple[float, float]] = []
        owner: list[int] = []  # each given waypoint's index in points (a repeated one shares its twin's)
        for wp in waypoints:
            p = (float(wp[0]), float(wp[1]))
            if not all(math.isfinite(c) for c in p):
                raise ValueError(f"waypoint {wp!r} is not finite")
            if math.dist(p, points[-1]) > 1e-9:
                points.append(p)
            given.append(p)
            owner.append(len(points) - 1)
        if not waypoints:
            raise ValueError("a waypoint path needs at least one waypoint")
        if not (speed_m_s > 0 and ramp_s > 0):
            raise ValueError("speed_m_s and ramp_s must be positive")
        if stop_s is not None and not stop_s >= 0:
            raise ValueError(f"stop_s must be >= 0 s, got {stop_s}")
        self.speed_m_s, self.ramp_s, self.t_start_s = float(speed_m_s), float(ramp_s), float(t_start_s)
        self.start = points[0]
        self.waypoints = tuple(given)  # as given, repeats included: what a scenario writes back
        self.stop_s = None if stop_s is None else float(stop_s)
        xs, ys = [points[0][0]], [points[0][1]]
        point_arc_m = [0.0]  # arc length at each of points
        arc = [0.0]
        for i in range(len(points) - 1):
            p0 = points[i - 1] if i > 0 else _reflect(points[0], points[1])
            p3 = points[i + 2] if i + 2 < len(points) else _reflect(points[-1], points[-2])
            for k in range(1, samples_per_segment + 1):
                x, y = _catmull_rom(p0, points[i], points[i + 1], p3, k / samples_per_segment)
                arc.append(arc[-1] + math.hypot(x - xs[-1], y - ys[-1]))
                xs.append(x)
                ys.append(y)
            point_arc_m.append(arc[-1])
        # The start, then one entry per waypoint as given (a mission's item numbers): a waypoint
        # that repeats the point before it is reached with it.
        self.waypoint_arc_m: list[float] = [0.0] + [point_arc_m[k] for k in owner]
        self._point_arc_m = point_arc_m
        self._x, self._y, self._arc = xs, ys, arc
        self.length_m = arc[-1]
        self._headings = [math.atan2(ys[k + 1] - ys[k], xs[k + 1] - xs[k]) for k in range(len(xs) - 1)]
        if not self._headings:
            self._headings = [0.0]
        # The tangent at each table point, halfway between its two chords: the heading is
        # interpolated between them, so it (the formation frame in leader mode) never steps.
        chords = self._headings
        self._node_headings = [chords[0]] + [
            chords[k - 1] + 0.5 * math.remainder(chords[k] - chords[k - 1], math.tau) for k in range(1, len(chords))
        ] + [chords[-1]]
        # With stops: one leg per distinct waypoint, each from rest to rest; when each begins [s
        # after t_start_s]. Waypoints that are all the start make no leg: the path stays there.
        self._leg_begin_s: list[float] = [0.0]
        if self.stop_s is not None:
            for k in range(len(point_arc_m) - 2):
                leg = point_arc_m[k + 1] - point_arc_m[k]
                v = min(self.speed_m_s, leg / self.ramp_s)
                self._leg_begin_s.append(self._leg_begin_s[-1] + leg / v + self.ramp_s + self.stop_s)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, WaypointPath) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def _key(self) -> tuple[object, ...]:
        """What defines the path (the table is built from it)."""
        return (self.start, self.waypoints, self.speed_m_s, self.ramp_s, self.t_start_s, self.stop_s, len(self._x))

    def _progress(self, t_s: float) -> tuple[float, float]:
        """Arc length [m] and speed [m/s] at ``t_s``."""
        t = t_s - self.t_start_s
        if self.stop_s is None or len(self._point_arc_m) < 2:
            return _smooth_distance(t, self.length_m, self.speed_m_s, self.ramp_s)
        k = max(bisect.bisect_right(self._leg_begin_s, t) - 1, 0)
        begin_m = self._point_arc_m[k]
        d, v = _smooth_distance(t - self._leg_begin_s[k], self._point_arc_m[k + 1] - begin_m,
                                self.speed_m_s, self.ramp_s)
        return begin_m + d, v

    def distance(self, t_s: float) -> float:
        """Arc length covered at ``t_s`` [m]."""
        return self._progress(t_s)[0]

    def sample(self, t_s: float) -> PathSample:
        s, speed = self._progress(t_s)
        k = min(max(bisect.bisect_right(self._arc, s) - 1, 0), len(self._headings) - 1)
        seg = self._arc[k + 1] - self._arc[k] if k + 1 < len(self._arc) else 0.0
        f = (s - self._arc[k]) / seg if seg > 0 else 0.0
        x = self._x[k] + f * (self._x[min(k + 1, len(self._x) - 1)] - self._x[k])
        y = self._y[k] + f * (self._y[min(k + 1, len(self._y) - 1)] - self._y[k])
        chord = self._headings[k]  # the velocity follows the chord, as the position does
        turn = math.remainder(self._node_headings[k + 1] - self._node_headings[k], math.tau)
        heading = math.remainder(self._node_headings[k] + f * turn, math.tau)
        rate = speed * turn / seg if seg > 0 else 0.0  # speed * curvature
        return PathSample(x, y, speed * math.cos(chord), speed * math.sin(chord), heading, rate)


def _reflect(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
    return 2 * p[0] - q[0], 2 * p[1] - q[1]


def _catmull_rom(p0: tuple[float, float], p1: tuple[float, float], p2: tuple[float, float],
                 p3: tuple[float, float], u: float) -> tuple[float, float]:
    """Centripetal (alpha = 0.5) Catmull-Rom point between p1 (u = 0) and p2 (u = 1), Barry-Goldman form."""
    def knot(a: tuple[float, float], b: tuple[float, float]) -> float:
        return max(math.dist(a, b) ** 0.5, 1e-9)

    t0, t1 = 0.0, knot(p0, p1)
    t2 = t1 + knot(p1, p2)
    t3 = t2 + knot(p2, p3)
    t = t1 + u * (t2 - t1)

    def lerp(a: tuple[float, float], b: tuple[float, float], ta: float, tb: float) -> tuple[float, float]:
        if not tb > ta:  # knots that float64 cannot tell apart (points far beyond the others)
            return b
        w = (t - ta) / (tb - ta)
        return a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])

    a1, a2, a3 = lerp(p0, p1, t0, t1), lerp(p1, p2, t1, t2), lerp(p2, p3, t2, t3)
    b1, b2 = lerp(a1, a2, t0, t2), lerp(a2, a3, t1, t3)
    return lerp(b1, b2, t1, t2)


LeaderPath = CirclePath | LinePath | LemniscatePath | WaypointPath
"""Every kind of reference the leader's offset point can follow (scenario key ``leader_path.kind``)."""
