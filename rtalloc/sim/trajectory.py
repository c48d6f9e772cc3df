"""Reference trajectories: position, velocity and acceleration, analytic in time.

Every trajectory answers :meth:`Trajectory.sample` with nine floats
``(x, y, z, vx, vy, vz, ax, ay, az)`` (world frame, z up): the position PID (eq 21) needs the
reference velocity for its derivative term and the reference acceleration as feed-forward, so all
three must be continuous.

* :func:`paper_trajectory`: the path of the paper's Fig. 3 (take-off, hover, straight flight along
  x, one circular loop, more straight flight, landing), built from rest-to-rest segments whose
  speed profile has continuous acceleration (:class:`SmoothProfile`), so position, velocity and
  acceleration are continuous everywhere, including at the junctions.
* :class:`WaypointTrajectory`: a user path through timed waypoints, a C2 cubic spline with zero
  velocity at both ends; :func:`load_waypoints` reads it from TOML or CSV.

:func:`sample_many` samples a whole grid at once (the compiled flight loop reads its reference
that way): each trajectory here has a ``sample_array`` doing per element the same IEEE
operations as ``sample`` (transcendentals through :mod:`math`), so both give the same bits.
"""

from __future__ import annotations

import bisect
import csv
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

Sample = tuple[float, float, float, float, float, float, float, float, float]


class Trajectory(Protocol):
    """A reference path: ``sample(t)`` for ``0 <= t <= duration`` (held constant outside)."""

    @property
    def duration(self) -> float: ...

    def sample(self, t: float) -> Sample: ...


def sample_many(trajectory: Trajectory, times: ArrayLike) -> NDArray[np.float64]:
    """``trajectory.sample`` at each time: an (n, 9) array of position, velocity, acceleration.

    Trajectories with a ``sample_array(times)`` method (every one in this module) are sampled
    in one vectorised call whose every element is the same IEEE operations as ``sample``, so
    the arrays are bit-identical to the per-sample calls (tested); any other trajectory is
    sampled one time at a time."""
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    vectorised = getattr(trajectory, "sample_array", None)
    if vectorised is not None:
        return np.asarray(vectorised(t), dtype=np.float64).reshape(t.size, 9)
    return np.array([trajectory.sample(float(v)) for v in t], dtype=np.float64).reshape(-1, 9)


def _columns(*cols: NDArray[np.float64] | float, n: int) -> NDArray[np.float64]:
    """An (n, len(cols)) array from columns, each an (n,) array or a scalar."""
    out = np.empty((n, len(cols)))
    for j, c in enumerate(cols):
        out[:, j] = c
    return out


