"""The closed loop compiled: ``rtalloc_flight_run`` of ``csrc/rtalloc_flight.c``.

The whole :class:`~rtalloc.sim.simulation.ClosedLoop` (position PID, allocator, attitude PID,
RK4 plant with rotor saturation, motor lag, ground contact, drag, wind, sensors) runs in C,
writing the same log arrays as the Python loop. The Python side prepares, once per flight,
what the loop reads: the trajectory sampled at every control sample, the wind from
:class:`~rtalloc.sim.disturbances.WindField` and the sensor noise from the same seeded numpy
generator the Python loop draws from, in the same order, so both loops fly the same air.

Allocators it runs: the closed form, the saturated closed form, and
:class:`~rtalloc.SQPAllocator` on the native engine (the C loop calls ``rtalloc_solve`` on that
allocator's own problem, settings and warm-start state). Anything else flies in the Python loop
(:func:`loop_for`).
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.analytic import ClosedFormAllocator, SaturatedClosedFormAllocator
from rtalloc.core.native.engine import STATUSES, NativeSQPEngine, available, load_library
from rtalloc.core.params import QuadParams
from rtalloc.core.result import FALLBACK_STATUSES, AllocationStatus
from rtalloc.core.sqp import SQPAllocator
from rtalloc.core.sqp_settings import Engine, engine_of
from rtalloc.core.tilt_limited import TiltLimitedAllocator
from rtalloc.sim.control import AntiWindup, ControllerConfig
from rtalloc.sim.disturbances import SensorModel
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant

_d = ctypes.c_double
_i = ctypes.c_int
_p = ctypes.POINTER(ctypes.c_double)
_v3, _v4 = _d * 3, _d * 4

#: Log status codes (``rtalloc_flight.h``): the C SQP's, then the saturated closed form's.
FLIGHT_STATUSES = (*STATUSES, AllocationStatus.SATURATED)
_STATUS_VALUES = np.array([s.value for s in FLIGHT_STATUSES])
_FALLBACK_CODES = np.array([s in FALLBACK_STATUSES for s in FLIGHT_STATUSES])
CLOSED_FORM, SATURATED, SQP, TILT_LIMITED = 0, 1, 2, 3
#: ``enum rtalloc_flight_anti_windup``, by ``AntiWindup``.
ANTI_WINDUP = {AntiWindup.CONDITIONAL: 0, AntiWindup.BACK_CALCULATION: 1}
DONE, CRASHED, BAD_INPUT = 0, 1, 2
MAX_DELAY = 100
#: Samples of one native flight (the C loop counts them in an ``int``).
_MAX_SAMPLES = 2**31 - 1


class Flight(ctypes.Structure):
    """``rtalloc_flight``; the layout is checked against C by ``tests/test_native_build.py``."""

    _fields_ = [
        *((n, _d) for n in ("mass", "g", "thrust_factor", "lb", "drag_factor", "Ixx", "Iyy")),
        *((n, _d) for n in ("Izz", "rotor_inertia", "w2_min", "w2_max", "physics_dt", "inv_tm")),
        ("c1", _d),
        ("c2", _d),
        ("ground", _i),
        ("inertia", _v3),
        *((n, _v3) for n in ("pos_kp", "pos_ki", "pos_kd", "pos_limit")),
        ("control_period", _d),
        *((n, _v3) for n in ("att_kp", "att_ki", "att_kd", "att_limit")),
        ("attitude_period", _d),
        ("n_att", _i),
        ("n_phys", _i),
        ("saturation_tolerance", _d),
        ("anti_windup", _i),
        ("tracking_gain", _v3),
        ("allocator", _i),
        ("alloc_mass", _d),
        ("alloc_g", _d),
        ("yaw", _d),
        ("lower", _v4),
        ("upper", _v4),
        ("rate", _v4),
        ("tilt_max", _d),
        ("problem", ctypes.c_void_p),
        ("settings", ctypes.c_void_p),
        ("state", ctypes.c_void_p),
        ("zeta0", _v4),
        ("x0", _d * 16),
        ("n", _i),
        ("ring", _i),
        ("ref", _p),
        ("wind", _p),
        ("noise", _p),
        *((n, _d) for n in ("position_noise", "velocity_noise", "attitude_noise", "rate_noise")),
        *((n, _v3) for n in ("position_bias", "velocity_bias", "attitude_bias", "rate_bias")),
        ("delay_samples", _i),
    ]


#: The log arrays the C loop writes (``rtalloc_flight_log``), in the struct's order.
LOG_POINTERS = ("t", "position", "velocity", "position_ref", "velocity_ref", "attitude",
                "body_rates", "zeta", "tau", "controls", "rotor_speeds", "residual",
                "solve_time", "iterations", "qp_iterations")  # fmt: skip


class FlightLog(ctypes.Structure):
    """``rtalloc_flight_log``: pointers into the caller's arrays."""

    _fields_ = [*((n, _p) for n in LOG_POINTERS), ("status", ctypes.POINTER(ctypes.c_int))]


