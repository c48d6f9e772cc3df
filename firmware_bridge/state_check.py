"""Is the vehicle's state good enough to fly on: young enough (its age bounded, see
:mod:`firmware_bridge.state_age`) and frequent enough, and has it been so without a break?

Used before arming (the state must have been usable for :data:`STATE_STEADY_TIME`, and
throughout the pre-stream) and in flight (a problem is a failsafe).
"""

from __future__ import annotations

import math

from firmware_bridge.session import Session

#: A stream counts as slower than ``min_state_rate`` below this share of it (a 10 Hz stream
#: counted over one second gives 9 to 11 samples).
RATE_TOLERANCE = 0.8
#: Before arming, the state must have been young and frequent this long without a break: an
#: instant's check passes between two samples of a stream someone else keeps slowing down [s].
STATE_STEADY_TIME = 2.0


class StateCheck:
    """The state's usability for one session (see the module docstring)."""

    def __init__(self, session: Session) -> None:
        self.session = session
        #: Since when the state has been usable without a break (None: it is not), and the
        #: last reason it was not.
        self.ok_since: float | None = None
        self.trouble = "no state yet"

    def problem(self) -> str | None:
        """Why the state is too old or too rare to fly on (with the measured values), or None."""
        v, cfg = self.session.vehicle, self.session.config
        age, rate = v.state_age(), v.state_rate()
        problems = []
        if not age <= cfg.max_state_age:
            shown = f"{age:.3f} s" if math.isfinite(age) else "of unknown age"
            problems.append(
                f"state {shown} old (bound {cfg.max_state_age:g} s; age by {v.clock.source})"
            )
        elif not v.clock.bounded and not cfg.allow_unsynced_clock:
            c = v.clock.counts
            problems.append(
                f"state age not bounded: {v.clock.source} ({c['timesync_replies']} TIMESYNC "
                f"replies taken, {c['timesync_refused']} refused; allow_unsynced_clock flies "
                "on lower bounds)"
            )
        if rate < RATE_TOLERANCE * cfg.min_state_rate:
            problems.append(
                f"state at {rate:.1f} Hz over the last second (the loop needs "
                f"{cfg.min_state_rate:g} Hz)"
            )
        return "; ".join(problems) or None

    def flight_problem(self) -> str | None:
        """Why the state cannot be flown on now, in the failsafes' words (the heartbeat lost,
        the state stale, or :meth:`problem`), or None."""
        v, cfg = self.session.vehicle, self.session.config
        if not v.heard_within(cfg.heartbeat_timeout):
            return "vehicle heartbeat lost"
        if not v.fresh(cfg.state_timeout):
            return "state stale or missing"
        problem = self.problem()
        return None if problem is None else f"state unusable: {problem}"

    def steady(self, hold: float) -> bool:
        """True once the state has been usable (:meth:`problem`) for ``hold`` seconds without
        a break; a problem restarts the count and is kept for the refusal."""
        problem, now = self.problem(), self.session.now()
        if problem is not None:
            self.trouble, self.ok_since = problem, None
            return False
        if self.ok_since is None:
            self.ok_since = now
        return now - self.ok_since >= hold

    def wait_steady(self) -> bool:
        """Wait (up to ``state_wait``) for state young and frequent enough for
        :data:`STATE_STEADY_TIME` without a break; False: refused (the outcome says why)."""
        s = self.session
        self.ok_since = None
        if not s.wait_for(
            lambda: self.steady(STATE_STEADY_TIME),
            s.config.state_wait + STATE_STEADY_TIME,
            f"state young and frequent for {STATE_STEADY_TIME:g} s",
        ):
            s.outcome = f"refusing to arm: {self.trouble}"
            return False
        return True
