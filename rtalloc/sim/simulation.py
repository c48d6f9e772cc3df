"""The closed loop of the paper's Fig. 2 on the internal plant, at three fixed rates.

Per control sample (default 100 Hz): the trajectory gives ``p_r, v_r, a_r``; the position PID
(eq 21) turns the error into ``tau``; the allocator turns ``tau`` into
``zeta = [phi_r, theta_r, psi_r, U1]`` starting from the previous sample's ``zeta``. Per attitude
sample (default 500 Hz) the attitude PID (eq 28) turns the angle errors into ``U2..U4``; the
wrench ``U1..U4`` is held over the physics steps (default 1 kHz RK4) of the plant (eqs 1-3).

:class:`ClosedLoop` holds that state and advances one control sample at a time, so the same code
runs as fast as possible here (:func:`simulate`) and against the wall clock in a real-time loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.inputs import MAX_ACCELERATION, is_acceleration
from rtalloc.core.params import QuadParams
from rtalloc.core.result import AllocationResult
from rtalloc.core.sqp_settings import Engine
from rtalloc.sim.control import (
    AntiWindup,
    AttitudeController,
    ControllerConfig,
    PositionController,
    unmet_acceleration,
)
from rtalloc.sim.disturbances import Disturbances
from rtalloc.sim.native_loop import DONE, NativeFlight, is_finite_state, loop_for
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant
from rtalloc.sim.trajectory import Trajectory, sample_many


def _ratio(name: str, outer: float, inner: float) -> int:
    n = round(outer / inner)
    if n < 1 or abs(n * inner - outer) > 1e-9 * outer:
        raise ValueError(f"{name}: {outer} s is not a whole multiple of {inner} s")
    return n


@dataclass(frozen=True, slots=True)
class SimulationConfig:
    """Rates and sub-configurations of the closed loop.

    Attributes
    ----------
    control_period : float
        Position loop and allocation period [s] (default 0.01 s, the period Table II's
        per-sample rates refer to).
    attitude_period : float
        Attitude loop period [s]; a whole fraction of ``control_period``.
    plant : PlantConfig
        Physics step (a whole fraction of ``attitude_period``), motor lag, ground.
    controller : ControllerConfig
        PID gains.
    """

    control_period: float = 0.01
    attitude_period: float = 0.002
    plant: PlantConfig = field(default_factory=PlantConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        for name in ("control_period", "attitude_period"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        _ratio("control_period / attitude_period", self.control_period, self.attitude_period)
        _ratio("attitude_period / physics_dt", self.attitude_period, self.plant.physics_dt)


#: Names and trailing shapes of the per-sample arrays of a :class:`SimulationLog`.
LOG_FIELDS: dict[str, tuple[int, ...]] = {
    "t": (),
    "position": (3,),
    "velocity": (3,),
    "position_ref": (3,),
    "velocity_ref": (3,),
    "attitude": (3,),
    "body_rates": (3,),
    "zeta": (4,),
    "tau": (3,),
    "controls": (4,),
    "rotor_speeds": (4,),
    "residual": (),
    "solve_time": (),
    "iterations": (),
    "qp_iterations": (),
}


@dataclass
class SimulationLog:
    """Per control sample arrays of one closed-loop run (SI units, radians, world z up).

    ``t`` (n,); ``position``, ``velocity``, ``position_ref``, ``velocity_ref``, ``attitude``
    (measured phi, theta, psi), ``body_rates`` (p, q, r), ``tau`` (n, 3); ``zeta`` (the
    allocator's ``[phi_r, theta_r, psi_r, U1]``), ``controls`` (``U1..U4`` applied at the end of
    the sample, after rotor saturation), ``rotor_speeds`` (n, 4); ``residual``, ``solve_time``
    [s], ``iterations``, ``qp_iterations`` (n,); ``status`` (n,) strings; ``fallback`` (n,) bool.
    Row ``k`` holds the state measured at ``t[k]`` and the commands computed from it.
    """

    arrays: dict[str, NDArray]
    method: str
    #: Which loop flew: "native" (compiled, rtalloc.sim.native_loop) or "python".
    loop: str = "python"
    #: Why the flight ended early (the state became non-finite, or a command no allocator
    #: takes), or None: flown to the end. The arrays stop before that sample.
    crash: str | None = None

    def __getitem__(self, name: str) -> NDArray:
        return self.arrays[name]

    @property
    def n(self) -> int:
        return int(self.arrays["t"].shape[0])


class FlightLost(RuntimeError):
    """The closed loop produced a command no allocator takes (beyond 1e6 m/s^2): recorded by
    :func:`simulate` as a crash, like a non-finite state."""


def plant_setup(
    trajectory: Trajectory,
    params: QuadParams,
    config: SimulationConfig,
    disturbances: Disturbances | None,
) -> tuple[QuadParams, PlantConfig, list[float]]:
    """The plant's vehicle (the model-error one if any), its options (drag, motor lag) and
    its start state: landed at the trajectory's start plus the initial offset (12 entries)."""
    dist = disturbances
    plant_cfg = config.plant
    if dist is not None:
        plant_cfg = replace(
            plant_cfg,
            drag_linear=dist.drag_linear,
            drag_quadratic=dist.drag_quadratic,
            motor_time_constant=plant_cfg.motor_time_constant
            if dist.motor_time_constant is None
            else dist.motor_time_constant,
        )
    plant_params = params if dist is None or dist.plant_params is None else dist.plant_params
    start = trajectory.sample(0.0)
    x0 = [start[0], start[1], start[2]] + [0.0] * 9
    if dist is not None:
        for i, v in enumerate(dist.initial_offset):
            x0[i] += v
    x0[2] = max(x0[2], 0.0)
    return plant_params, plant_cfg, x0