class FlightState(ctypes.Structure):
    """``rtalloc_flight_state``: what the loop carries between samples."""

    _fields_ = [
        ("x", _d * 16),
        ("xi", _d * 17),
        ("stale", _i),
        ("cmd", _v4),
        ("wind", _v3),
        ("rotors_saturated", _i),
        ("landed", _i),
        ("zeta", _v4),
        ("pos_int", _v3),
        ("att_int", _v3),
        ("saturated", _i),
        ("excess", _v3),
        ("line", (_d * 6) * (MAX_DELAY + 1)),
        ("line_len", _i),
        ("line_head", _i),
        ("k", _i),
    ]


def unsupported(allocator: AllocatorBase) -> str | None:
    """Why the compiled loop cannot fly ``allocator`` (None: it can)."""
    if isinstance(
        allocator, ClosedFormAllocator | SaturatedClosedFormAllocator | TiltLimitedAllocator
    ):
        return None
    if isinstance(allocator, SQPAllocator):
        if isinstance(allocator.implementation, NativeSQPEngine):
            return None
        return "an SQP allocator on the Python engine"
    return f"the allocator {type(allocator).__name__}"


def loop_for(engine: Engine | str, allocator: AllocatorBase) -> Engine:
    """The loop that flies: ``native`` (ValueError when it cannot), ``python``, or for
    ``auto`` native when the extension is installed and runs this allocator."""
    kind = engine_of(engine)
    if kind is Engine.PYTHON:
        return Engine.PYTHON
    reason = None if available() else "the native extension is not installed"
    reason = reason or unsupported(allocator)
    if reason is None:
        return Engine.NATIVE
    if kind is Engine.NATIVE:
        raise ValueError(f"the native loop cannot fly {reason}")
    return Engine.PYTHON


def _array(a: NDArray[np.float64] | None) -> ctypes._Pointer | None:
    return None if a is None else a.ctypes.data_as(_p)


