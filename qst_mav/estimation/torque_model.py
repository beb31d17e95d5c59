"""The rate estimator's torque model: what the commanded torque does to the body rate.

The companion knows the torque it asked for. Through the actuators' first-order lag (eq 16
reduced to its time constant) that torque becomes the produced torque, and Euler's equation
(eq 7 without the disturbance) turns it into the angular acceleration
``J^-1 (tau - omega x J omega)``. :class:`TorqueModel` holds the command and the lagged torque,
advances the lag over an interval (returning the interval's mean torque, which the nominal
state integrates) and gives the gyroscopic Jacobian the filter's F needs.
"""

from __future__ import annotations

import math

from qst_mav.types import Vec3

__all__ = ["TorqueModel"]

_ZERO3: Vec3 = (0.0, 0.0, 0.0)


def _finite3(v: Vec3) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


class TorqueModel:
    """Commanded torque -> lagged torque -> angular acceleration (eq 7, eq 16).

    Off (``on`` False) until the first :meth:`command`; the estimator then treats its own
    ``omegadot`` as the unexplained part. ``inertia_kg_m2`` None: no model (commands refused).
    """

    def __init__(
        self, inertia_kg_m2: Vec3 | None, time_constant_s: float, limit_nm: Vec3 | None
    ) -> None:
        self.inertia_kg_m2 = inertia_kg_m2
        self.time_constant_s = time_constant_s
        self.limit_nm = limit_nm
        self.reset()

    def reset(self) -> None:
        """Off, no command, no torque, no cached lag factors."""
        self.on = False
        self.tau_cmd: Vec3 = _ZERO3
        self.tau_act: Vec3 = _ZERO3
        self._lag_dt = math.nan  # the dt of lag_factors' last answer
        self._lag_ef = (0.0, 0.0)

    def checked(self, tau_nm: Vec3) -> Vec3:
        """The command as floats, clipped to the actuators' authority (as the vehicle clips
        it); ValueError without an inertia or on a non-finite torque."""
        if self.inertia_kg_m2 is None:
            raise ValueError("command_torque needs the estimator's inertia_kg_m2")
        t = float(tau_nm[0]), float(tau_nm[1]), float(tau_nm[2])
        if not _finite3(t):
            raise ValueError(f"commanded torque {tau_nm!r} is not finite")
        lim = self.limit_nm
        if lim is not None:
            t = (
                max(-lim[0], min(lim[0], t[0])),
                max(-lim[1], min(lim[1], t[1])),
                max(-lim[2], min(lim[2], t[2])),
            )
        return t

    def accel(self, w: Vec3, tau: Vec3) -> Vec3:
        """Euler's equation (eq 7) without the disturbance: ``J^-1 (tau - omega x J omega)``."""
        j = self.inertia_kg_m2
        assert j is not None
        j0, j1, j2 = j
        w0, w1, w2 = w
        h0, h1, h2 = j0 * w0, j1 * w1, j2 * w2
        # omega x (J omega), as quat.cross(w, jw)
        return (
            (tau[0] - (w1 * h2 - w2 * h1)) / j0,
            (tau[1] - (w2 * h0 - w0 * h2)) / j1,
            (tau[2] - (w0 * h1 - w1 * h0)) / j2,
        )

    def accel_now(self, w: Vec3) -> Vec3:
        """:meth:`accel` of the produced torque."""
        return self.accel(w, self.tau_act)

    def lag_factors(self, dt: float) -> tuple[float, float]:
        """The actuator lag over dt: the decay ``exp(-dt / lag)`` and the mean of the lag's
        response over the interval (both 0 without a lag); the last dt's are kept."""
        if dt == self._lag_dt:
            return self._lag_ef
        lag = self.time_constant_s
        e = math.exp(-dt / lag) if lag > 0.0 else 0.0
        f = lag / dt * (1.0 - e) if lag > 0.0 else 0.0
        self._lag_dt, self._lag_ef = dt, (e, f)
        return e, f

    def advance(self, dt: float) -> Vec3:
        """Run the lag over dt (the command held); the mean produced torque over it."""
        tc, ta = self.tau_cmd, self.tau_act
        e, f = self.lag_factors(dt)
        self.tau_act = (
            tc[0] + (ta[0] - tc[0]) * e,
            tc[1] + (ta[1] - tc[1]) * e,
            tc[2] + (ta[2] - tc[2]) * e,
        )
        return (
            tc[0] + (ta[0] - tc[0]) * f,
            tc[1] + (ta[1] - tc[1]) * f,
            tc[2] + (ta[2] - tc[2]) * f,
        )

    def gyro_jacobian(self, w: Vec3, dt: float) -> tuple[float, float, float, float, float, float]:
        """dt times d/domega of ``-J^-1 (omega x J omega)`` = ``-J^-1 ([omega x] J - [J omega
        x])``: its off-diagonal entries (0,1), (0,2), (1,0), (1,2), (2,0), (2,1) (the diagonal
        is zero for a diagonal J)."""
        j = self.inertia_kg_m2
        assert j is not None
        wx, wy, wz = w
        hx, hy, hz = j[0] * wx, j[1] * wy, j[2] * wz
        # m = [omega x] J - [J omega x], row by row.
        m01 = -wz * j[1] + hz
        m02 = wy * j[2] - hy
        m10 = wz * j[0] - hz
        m12 = -wx * j[2] + hx
        m20 = -wy * j[0] + hy
        m21 = wx * j[1] - hx
        return (
            -dt * m01 / j[0],
            -dt * m02 / j[0],
            -dt * m10 / j[1],
            -dt * m12 / j[1],
            -dt * m20 / j[2],
            -dt * m21 / j[2],
        )
