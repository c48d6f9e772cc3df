"""What the real world adds to the paper's nominal flight: wind, drag, model error, sensors.

Everything here is off by default (:class:`Disturbances` with no fields set flies the paper's
case unchanged) and reproducible from a seed.

Wind (world frame, z up) = a constant mean + Dryden turbulence + discrete 1-cosine gusts:

* :class:`DrydenTurbulence` follows MIL-F-8785C's low-altitude model (h < 1000 ft): with
  ``W20`` the wind speed at 20 ft (light 15 kt, moderate 30 kt, severe 45 kt),
  ``sigma_w = 0.1 W20``, ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``,
  ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2`` (h and L in feet, h at least
  10 ft). Turbulence is frozen and carried past the vehicle at ``V`` (Taylor), the mean wind
  speed or at least 1 m/s, so the filters are time-invariant: the longitudinal component
  (along the mean wind) is the first-order Dryden form, autocorrelation
  ``sigma^2 exp(-V tau / L)``; the lateral and vertical ones the second-order form,
  ``sigma^2 (1 - V tau / (2 L)) exp(-V tau / L)``. Each is discretised exactly at the sample
  time (matrix exponential and Van Loan's integral for the noise covariance) and scaled so that
  its stationary variance is exactly ``sigma^2``.
* :class:`Gust`: ``v(t) = A/2 (1 - cos(2 pi (t - t0) / d))`` for ``t0 <= t <= t0 + d``.

Drag acts in the plant (:class:`rtalloc.sim.plant.PlantConfig` ``drag_linear``,
``drag_quadratic``) on the velocity relative to the air: ``F = -(c1 + c2 |v_rel|) v_rel``.
Model error: the plant flies :attr:`Disturbances.plant_params` (and its own motor lag) while
the controllers and the allocator keep the nominal parameters. :class:`SensorModel` adds
Gaussian noise and a constant bias to what the loops measure, position and velocity at the
control rate (optionally delayed by whole samples), attitude and body rates at the attitude
rate.
"""

from __future__ import annotations

import ctypes
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.params import QuadParams

FT = 0.3048  # m
KNOT = 0.514444  # m/s
#: W20 of MIL-F-8785C's turbulence intensities [m/s].
INTENSITY_W20 = {"light": 15 * KNOT, "moderate": 30 * KNOT, "severe": 45 * KNOT}


