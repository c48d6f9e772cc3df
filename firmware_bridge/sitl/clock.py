"""The simulated vehicle's boot clock: a rate other than the host's, steps and stalls.

A real autopilot's ``time_boot_ms`` is not the companion's clock: a SITL in lockstep keeps the
simulation's time (PX4 SIH ran 0.988 s per host second here) and stands still while the host
is busy; a flight controller's crystal drifts by tens of ppm; a clock may step. The peer's clock
is a :class:`ClockModel` of host time, so each of these can be flown in-process.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ClockModel:
    """Vehicle seconds as a function of host seconds since boot.

    Attributes
    ----------
    rate : float
        Vehicle seconds per host second (0.988 for PX4 SIH as measured; 1 + 1e-4 for a crystal
        100 ppm fast).
    steps : tuple of (float, float)
        ``(host time, seconds)``: from that host time on, the clock reads this much more (a
        negative step reads less).
    stalls : tuple of (float, float)
        ``(host time, duration)``: the vehicle stands still that long (lockstep under load): its
        clock does not advance and it neither sends nor reads (:meth:`stalled`).
    """

    rate: float = 1.0
    steps: tuple[tuple[float, float], ...] = ()
    stalls: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not 0.5 <= self.rate <= 2.0:
            raise ValueError(f"clock rate {self.rate} outside 0.5..2")
        if any(d < 0 for _, d in self.stalls):
            raise ValueError("a stall's duration must be >= 0")

    def stalled(self, t: float) -> bool:
        """True while host time ``t`` is inside a stall."""
        return any(s <= t < s + d for s, d in self.stalls)

    def vehicle(self, t: float) -> float:
        """The vehicle's clock [s] at host time ``t`` [s since boot]."""
        still = sum(min(max(t - s, 0.0), d) for s, d in self.stalls)
        return self.rate * (t - still) + sum(dv for s, dv in self.steps if t >= s)

    @property
    def perfect(self) -> bool:
        return self.rate == 1.0 and not self.steps and not self.stalls