def _math_map(fn: Callable[[float], float], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``fn`` (a :mod:`math` function) at each element: numpy's own transcendental functions
    may use other (SIMD) implementations and differ from ``math`` in the last bit."""
    return np.fromiter(map(fn, x.tolist()), dtype=np.float64, count=x.size)


@dataclass(frozen=True, slots=True)
class SmoothProfile:
    """Rest-to-rest progress ``s(t)`` along a path of length ``length`` in time ``duration``.

    The speed rises from 0 to a cruise value ``v_c`` over ``blend_time`` along the smoothstep
    ``h(u) = 3u^2 - 2u^3`` (so the acceleration ``v_c h'(u) / blend_time`` starts and ends at
    zero), cruises, and falls back the same way. Hence ``v_c = length / (duration - blend_time)``
    and the peak acceleration is ``1.5 v_c / blend_time``.
    """

    length: float
    duration: float
    blend_time: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length) and self.length >= 0.0):
            raise ValueError(f"profile length must be finite and >= 0, got {self.length!r}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"profile duration must be finite and > 0, got {self.duration!r}")
        if not (0.0 < self.blend_time <= 0.5 * self.duration):
            raise ValueError(
                f"blend_time must lie in (0, duration/2], got {self.blend_time!r} "
                f"for duration {self.duration!r}"
            )

    @property
    def cruise_speed(self) -> float:
        return self.length / (self.duration - self.blend_time)

    @property
    def peak_acceleration(self) -> float:
        return 1.5 * self.cruise_speed / self.blend_time

    def evaluate(self, t: float) -> tuple[float, float, float]:
        """``(s, ds/dt, d2s/dt2)`` at time ``t`` from the start (clamped to the segment)."""
        T, Tb, v = self.duration, self.blend_time, self.cruise_speed
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        if t >= T:
            return self.length, 0.0, 0.0
        if t < Tb:
            u = t / Tb
            u3 = u * u * u
            return (
                v * Tb * (u3 - 0.5 * (u3 * u)),
                v * (3.0 - 2.0 * u) * u * u,
                6.0 * v * u * (1 - u) / Tb,
            )
        if t > T - Tb:
            u = (T - t) / Tb
            u3 = u * u * u
            return (
                self.length - v * Tb * (u3 - 0.5 * (u3 * u)),
                v * (3.0 - 2.0 * u) * u * u,
                -6.0 * v * u * (1 - u) / Tb,
            )
        return v * (0.5 * Tb + (t - Tb)), v, 0.0

    def evaluate_array(
        self, t: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`evaluate` at each element of ``t``, element for element the same operations
        (so the same bits)."""
        T, Tb, v = self.duration, self.blend_time, self.cruise_speed
        s = v * (0.5 * Tb + (t - Tb))
        ds = np.full(t.shape, v)
        dds = np.zeros(t.shape)
        rise, fall = t < Tb, t > T - Tb
        for mask, u, sign in ((fall, (T - t) / Tb, -1.0), (rise, t / Tb, 1.0)):  # rise wins
            u = u[mask]
            u3 = u * u * u
            ramp = v * Tb * (u3 - 0.5 * (u3 * u))
            s[mask] = ramp if sign > 0 else self.length - ramp
            ds[mask] = v * (3.0 - 2.0 * u) * u * u
            dds[mask] = sign * (6.0 * v * u * (1 - u) / Tb)
        before, after = t <= 0.0, t >= T
        s[after], ds[after], dds[after] = self.length, 0.0, 0.0
        s[before], ds[before], dds[before] = 0.0, 0.0, 0.0
        return s, ds, dds


class Segment(Protocol):
    """One piece of a :class:`PiecewiseTrajectory`, in its own time ``0 <= t <= duration``."""

    @property
    def duration(self) -> float: ...

    def sample(self, t: float) -> Sample: ...


def _vec3(name: str, value: ArrayLike) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return float(arr[0]), float(arr[1]), float(arr[2])


class Hold:
    """Stay at ``point`` for ``duration`` seconds."""

    def __init__(self, point: ArrayLike, duration: float) -> None:
        self.point = _vec3("point", point)
        if not (math.isfinite(duration) and duration > 0.0):
            raise ValueError(f"hold duration must be finite and > 0, got {duration!r}")
        self.duration = float(duration)
        self.end = self.point

    def sample(self, t: float) -> Sample:
        x, y, z = self.point
        return (x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def sample_array(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        return _columns(*self.point, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, n=t.size)


class Line:
    """Straight rest-to-rest move from ``start`` to ``end`` with a :class:`SmoothProfile`."""

    def __init__(
        self, start: ArrayLike, end: ArrayLike, duration: float, blend_time: float
    ) -> None:
        self.start = _vec3("start", start)
        self.end = _vec3("end", end)
        delta = [e - s for s, e in zip(self.start, self.end, strict=True)]
        length = math.sqrt(sum(d * d for d in delta))
        self.profile = SmoothProfile(length, float(duration), float(blend_time))
        self.duration = self.profile.duration
        self._unit = [d / length for d in delta] if length > 0.0 else [0.0, 0.0, 0.0]

    def sample(self, t: float) -> Sample:
        s, v, a = self.profile.evaluate(t)
        (x0, y0, z0), (ux, uy, uz) = self.start, self._unit
        return (
            x0 + s * ux,
            y0 + s * uy,
            z0 + s * uz,
            v * ux,
            v * uy,
            v * uz,
            a * ux,
            a * uy,
            a * uz,
        )

    def sample_array(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        s, v, a = self.profile.evaluate_array(t)
        (x0, y0, z0), (ux, uy, uz) = self.start, self._unit
        return _columns(
            x0 + s * ux, y0 + s * uy, z0 + s * uz,
            v * ux, v * uy, v * uz,
            a * ux, a * uy, a * uz,
            n=t.size,
        )  # fmt: skip


class Circle:
    """Rest-to-rest arc in the horizontal plane ``z = center[2]``.

    Parameters
    ----------
    center : (3,) array_like
        Centre of the circle [m].
    radius : float
        Radius [m], > 0.
    start_angle : float
        Polar angle of the start point about the centre [rad] (0: +x side).
    sweep : float
        Signed angle travelled [rad]: ``2 pi`` is one counter-clockwise loop.
    duration, blend_time : float
        As for :class:`SmoothProfile`.
    """

    def __init__(
        self,
        center: ArrayLike,
        radius: float,
        start_angle: float,
        sweep: float,
        duration: float,
        blend_time: float,
    ) -> None:
        self.center = _vec3("center", center)
        if not (math.isfinite(radius) and radius > 0.0):
            raise ValueError(f"radius must be finite and > 0, got {radius!r}")
        if not (math.isfinite(start_angle) and math.isfinite(sweep)):
            raise ValueError("start_angle and sweep must be finite")
        self.radius = float(radius)
        self.start_angle = float(start_angle)
        self._dir = 1.0 if sweep >= 0.0 else -1.0
        self.profile = SmoothProfile(abs(sweep) * radius, float(duration), float(blend_time))
        self.duration = self.profile.duration
        self.end = self.sample(self.duration)[:3]

    def sample(self, t: float) -> Sample:
        s, v, a = self.profile.evaluate(t)
        R, k = self.radius, self._dir
        ang = self.start_angle + k * s / R
        c, sn = math.cos(ang), math.sin(ang)
        w = k * v / R  # angular rate
        al = k * a / R  # angular acceleration
        cx, cy, cz = self.center
        return (
            cx + R * c,
            cy + R * sn,
            cz,
            -R * sn * w,
            R * c * w,
            0.0,
            -R * (c * w * w + sn * al),
            R * (-sn * w * w + c * al),
            0.0,
        )

    def sample_array(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        s, v, a = self.profile.evaluate_array(t)
        R, k = self.radius, self._dir
        ang = self.start_angle + k * s / R
        c, sn = _math_map(math.cos, ang), _math_map(math.sin, ang)
        w = k * v / R
        al = k * a / R
        cx, cy, cz = self.center
        return _columns(
            cx + R * c, cy + R * sn, cz,
            -R * sn * w, R * c * w, 0.0,
            -R * (c * w * w + sn * al), R * (-sn * w * w + c * al), 0.0,
            n=t.size,
        )  # fmt: skip


class PiecewiseTrajectory:
    """Segments flown one after another; each must start where the previous one ended."""

    def __init__(self, start: ArrayLike, segments: Sequence[Hold | Line | Circle]) -> None:
        if not segments:
            raise ValueError("a trajectory needs at least one segment")
        self.start = _vec3("start", start)
        point = self.start
        self.segments = list(segments)
        self._t0: list[float] = []
        t = 0.0
        for i, seg in enumerate(self.segments):
            first = seg.sample(0.0)[:3]
            if max(abs(a - b) for a, b in zip(first, point, strict=True)) > 1e-9:
                raise ValueError(f"segment {i} starts at {first}, not at {point}")
            self._t0.append(t)
            t += seg.duration
            point = seg.sample(seg.duration)[:3]
        self._duration = t

    @property
    def duration(self) -> float:
        return self._duration

    def sample(self, t: float) -> Sample:
        i = max(0, bisect.bisect_right(self._t0, t) - 1)
        return self.segments[i].sample(t - self._t0[i])

    def sample_array(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty((t.size, 9))
        if t.size > 1 and not np.all(t[1:] >= t[:-1]):  # unsorted (or NaN): segment by segment
            index = np.maximum(np.searchsorted(self._t0, t, side="right") - 1, 0)
            for i, seg in enumerate(self.segments):
                mask = index == i
                if mask.any():
                    out[mask] = seg.sample_array(t[mask] - self._t0[i])
            return out
        # Sorted times (a flight's): each segment's samples are one slice, the same split as
        # the masks' (segment i takes t0[i] <= t < t0[i + 1], the first also what is before).
        cuts = np.searchsorted(t, self._t0[1:], side="left").tolist()
        for i, (a, b) in enumerate(zip([0, *cuts], [*cuts, t.size], strict=True)):
            if b > a:
                out[a:b] = self.segments[i].sample_array(t[a:b] - self._t0[i])
        return out


def paper_trajectory(
    altitude: float = 5.0,
    straight_length: float = 24.0,
    radius: float = 6.0,
) -> PiecewiseTrajectory:
    """The trajectory of the paper's Fig. 3, 100 s long.

    Timeline: 2 s landed; take-off to ``altitude`` (10 s); hover (3 s); straight flight of
    ``straight_length`` along +x (12 s, peak acceleration 2.8 m/s^2 with the defaults, about a
    16 deg tilt: beyond Table II's 14 deg, so the hover-to-straight transitions exercise the
    bounds as in the paper's Fig. 6); one counter-clockwise circular loop of ``radius`` entered
    and left at the same point (36 s); hover (2 s); straight flight of ``straight_length``
    along +x (12 s); hover (8 s); landing at ``(2 straight_length, 0, 0)`` (12 s); 3 s landed.
    Each moving segment is rest-to-rest with a continuous-acceleration speed profile.
    """
    if not (altitude > 0.0 and straight_length > 0.0 and radius > 0.0):
        raise ValueError("altitude, straight_length and radius must be > 0")
    h, L = float(altitude), float(straight_length)
    ground = (0.0, 0.0, 0.0)
    top = (0.0, 0.0, h)
    a = (L, 0.0, h)
    b = (2 * L, 0.0, h)
    segments: list[Hold | Line | Circle] = [
        Hold(ground, 2.0),
        Line(ground, top, 10.0, 2.5),
        Hold(top, 3.0),
        Line(top, a, 12.0, 1.2),
        Circle((L, radius, h), radius, -0.5 * math.pi, 2.0 * math.pi, 36.0, 4.0),
        Hold(a, 2.0),
        Line(a, b, 12.0, 1.2),
        Hold(b, 8.0),
        Line(b, (2 * L, 0.0, 0.0), 12.0, 3.0),
        Hold((2 * L, 0.0, 0.0), 3.0),
    ]
    return PiecewiseTrajectory(ground, segments)


class WaypointTrajectory:
    """C2 cubic spline through timed waypoints, at rest at the first and the last one.

    Parameters
    ----------
    times : (n,) array_like
        Strictly increasing times [s], n >= 2; the first is shifted to 0.
    points : (n, 3) array_like
        Positions [m], world frame z up.

    Notes
    -----
    A clamped cubic spline has continuous position, velocity and acceleration (jerk is piecewise
    constant) and passes through every waypoint, but may overshoot between waypoints that are
    close in time; space them to suit the vehicle.
    """

    def __init__(self, times: ArrayLike, points: ArrayLike) -> None:
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        p = np.asarray(points, dtype=np.float64)
        if t.size < 2 or p.shape != (t.size, 3):
            raise ValueError(
                f"need n >= 2 times and an (n, 3) array of points, got {t.shape} and {p.shape}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("waypoint times and positions must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("waypoint times must be strictly increasing")
        _check_extent(t, p)
        self.times = t - t[0]
        self.points = p
        # Imported here: scipy.interpolate costs half a second, and only waypoint paths need it.
        from scipy.interpolate import CubicSpline

        self._spline = CubicSpline(self.times, p, bc_type="clamped")
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)
        self._duration = float(self.times[-1])
        self._check_motion()

    def _check_motion(self) -> None:
        """Refuse a path whose speed or acceleration between waypoints is beyond what the plant,
        the allocators and the log represent (the spline sampled 32 times a segment)."""
        for i in range(len(self.times) - 1):
            ts = np.linspace(self.times[i], self.times[i + 1], 32)
            checks = (("speed", self._d1, MAX_WAYPOINT_SPEED),
                      ("acceleration", self._d2, MAX_WAYPOINT_ACCELERATION))  # fmt: skip
            for what, d, limit in checks:
                peak = float(np.max(np.linalg.norm(d(ts), axis=1)))
                if not peak <= limit:
                    raise ValueError(
                        f"between waypoints {i + 1} and {i + 2} (t = {self.times[i]:g} .. "
                        f"{self.times[i + 1]:g} s) the path's {what} reaches {peak:.3g}, beyond "
                        f"{limit:g} (SI units): space the waypoints further apart in time"
                    )

    @property
    def duration(self) -> float:
        return self._duration

    def sample(self, t: float) -> Sample:
        tc = min(max(t, 0.0), self._duration)
        x, y, z = self._spline(tc).tolist()
        if t < 0.0 or t > self._duration:
            return (x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        vx, vy, vz = self._d1(tc).tolist()
        ax, ay, az = self._d2(tc).tolist()
        return (x, y, z, vx, vy, vz, ax, ay, az)

    def sample_array(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        tc = np.clip(t, 0.0, self._duration)
        out = np.empty((t.size, 9))
        out[:, 0:3] = self._spline(tc)
        out[:, 3:6] = self._d1(tc)
        out[:, 6:9] = self._d2(tc)
        out[(t < 0.0) | (t > self._duration), 3:] = 0.0
        return out


#: What a waypoint path may ask for: positions [m], times [s] (a day), and along the spline
#: speed [m/s] and acceleration [m/s^2]. Beyond them the plant, the allocators' input checks
#: (``MAX_ACCELERATION``) or the flight log (rows per second of flight) cannot follow.
MAX_WAYPOINT_POSITION = 1.0e6
MAX_WAYPOINT_TIME = 86_400.0
MAX_WAYPOINT_SPEED = 1.0e3
MAX_WAYPOINT_ACCELERATION = 1.0e4


def _check_extent(t: NDArray[np.float64], p: NDArray[np.float64]) -> None:
    """Name the first waypoint whose time or position is beyond its limit."""
    for i, (ti, pi) in enumerate(zip(t.tolist(), p.tolist(), strict=True)):
        if abs(ti - t[0]) > MAX_WAYPOINT_TIME:
            raise ValueError(
                f"waypoint {i + 1}: t = {ti:g} s is more than {MAX_WAYPOINT_TIME:g} s after the "
                "first"
            )
        if max(abs(v) for v in pi) > MAX_WAYPOINT_POSITION:
            raise ValueError(
                f"waypoint {i + 1}: position {pi} is beyond {MAX_WAYPOINT_POSITION:g} m"
            )


def load_waypoints(path: str | Path) -> WaypointTrajectory:
    """Read timed waypoints from a TOML or CSV file.

    TOML: an array of tables ``[[waypoint]]`` with ``t`` [s] and ``position = [x, y, z]`` [m].
    CSV: a header row with the columns ``t, x, y, z`` (other columns are ignored).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            with path.open("rb") as fh:
                data = tomllib.load(fh)
            rows = data.get("waypoint")
            if not isinstance(rows, list) or not rows:
                raise ValueError("expected one or more [[waypoint]] tables")
            times = [float(row["t"]) for row in rows]
            points = [[float(v) for v in row["position"]] for row in rows]
        elif suffix == ".csv":
            with path.open(newline="") as fh:
                reader = csv.DictReader(fh)
                fields = {name.strip(): name for name in reader.fieldnames or []}
                missing = {"t", "x", "y", "z"} - fields.keys()
                if missing:
                    raise ValueError(f"missing CSV columns {sorted(missing)}")
                table = [[float(row[fields[c]]) for c in ("t", "x", "y", "z")] for row in reader]
            times = [r[0] for r in table]
            points = [r[1:] for r in table]
        else:
            raise ValueError("waypoint files must end in .toml or .csv")
    except (KeyError, TypeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"cannot read waypoints from {path}: {exc!r}") from exc
    except ValueError as exc:
        raise ValueError(f"cannot read waypoints from {path}: {exc}") from exc
    return WaypointTrajectory(times, points)


class ScaledTrajectory:
    """``trajectory`` flown ``time_scale`` times as fast and ``space_scale`` times as large:
    ``p(t) = s P(t k)``, ``v = s k V``, ``a = s k^2 A`` with ``k = time_scale``, ``s =
    space_scale``. ``space_scale = 1 / time_scale^2`` keeps the accelerations (and so the
    attitudes) of the original, e.g. the paper path in 20 s at 1/25 of its size."""

    def __init__(self, trajectory: Trajectory, time_scale: float, space_scale: float = 1.0):
        if not (time_scale > 0.0 and math.isfinite(time_scale)):
            raise ValueError(f"time_scale must be finite and > 0, got {time_scale!r}")
        if not (space_scale > 0.0 and math.isfinite(space_scale)):
            raise ValueError(f"space_scale must be finite and > 0, got {space_scale!r}")
        self.trajectory = trajectory
        self.k = float(time_scale)
        self.s = float(space_scale)

    @property
    def duration(self) -> float:
        return self.trajectory.duration / self.k

    def sample(self, t: float) -> Sample:
        r = self.trajectory.sample(t * self.k)
        s, sv, sa = self.s, self.s * self.k, self.s * self.k * self.k
        return (
            s * r[0], s * r[1], s * r[2],
            sv * r[3], sv * r[4], sv * r[5],
            sa * r[6], sa * r[7], sa * r[8],
        )  # fmt: skip

    def sample_array(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        r = sample_many(self.trajectory, t * self.k)
        s, sv, sa = self.s, self.s * self.k, self.s * self.k * self.k
        r[:, 0:3] *= s
        r[:, 3:6] *= sv
        r[:, 6:9] *= sa
        return r