class ClosedLoop:
    """Trajectory, position PID, allocator, attitude PID and plant, one control sample a step.

    Parameters
    ----------
    allocator : AllocatorBase
        Any allocator (the contract of :class:`~rtalloc.core.allocator_base.AllocatorBase`).
    trajectory : Trajectory
        Reference path.
    params : QuadParams
        Vehicle parameters of the plant and the controllers.
    config : SimulationConfig, optional
        Rates and gains.
    disturbances : Disturbances, optional
        Wind, drag, model error (the plant flies ``plant_params``, the controllers and the
        allocator keep ``params``), sensor noise and initial offsets; None: the paper's case.

    Notes
    -----
    The allocator starts from its level hover reference (``allocator.hover_zeta()``), the plant
    landed at the trajectory's start point (plus the initial offset).
    """

    def __init__(
        self,
        allocator: AllocatorBase,
        trajectory: Trajectory,
        params: QuadParams,
        config: SimulationConfig | None = None,
        disturbances: Disturbances | None = None,
    ) -> None:
        self.config = config if config is not None else SimulationConfig()
        cfg = self.config
        self.allocator = allocator
        self.trajectory = trajectory
        self.params = params
        dist = disturbances
        plant_params, plant_cfg, x0 = plant_setup(trajectory, params, cfg, dist)
        self.plant = QuadrotorPlant(plant_params, plant_cfg)
        start = trajectory.sample(0.0)
        self.plant.reset(x0)
        self._wind = None if dist is None else dist.wind_field(cfg.control_period)
        self._sensors = None if dist is None else dist.sensor_stream()
        self.position_controller = PositionController.from_config(
            cfg.controller, cfg.control_period
        )
        self.attitude_controller = AttitudeController(
            cfg.controller.attitude, params, cfg.attitude_period
        )
        self._n_att = _ratio("attitude", cfg.control_period, cfg.attitude_period)
        self._n_phys = _ratio("physics", cfg.attitude_period, cfg.plant.physics_dt)
        self._sat_tol = cfg.controller.saturation_tolerance
        self._back_calculation = cfg.controller.anti_windup is AntiWindup.BACK_CALCULATION
        self.zeta = allocator.hover_zeta()
        self._saturated = False
        self._excess = (0.0, 0.0, 0.0)
        self.k = 0
        self.last_result: AllocationResult | None = None
        self.last_tau: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.last_ref: tuple[float, ...] = start

    @property
    def time(self) -> float:
        """Time of the next control sample [s]."""
        return self.k * self.config.control_period

    def step(self, deadline: float | None = None) -> AllocationResult:
        """One control sample: measure, control, allocate, then fly to the next sample.
        ``deadline`` goes to ``allocator.allocate`` (a real-time loop passes one)."""
        t = self.time
        x = self.plant.state_values()
        ref = self.trajectory.sample(t)
        if self._sensors is None:
            pos, vel = x[0:3], x[3:6]
        else:
            pos, vel = self._sensors.position_velocity(x)
        tau = self.position_controller.update(ref, pos, vel, self._saturated, self._excess)
        if not is_acceleration(tau):
            raise FlightLost(f"a command beyond {MAX_ACCELERATION:g} m/s^2 at t = {t:.3f} s")
        result = self.allocator.allocate(tau, self.zeta, deadline=deadline)
        self._saturated = result.residual > self._sat_tol
        self.zeta = result.zeta
        if self._back_calculation:
            self._excess = unmet_acceleration(tau, self.zeta.tolist(), self.allocator.params)
        self.hold(1)
        self.last_result = result
        self.last_tau = tau
        self.last_ref = ref
        return result

    def hold(self, samples: int) -> None:
        """Fly ``samples`` control periods on the current references without a new allocation
        (the inner loop keeps running, as an autopilot's does): used when a real-time loop
        skips ticks, so that the plant stays in step with the wall clock."""
        angles = self.zeta[:3].tolist()
        u1 = float(self.zeta[3])
        plant, att, sensors = self.plant, self.attitude_controller, self._sensors
        if self._wind is not None:
            plant.wind = self._wind.velocity(self.k)
        for _ in range(samples * self._n_att):
            x = plant.state_values()
            if sensors is None:
                att_m, rates_m = x[6:9], x[9:12]
            else:
                att_m, rates_m = sensors.attitude_rates(x)
            u2, u3, u4 = att.update(angles, att_m, rates_m, plant.rotors_saturated)
            plant.set_command(u1, u2, u3, u4)
            for _ in range(self._n_phys):
                plant.step()
        self.k += samples


