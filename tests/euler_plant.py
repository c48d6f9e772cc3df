"""The plant with eq 3 as printed: the attitude integrated in Euler angles.

:class:`~rtalloc.sim.plant.QuadrotorPlant` integrates the attitude as a quaternion and derives
the Euler angles where they are read. This is the plant it replaced, eqs 1-3 literally, kept as
the reference the tests hold it to (the tolerances are stated there). Only the airborne step
differs; the rotors, the ground contact and the rest on the ground are the parent's.
"""

from __future__ import annotations

import math

from rtalloc.sim.plant import QuadrotorPlant, _rk4, quaternion_from_euler


class EulerPlant(QuadrotorPlant):
    """:class:`~rtalloc.sim.plant.QuadrotorPlant` with the 16-entry Euler state integrated."""

    def _euler_rigid_body(
        self, x: list[float], f: float, t2: float, t3: float, t4: float, w_sum: float
    ) -> list[float]:
        """Derivative of the first 12 states: eq 1 with ``R = Rz Ry Rx``, eq 3 as printed."""
        phi, theta, psi, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11]
        sf, cf = math.sin(phi), math.cos(phi)
        st, ct = math.sin(theta), math.cos(theta)
        sp, cp = math.sin(psi), math.cos(psi)
        Ixx, Iyy, Izz, Jr = self._Ixx, self._Iyy, self._Izz, self._Jr
        e = sf * q + cf * r
        ax = ay = az = 0.0
        if self._drag:
            w = self.wind
            vx, vy, vz = x[3] - w[0], x[4] - w[1], x[5] - w[2]
            k = -(self._c1 + self._c2 * math.sqrt(vx * vx + vy * vy + vz * vz))
            ax, ay, az = k * vx, k * vy, k * vz
        return [
            x[3],
            x[4],
            x[5],
            (sp * sf + cp * st * cf) * f + ax,
            (-cp * sf + sp * st * cf) * f + ay,
            ct * cf * f - self._g + az,
            p + e * st / ct,
            cf * q - sf * r,
            e / ct,
            ((Iyy - Izz) * q * r - Jr * q * w_sum + t2) / Ixx,
            ((Izz - Ixx) * p * r + Jr * p * w_sum + t3) / Iyy,
            ((Ixx - Iyy) * p * q + t4) / Izz,
        ]

    def _euler_rotor_terms(self, x: list[float]) -> tuple[float, float, float, float, float]:
        u1, u2, u3, u4 = self.wrench(x[12], x[13], x[14], x[15])
        return u1 / self._m, u2, u3, u4, x[13] + x[15] - x[12] - x[14]

    def _euler_derivative(self, x: list[float]) -> list[float]:
        d = self._euler_rigid_body(x, *self._euler_rotor_terms(x))
        return d + [(self._cmd[i] - x[12 + i]) * self._inv_tm for i in range(4)]

    def step(self) -> None:
        if self._landed:
            super().step()
            return
        x, h = self.state_values(), self.config.physics_dt
        if self._inv_tm == 0.0:
            new = _rk4(self._euler_rigid_body, x, h, *self._euler_rotor_terms(x))
        else:
            new = _rk4(self._euler_derivative, x, h)
        self._x = new
        self._s = new[0:6] + list(quaternion_from_euler(*new[6:9])) + new[9:16]
        self.time += h
        if self.config.ground and new[2] <= 0.0:
            self._touch_down()  # on the integrated state: copy back what it changed
            new[0:6] = self._s[0:6]