def dryden_scales(w20: float, altitude: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(sigma [u, v, w] in m/s, L [u, v, w] in m)`` of MIL-F-8785C at ``altitude`` [m]."""
    h = max(altitude / FT, 10.0)
    k = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20
    sigma_uv = sigma_w / k**0.4
    L_uv = h / k**1.2 * FT
    return np.array([sigma_uv, sigma_uv, sigma_w]), np.array([L_uv, L_uv, h * FT])


def _discretise(A: NDArray[np.float64], B: NDArray[np.float64], dt: float):
    """Exact ``(Phi, Q_d)`` of ``x' = A x + B n`` with unit white noise ``n`` (Van Loan)."""
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    E = expm(M * dt)
    Phi = E[n:, n:].T
    Q = Phi @ E[:n, n:]
    return Phi, 0.5 * (Q + Q.T)


class _ShapingFilter:
    """A Dryden shaping filter, discretised exactly and scaled to stationary variance sigma^2."""

    def __init__(self, order: int, sigma: float, T: float, dt: float) -> None:
        if order == 1:
            A = np.array([[-1.0 / T]])
            B = np.array([[1.0]])
            C = np.array([1.0])
        else:  # (1 + sqrt(3) T s) / (1 + T s)^2
            A = np.array([[0.0, 1.0], [-1.0 / T**2, -2.0 / T]])
            B = np.array([[0.0], [1.0]])
            C = np.array([1.0 / T**2, math.sqrt(3.0) / T])
        self.Phi, Q = _discretise(A, B, dt)
        # Stationary covariance P = Phi P Phi' + Q, then scale the output to variance sigma^2.
        from scipy.linalg import solve_discrete_lyapunov

        P = solve_discrete_lyapunov(self.Phi, Q)
        self.C = C * (sigma / math.sqrt(float(C @ P @ C)))
        self.L = np.linalg.cholesky(Q + 1e-300 * np.eye(len(C)))
        self.P = P

    def start(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A state drawn from the stationary distribution (no start-up transient)."""
        return np.linalg.cholesky(self.P + 1e-300 * np.eye(len(self.C))) @ rng.standard_normal(
            len(self.C)
        )


@dataclass(frozen=True)
class DrydenTurbulence:
    """MIL-F-8785C low-altitude turbulence (see the module docstring).

    Attributes
    ----------
    w20 : float
        Wind speed at 20 ft [m/s] (see :data:`INTENSITY_W20`), the intensity.
    altitude : float
        Altitude the scales are taken at [m].
    airspeed : float
        Speed at which the frozen field passes the vehicle [m/s] (at least 1).
    """

    w20: float
    altitude: float = 5.0
    airspeed: float = 1.0

    def scales(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return dryden_scales(self.w20, self.altitude)


@dataclass(frozen=True)
class Gust:
    """A discrete 1-cosine gust: ``amplitude`` [m/s, world xyz] over ``duration`` from
    ``start`` [s]."""

    start: float
    duration: float
    amplitude: tuple[float, float, float]

    def velocity(self, t: float) -> tuple[float, float, float]:
        s = (t - self.start) / self.duration
        if not 0.0 <= s <= 1.0:
            return (0.0, 0.0, 0.0)
        k = 0.5 * (1.0 - math.cos(2.0 * math.pi * s))
        a = self.amplitude
        return (k * a[0], k * a[1], k * a[2])

    def velocities(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`velocity` at each time of ``t``, shape (len(t), 3)."""
        s = (t - self.start) / self.duration
        k = np.where((s >= 0.0) & (s <= 1.0), 0.5 * (1.0 - np.cos(2.0 * np.pi * s)), 0.0)
        return k[:, None] * np.asarray(self.amplitude, dtype=float)


def _shaping_filter() -> Any:
    """``rtalloc_shaping_filter`` of the native extension, or None without it."""
    global _SHAPING
    if _SHAPING is None:
        from rtalloc.core.native.engine import available, load_library

        _SHAPING = False
        if available():
            fn = load_library().rtalloc_shaping_filter
            fn.restype = None
            _SHAPING = fn
    return _SHAPING or None


_SHAPING: Any = None


class WindField:
    """Mean wind + turbulence + gusts, sampled at a fixed period (world frame, z up).

    ``velocity(k)`` gives the wind at sample ``k`` (time ``k * dt``) and ``samples(n)`` the
    first ``n`` as an array; both read one sequence, generated in blocks as far as asked (the
    Python and the compiled loop fly the same air). The random stream: the filters' stationary
    start states, then per sample the filters' white noise in filter order.
    """

    def __init__(
        self,
        mean: tuple[float, float, float] = (0.0, 0.0, 0.0),
        turbulence: DrydenTurbulence | None = None,
        gusts: tuple[Gust, ...] = (),
        dt: float = 0.01,
        seed: int = 0,
    ) -> None:
        self.mean = np.asarray(mean, dtype=float)
        self.gusts = gusts
        self.dt = dt
        self.rng = np.random.default_rng(seed)
        self._filters: list[_ShapingFilter] = []
        self._states: list[list[float]] = []
        # Turbulence axes: u along the horizontal mean wind (x if calm), v across, w up.
        h = self.mean[:2]
        speed = float(np.hypot(*h))
        e_u = np.array([h[0], h[1], 0.0]) / speed if speed > 1e-9 else np.array([1.0, 0.0, 0.0])
        self._axes = np.column_stack([e_u, [-e_u[1], e_u[0], 0.0], [0.0, 0.0, 1.0]])
        if turbulence is not None and turbulence.w20 > 0.0:
            sigma, L = turbulence.scales()
            V = max(turbulence.airspeed, speed, 1.0)
            for i, order in enumerate((1, 2, 2)):
                f = _ShapingFilter(order, float(sigma[i]), float(L[i]) / V, dt)
                self._filters.append(f)
                self._states.append(f.start(self.rng).tolist())
        self._block = np.empty((0, 3))
        #: Run the filters in C when the native extension is there (same bits as Python).
        self.native = True

    def velocity(self, k: int) -> tuple[float, float, float]:
        w = self.samples(k + 1)[k]
        return (float(w[0]), float(w[1]), float(w[2]))

    def samples(self, n: int) -> NDArray[np.float64]:
        """The wind at samples ``0 .. n-1``, shape (n, 3) (a view: do not modify)."""
        have = len(self._block)
        if n > have:
            grow = max(n, 2 * have, 256)
            t: NDArray[np.float64] = np.arange(have, grow, dtype=np.float64) * self.dt
            w = self.mean + self._turbulence(have, grow) @ self._axes.T
            for g in self.gusts:
                w = w + g.velocities(t)
            self._block = np.concatenate([self._block, w])
        return self._block[:n]

    def _turbulence(self, begin: int, end: int) -> NDArray[np.float64]:
        """Turbulence [u, v, w] at samples ``begin .. end-1``: each filter's state advances
        one sample per sample after the first, driven by 5 normals per sample (1, 2, 2 in
        filter order). In C where the native extension is installed, else in plain floats:
        the same operations, the same bits (``tests/test_disturbances.py``)."""
        out = np.zeros((end - begin, 3))
        if not self._filters:
            return out
        steps = end - max(begin, 1)
        noise = self.rng.standard_normal((max(steps, 0), 5))
        if self.native and _shaping_filter() is not None:
            return self._turbulence_native(begin, end, noise, out)
        return self._turbulence_python(begin, end, noise.tolist())

    def _turbulence_native(
        self, begin: int, end: int, noise: NDArray[np.float64], out: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        run = _shaping_filter()
        assert run is not None
        column = 0
        p = ctypes.POINTER(ctypes.c_double)
        for i, f in enumerate(self._filters):
            m = len(f.C)
            x = np.array(self._states[i], dtype=np.float64)
            Phi, L = np.ascontiguousarray(f.Phi), np.ascontiguousarray(f.L)
            C = np.ascontiguousarray(f.C, dtype=np.float64)
            arrays = (Phi, L, C, x, noise)
            pointers = [a.ctypes.data_as(p) for a in arrays]
            run(begin, end, m, *pointers[:4], pointers[4], column, out[:, i:].ctypes.data_as(p), 3)
            self._states[i] = x.tolist()
            column += m
        return out

    def _turbulence_python(
        self, begin: int, end: int, noise: list[list[float]]
    ) -> NDArray[np.float64]:
        out = np.zeros((end - begin, 3))
        filters = [(f.Phi.tolist(), f.L.tolist(), f.C.tolist()) for f in self._filters]
        rows = out.tolist()
        j = 0
        for k in range(begin, end):
            row = rows[k - begin]
            column = 0
            for i, (Phi, L, C) in enumerate(filters):
                x = self._states[i]
                m = len(C)
                if k > 0:
                    e = noise[j][column : column + m]
                    if m == 1:
                        x = [Phi[0][0] * x[0] + L[0][0] * e[0]]
                    else:
                        x = [
                            Phi[0][0] * x[0] + Phi[0][1] * x[1] + (L[0][0] * e[0] + L[0][1] * e[1]),
                            Phi[1][0] * x[0] + Phi[1][1] * x[1] + (L[1][0] * e[0] + L[1][1] * e[1]),
                        ]
                    self._states[i] = x
                column += m
                row[i] = C[0] * x[0] + (C[1] * x[1] if m == 2 else 0.0)
            if k > 0:
                j += 1
        return np.array(rows)


@dataclass(frozen=True)
class SensorModel:
    """Noise (standard deviations) and constant biases of what the loops measure.

    Position [m] and velocity [m/s] per axis at the control rate, optionally ``delay_samples``
    control samples old; attitude [rad] and body rates [rad/s] per axis at the attitude rate.
    """

    position_noise: float = 0.0
    velocity_noise: float = 0.0
    attitude_noise: float = 0.0
    rate_noise: float = 0.0
    position_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rate_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_samples: int = 0

    def __post_init__(self) -> None:
        for name in ("position_noise", "velocity_noise", "attitude_noise", "rate_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not (0 <= self.delay_samples <= 100):
            raise ValueError(f"delay_samples must be in [0, 100], got {self.delay_samples!r}")


class Sensors:
    """A :class:`SensorModel` with its random stream and delay line."""

    def __init__(self, model: SensorModel, seed: int = 0) -> None:
        self.model = model
        self.rng = np.random.default_rng(seed)
        self._line: deque[tuple[list[float], list[float]]] = deque()

    def position_velocity(self, x: list[float]) -> tuple[list[float], list[float]]:
        m = self.model
        n = self.rng.standard_normal(6)
        pos = [x[i] + m.position_bias[i] + m.position_noise * n[i] for i in range(3)]
        vel = [x[3 + i] + m.velocity_bias[i] + m.velocity_noise * n[3 + i] for i in range(3)]
        if m.delay_samples == 0:
            return pos, vel
        self._line.append((pos, vel))
        if len(self._line) > m.delay_samples + 1:
            self._line.popleft()
        return self._line[0]

    def attitude_rates(self, x: list[float]) -> tuple[list[float], list[float]]:
        m = self.model
        n = self.rng.standard_normal(6)
        att = [x[6 + i] + m.attitude_bias[i] + m.attitude_noise * n[i] for i in range(3)]
        rates = [x[9 + i] + m.rate_bias[i] + m.rate_noise * n[3 + i] for i in range(3)]
        return att, rates


@dataclass(frozen=True)
class Disturbances:
    """Everything that makes a flight differ from the paper's nominal one (all off by default).

    Attributes
    ----------
    wind_mean : tuple
        Constant wind [m/s, world xyz].
    turbulence : DrydenTurbulence, optional
    gusts : tuple of Gust
    plant_params : QuadParams, optional
        The vehicle the plant flies (model error); the controllers keep the nominal one.
    motor_time_constant : float, optional
        The plant's motor lag [s] (overrides the simulation's).
    drag_linear, drag_quadratic : float
        Drag coefficients of the plant [N s/m, N s^2/m^2].
    sensors : SensorModel, optional
    initial_offset : tuple
        Added to the initial position [m], velocity [m/s] and attitude [rad] (9 values; the
        vehicle starts airborne when the offset lifts it).
    seed : int
        Seed of the turbulence and the sensor noise.
    """

    wind_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: DrydenTurbulence | None = None
    gusts: tuple[Gust, ...] = ()
    plant_params: QuadParams | None = None
    motor_time_constant: float | None = None
    drag_linear: float = 0.0
    drag_quadratic: float = 0.0
    sensors: SensorModel | None = None
    initial_offset: tuple[float, ...] = field(default=(0.0,) * 9)
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.initial_offset) != 9:
            raise ValueError("initial_offset needs 9 values (position, velocity, attitude)")
        if not all(math.isfinite(v) for v in (*self.wind_mean, *self.initial_offset)):
            raise ValueError("wind_mean and initial_offset must be finite")
        for name in ("drag_linear", "drag_quadratic"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")

    @property
    def has_wind(self) -> bool:
        return bool(any(self.wind_mean) or self.turbulence is not None or self.gusts)

    def wind_field(self, dt: float) -> WindField | None:
        if not self.has_wind:
            return None
        return WindField(self.wind_mean, self.turbulence, self.gusts, dt, seed=self.seed)

    def sensor_stream(self) -> Sensors | None:
        return None if self.sensors is None else Sensors(self.sensors, seed=self.seed + 1)