_NAN4 = (math.nan, math.nan, math.nan, math.nan)
#: Largest in-memory log [bytes]: about 10 million samples (28 h at 100 Hz). Beyond it a clear
#: error, not a MemoryError (or the machine's OOM killer) after minutes of flying.
MAX_LOG_BYTES = 4 * 2**30


class LogRecorder:
    """Preallocated per-sample arrays for a :class:`ClosedLoop`, filled by :meth:`record`."""

    #: Bytes one sample takes in the log (the float fields, the status string, the flag).
    SAMPLE_BYTES = sum(8 * math.prod(shape) for shape in LOG_FIELDS.values()) + 24 * 4 + 1

    def __init__(self, n: int) -> None:
        self.check_capacity(n)
        # One block, each field a contiguous part of it: a single allocation (fifteen of a
        # flight's size each cost their own mapping and page faults, 2.9 ms against 0.5 ms for a
        # 100 s flight), and np.full writes every page now (np.zeros would commit them lazily as
        # the log fills).
        widths = [math.prod(shape) for shape in LOG_FIELDS.values()]
        block = np.full(n * sum(widths), 0.0)
        self.arrays: dict[str, NDArray] = {}
        start = 0
        for (name, shape), width in zip(LOG_FIELDS.items(), widths, strict=True):
            self.arrays[name] = block[start : start + n * width].reshape(n, *shape)
            start += n * width
        self.arrays["status"] = np.full(n, "", dtype="<U24")
        self.arrays["fallback"] = np.zeros(n, dtype=bool)
        self.capacity = n
        self.n = 0

    @classmethod
    def check_capacity(cls, n: int) -> None:
        """ValueError unless a log of ``n`` samples fits :data:`MAX_LOG_BYTES`."""
        if not 0 <= n <= MAX_LOG_BYTES // cls.SAMPLE_BYTES:
            raise ValueError(
                f"a log of {n:.4g} samples would take {n * cls.SAMPLE_BYTES / 2**30:.3g} GiB "
                f"(at most {MAX_LOG_BYTES / 2**30:g} GiB, "
                f"{MAX_LOG_BYTES // cls.SAMPLE_BYTES:,} samples): shorten the duration"
            )

    def record(self, loop: ClosedLoop, x_before: list[float], t: float) -> None:
        """Row for the sample just stepped: state ``x_before`` at time ``t`` and its commands."""
        r = loop.last_result
        assert r is not None
        self.record_values(
            t, x_before, loop.last_ref, loop.last_tau, r, loop.plant.applied_wrench()
        )

    def record_values(
        self,
        t: float,
        state: Sequence[float],
        ref: Sequence[float],
        tau: Sequence[float],
        result: AllocationResult,
        controls: Sequence[float],
    ) -> None:
        """Row from plain values: ``state`` as the plant's (12 or 16 entries; missing rotor
        speeds are NaN), ``ref`` the trajectory sample, ``controls`` U1..U4 (NaN if unknown).
        When the arrays are full the row is dropped (``n`` stays at the capacity)."""
        a, k = self.arrays, self.n
        if k >= a["t"].shape[0]:
            return
        a["t"][k] = t
        a["position"][k] = state[0:3]
        a["velocity"][k] = state[3:6]
        a["attitude"][k] = state[6:9]
        a["body_rates"][k] = state[9:12]
        a["rotor_speeds"][k] = state[12:16] if len(state) >= 16 else _NAN4
        a["position_ref"][k] = ref[0:3]
        a["velocity_ref"][k] = ref[3:6]
        a["tau"][k] = tau
        a["zeta"][k] = result.zeta
        a["controls"][k] = controls
        a["residual"][k] = result.residual
        a["solve_time"][k] = result.solve_time
        a["iterations"][k] = result.iterations
        a["qp_iterations"][k] = result.qp_iterations
        a["status"][k] = result.status.value
        a["fallback"][k] = result.is_fallback
        self.n = k + 1

    def log(self, method: str) -> SimulationLog:
        return SimulationLog({k: v[: self.n] for k, v in self.arrays.items()}, method)