class NativeFlight:
    """One flight for the compiled loop: its inputs (kept alive here) and its state.

    ``ref`` (n x 9), ``wind`` (n x 3 or None) and ``noise`` (n x (6 + 6 n_att) or None) are
    what :class:`~rtalloc.sim.simulation.ClosedLoop` computes or draws sample by sample. With
    ``samples`` larger than ``len(ref)``, the inputs and the log are rolling buffers of
    ``len(ref)`` rows (:attr:`ring`): sample k is row ``k % ring``, and the caller refills the
    inputs and drains the log as the flight goes (``rtalloc run``).
    """

    def __init__(
        self,
        allocator: AllocatorBase,
        plant: tuple[QuadParams, PlantConfig],
        controller: ControllerConfig,
        periods: tuple[float, float],
        x0: list[float],
        ref: NDArray[np.float64],
        wind: NDArray[np.float64] | None = None,
        noise: NDArray[np.float64] | None = None,
        sensors: SensorModel | None = None,
        samples: int | None = None,
    ) -> None:
        """``plant``: the plant's vehicle and options; ``periods``: the control and attitude
        periods [s]; the controllers and the allocator fly ``allocator.params``; ``samples``:
        the flight's length when the arrays are rolling buffers (default: ``len(ref)``)."""
        reason = unsupported(allocator)
        if reason is not None:
            raise ValueError(f"the native loop cannot fly {reason}")
        self.lib = load_library()
        self.lib.rtalloc_flight_start.restype = ctypes.c_int
        self.lib.rtalloc_flight_run.restype = ctypes.c_int
        self.lib.rtalloc_flight_hold.restype = ctypes.c_int
        self._run = self.lib.rtalloc_flight_run
        self.ref = np.ascontiguousarray(ref, dtype=np.float64)
        self.wind = None if wind is None else np.ascontiguousarray(wind, dtype=np.float64)
        self.noise = None if noise is None else np.ascontiguousarray(noise, dtype=np.float64)
        self.allocator = allocator
        self.codes = np.zeros(len(self.ref), dtype=np.intc)
        f = self.flight = Flight()
        self._plant(f, *plant)
        self._controllers(f, allocator.params, controller, *periods)
        self._allocator(f, allocator)
        f.x0[:] = [*x0, *([0.0] * (16 - len(x0)))]
        rows = len(self.ref)
        #: Rows of the rolling buffers (0: none, row k is sample k).
        self.ring = 0 if samples is None or samples <= rows else rows
        if samples is not None and not 0 <= samples <= _MAX_SAMPLES:
            raise ValueError(f"a native flight has at most {_MAX_SAMPLES:,} samples, got {samples}")
        f.n = rows if self.ring == 0 else int(samples)  # type: ignore[arg-type]
        f.ring = self.ring
        f.ref = _array(self.ref)
        f.wind = _array(self.wind)
        f.noise = _array(self.noise)
        if sensors is not None:
            f.position_noise, f.velocity_noise = sensors.position_noise, sensors.velocity_noise
            f.attitude_noise, f.rate_noise = sensors.attitude_noise, sensors.rate_noise
            f.position_bias[:] = sensors.position_bias
            f.velocity_bias[:] = sensors.velocity_bias
            f.attitude_bias[:] = sensors.attitude_bias
            f.rate_bias[:] = sensors.rate_bias
            f.delay_samples = sensors.delay_samples
        self.state = FlightState()
        if self.lib.rtalloc_flight_start(ctypes.byref(f), ctypes.byref(self.state)) != 0:
            raise ValueError("the native loop refused this flight's configuration")

    @staticmethod
    def _plant(f: Flight, p: QuadParams, plant_cfg: PlantConfig) -> None:
        """The plant's vehicle and options, computed as QuadrotorPlant computes them."""
        f.mass, f.g, f.thrust_factor = p.mass, p.g, p.thrust_factor
        f.lb = p.arm_length * p.thrust_factor
        f.drag_factor = p.drag_factor
        f.Ixx, f.Iyy, f.Izz, f.rotor_inertia = p.Ixx, p.Iyy, p.Izz, p.rotor_inertia
        f.w2_min, f.w2_max = p.rotor_speed_min**2, p.rotor_speed_max**2
        f.physics_dt = plant_cfg.physics_dt
        tm = plant_cfg.motor_time_constant
        f.inv_tm = 0.0 if tm == 0.0 else 1.0 / tm
        f.c1 = plant_cfg.drag_linear / p.mass
        f.c2 = plant_cfg.drag_quadratic / p.mass
        f.ground = int(plant_cfg.ground)

    @staticmethod
    def _controllers(
        f: Flight, p: QuadParams, ctrl: ControllerConfig, control: float, attitude: float
    ) -> None:
        f.inertia[:] = (p.Ixx, p.Iyy, p.Izz)
        for prefix, gains in (("pos", ctrl.position), ("att", ctrl.attitude)):
            getattr(f, f"{prefix}_kp")[:] = gains.kp
            getattr(f, f"{prefix}_ki")[:] = gains.ki
            getattr(f, f"{prefix}_kd")[:] = gains.kd
            getattr(f, f"{prefix}_limit")[:] = gains.integral_limit
        f.control_period, f.attitude_period = control, attitude
        f.n_att = round(control / attitude)
        f.n_phys = round(attitude / f.physics_dt)
        f.saturation_tolerance = ctrl.saturation_tolerance
        f.anti_windup = ANTI_WINDUP[ctrl.anti_windup]
        f.tracking_gain[:] = ctrl.tracking_gains()

    def _allocator(self, f: Flight, allocator: AllocatorBase) -> None:
        f.zeta0[:] = allocator.hover_zeta().tolist()
        f.alloc_mass, f.alloc_g = allocator.params.mass, allocator.params.g
        if isinstance(allocator, SQPAllocator):
            native = allocator.implementation
            assert isinstance(native, NativeSQPEngine)
            f.allocator = SQP
            f.problem = ctypes.addressof(native.problem)
            f.settings = ctypes.addressof(native.settings)
            f.state = ctypes.addressof(native.state)
            return
        assert allocator.yaw is not None
        f.yaw = allocator.yaw
        if isinstance(allocator, SaturatedClosedFormAllocator | TiltLimitedAllocator):
            assert allocator.bounds is not None
            f.allocator = SATURATED
            if isinstance(allocator, TiltLimitedAllocator):
                f.allocator = TILT_LIMITED
                f.tilt_max = allocator.tilt_max
            f.lower[:] = allocator.bounds.lower.tolist()
            f.upper[:] = allocator.bounds.upper.tolist()
            f.rate[:] = allocator.bounds.rate.tolist()
        else:
            f.allocator = CLOSED_FORM

    def attach(self, arrays: dict[str, NDArray]) -> None:
        """Log into ``arrays`` (a ``LogRecorder``'s, at least ``n`` rows; row k = sample
        k), from now on."""
        self.arrays = arrays
        self._log = FlightLog(
            *(arrays[name].ctypes.data_as(_p) for name in LOG_POINTERS),
            self.codes.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
        )
        self._end = ctypes.c_int(0)
        self._refs = (ctypes.byref(self.flight), ctypes.byref(self.state), ctypes.byref(self._log))

    def run(self, k_end: int, budget: float = math.inf) -> tuple[int, int]:
        """Fly up to sample ``k_end``, each allocation within ``budget`` seconds; returns
        ``(samples flown, end code)``. Status strings and fallback flags are filled here."""
        arrays = self.arrays
        k_begin = self.state.k
        f, st, log = self._refs
        flown = self._run(f, st, log, k_end, ctypes.c_double(budget), ctypes.byref(self._end))
        end = self._end
        rows: slice | NDArray[np.intp] = slice(k_begin, k_begin + flown)
        if self.ring:
            rows = np.arange(k_begin, k_begin + flown) % self.ring
        codes = self.codes[rows]
        arrays["status"][rows] = _STATUS_VALUES[codes]
        arrays["fallback"][rows] = _FALLBACK_CODES[codes]
        return flown, int(end.value)

    def hold(self, samples: int) -> None:
        """:meth:`~rtalloc.ClosedLoop.hold`: fly ``samples`` periods on the held reference,
        unlogged."""
        f, st, _ = self._refs
        if self.lib.rtalloc_flight_hold(f, st, samples) != 0:
            raise ValueError("holding a flight with sensor noise is not supported")