def simulate(
    allocator: AllocatorBase,
    trajectory: Trajectory,
    params: QuadParams,
    config: SimulationConfig | None = None,
    duration: float | None = None,
    method: str = "",
    progress: Callable[[int, int], None] | None = None,
    disturbances: Disturbances | None = None,
    engine: Engine | str = Engine.AUTO,
) -> SimulationLog:
    """Fly ``trajectory`` in closed loop with ``allocator`` as fast as possible.

    Parameters
    ----------
    duration : float, optional
        Simulated time [s]; default the trajectory's duration.
    method : str
        Name stored in the log.
    progress : callable, optional
        Called as ``progress(done, total)`` about a hundred times.
    disturbances : Disturbances, optional
        Wind, model error, sensors, initial offsets (see :class:`ClosedLoop`).
    engine : {"auto", "native", "python"}
        The loop: ``"native"`` flies the whole loop compiled (:mod:`rtalloc.sim.native_loop`;
        ValueError where it cannot fly this allocator), ``"python"`` the readable reference
        (:class:`ClosedLoop`), ``"auto"`` native where it can. ``log.loop`` says which flew.

    Returns
    -------
    SimulationLog
        ``round(duration / control_period) + 1`` samples, from ``t = 0`` to ``duration``, or
        fewer when the flight crashed (``log.crash`` says why).
    """
    cfg = config if config is not None else SimulationConfig()
    T = trajectory.duration if duration is None else float(duration)
    if not (math.isfinite(T) and T >= 0.0):
        raise ValueError(f"duration must be finite and >= 0, got {duration!r}")
    n = round(T / cfg.control_period) + 1
    rec = LogRecorder(n)
    loop = loop_for(engine, allocator)
    if loop is Engine.NATIVE:
        crash = _fly_native(allocator, trajectory, params, cfg, disturbances, rec, progress)
    else:
        crash = _fly_python(allocator, trajectory, params, cfg, disturbances, rec, progress)
    log = rec.log(method or getattr(allocator, "name", type(allocator).__name__))
    log.loop, log.crash = loop.value, crash
    return log


def lost_state(t: float) -> str:
    """The crash reason of a flight whose state became non-finite in the sample at ``t``."""
    return f"non-finite state in the sample at t = {t:.3f} s"


def _fly_python(
    allocator: AllocatorBase,
    trajectory: Trajectory,
    params: QuadParams,
    cfg: SimulationConfig,
    disturbances: Disturbances | None,
    rec: LogRecorder,
    progress: Callable[[int, int], None] | None,
) -> str | None:
    """:func:`simulate` on :class:`ClosedLoop`; returns the crash reason or None."""
    loop = ClosedLoop(allocator, trajectory, params, cfg, disturbances)
    n = rec.capacity
    every = max(1, n // 100)
    for k in range(n):
        x_before = list(loop.plant.state_values())
        t = loop.time
        try:
            loop.step()
        except FlightLost as exc:
            return str(exc)
        except ValueError:
            # math.sin of an infinite angle: the state blew up within the sample.
            if is_finite_state(loop.plant.state_values()):
                raise
        if not is_finite_state(loop.plant.state_values()):
            return lost_state(t)
        rec.record(loop, x_before, t)
        if progress is not None and (k % every == 0 or k == n - 1):
            progress(k + 1, n)
    return None


def _fly_native(
    allocator: AllocatorBase,
    trajectory: Trajectory,
    params: QuadParams,
    cfg: SimulationConfig,
    disturbances: Disturbances | None,
    rec: LogRecorder,
    progress: Callable[[int, int], None] | None,
) -> str | None:
    """:func:`simulate` in the compiled loop, fed the same reference, wind and sensor noise
    the Python loop computes or draws (in its order); returns the crash reason or None."""
    n = rec.capacity
    dt = cfg.control_period
    plant_params, plant_cfg, x0 = plant_setup(trajectory, params, cfg, disturbances)
    ref = sample_many(trajectory, np.arange(n) * dt)  # bit-identical to sample(k * dt)
    wind = noise = None
    sensors = None
    if disturbances is not None:
        field_ = disturbances.wind_field(dt)
        if field_ is not None:
            wind = field_.samples(n)
        sensors = disturbances.sensors
        if sensors is not None:  # Sensors' stream: 6 normals per control sample, 6 per attitude
            n_att = _ratio("attitude", dt, cfg.attitude_period)
            rng = np.random.default_rng(disturbances.seed + 1)
            noise = rng.standard_normal((n, 6 + 6 * n_att))
    flight = NativeFlight(
        allocator,
        (plant_params, plant_cfg),
        cfg.controller,
        (dt, cfg.attitude_period),
        x0,
        ref.reshape(n, 9),
        wind,
        noise,
        sensors,
    )
    every = max(1, n // 100)
    flight.attach(rec.arrays)
    while flight.state.k < n:
        _, end = flight.run(min(n, flight.state.k + every))
        rec.n = flight.state.k
        if progress is not None and rec.n > 0:
            progress(rec.n, n)
        if end != DONE:
            t = flight.state.k * dt
            if is_finite_state(list(flight.state.x)):
                return f"a command beyond {MAX_ACCELERATION:g} m/s^2 at t = {t:.3f} s"
            return lost_state(t)
    return None