def is_finite_state(x: list[float]) -> bool:
    """Every entry of a plant state is finite (the loops stop a flight that is not)."""
    return all(map(math.isfinite, x))


class NativePlant:
    """:class:`~rtalloc.sim.plant.QuadrotorPlant` in C (the same code the compiled loop flies):
    the interface the SITL peer uses, the same bits as the Python plant."""

    def __init__(self, params: QuadParams, config: PlantConfig | None = None) -> None:
        self.params = params
        self.config = config if config is not None else PlantConfig()
        self.lib = load_library()
        for name in ("rtalloc_plant_reset", "rtalloc_plant_command", "rtalloc_plant_steps"):
            getattr(self.lib, name).restype = None
        self._flight = Flight()
        NativeFlight._plant(self._flight, params, self.config)
        self._state = FlightState()
        self._refs = (ctypes.byref(self._flight), ctypes.byref(self._state))
        self.time = 0.0
        self.reset()

    def reset(self, state: ArrayLike | None = None, time: float = 0.0) -> None:
        """As :meth:`~rtalloc.QuadrotorPlant.reset` (checked the same way)."""
        checker = QuadrotorPlant(self.params, self.config, state)
        x = (_d * 16)(*checker.state_values())
        self.lib.rtalloc_plant_reset(*self._refs, x)
        self.time = float(time)

    def state_values(self) -> list[float]:
        """The 16-entry state (a copy)."""
        return list(self._state.x)

    @property
    def state(self) -> NDArray[np.float64]:
        return np.array(self._state.x)

    @property
    def on_ground(self) -> bool:
        return bool(self._state.landed)

    @property
    def rotors_saturated(self) -> bool:
        return bool(self._state.rotors_saturated)

    @property
    def wind(self) -> tuple[float, float, float]:
        w = self._state.wind
        return (w[0], w[1], w[2])

    @wind.setter
    def wind(self, value: tuple[float, float, float]) -> None:
        self._state.wind[:] = [float(v) for v in value]

    def set_command(self, u1: float, u2: float, u3: float, u4: float) -> None:
        c = ctypes.c_double
        self.lib.rtalloc_plant_command(*self._refs, c(u1), c(u2), c(u3), c(u4))

    def step(self) -> None:
        self.steps(1)

    def steps(self, n: int) -> None:
        """``n`` RK4 steps of ``config.physics_dt`` (one call)."""
        self.lib.rtalloc_plant_steps(*self._refs, n)
        self.time += n * self.config.physics_dt

    def applied_wrench(self) -> tuple[float, float, float, float]:
        w = self._state.x
        b, lb, d = self._flight.thrust_factor, self._flight.lb, self._flight.drag_factor
        a1, a2, a3, a4 = w[12] * w[12], w[13] * w[13], w[14] * w[14], w[15] * w[15]
        return (b * (a1 + a2 + a3 + a4), lb * (a4 - a2), lb * (a3 - a1), d * (a2 - a1 + a4 - a3))


def make_plant(
    params: QuadParams, config: PlantConfig, engine: Engine | str = Engine.AUTO
) -> QuadrotorPlant | NativePlant:
    """The plant for ``engine``: :class:`NativePlant` (native, or auto where the extension is
    installed) or :class:`~rtalloc.sim.plant.QuadrotorPlant` (python, or auto without it)."""
    kind = engine_of(engine)
    if kind is Engine.NATIVE or (kind is Engine.AUTO and available()):
        return NativePlant(params, config)
    return QuadrotorPlant(params, config)
