"""The rate estimators the Kalman filter is measured against (``qst-mav bench estimator``).

Each has ``update(sample, t_s) -> Vec3`` (the body-rate estimate after the sample, rad/s) and
``reset()``; they ignore samples they cannot use. All differencing is on the quaternion: the
rate between two attitudes is the body-frame rotation vector of ``q_prev^-1 * q`` over dt,
so none of them has an Euler-angle singularity.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from qst_mav import quat
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.types import Quat, Vec3

__all__ = ["LevantDifferentiator", "QuanserFilter", "RawDifference", "RawGyro"]

_ZERO3: Vec3 = (0.0, 0.0, 0.0)


class RawGyro:
    """The gyro reading as it comes (bias and noise included)."""

    def __init__(self) -> None:
        self.omega: Vec3 = _ZERO3

    def reset(self) -> None:
        self.omega = _ZERO3

    def update(self, sample: AttitudeSample | GyroSample, t_s: float) -> Vec3:
        if isinstance(sample, GyroSample):
            self.omega = sample.omega_rad_s
        return self.omega


class RawDifference:
    """Backward difference of consecutive attitudes: ``to_rotvec(q_prev^-1 q) / dt``.

    The mean rate over the last interval, so about dt/2 late; with encoders, one count over
    one interval is its resolution (0.19 rad/s at 250 Hz for 8192 counts/rev).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.omega: Vec3 = _ZERO3
        self._q: Quat | None = None
        self._t = -math.inf

    def update(self, sample: AttitudeSample | GyroSample, t_s: float) -> Vec3:
        if not isinstance(sample, AttitudeSample) or not t_s > self._t:
            return self.omega
        if self._q is not None:
            r = quat.to_rotvec(quat.mul(quat.conj(self._q), sample.q))
            inv_dt = 1.0 / (t_s - self._t)
            self.omega = (r[0] * inv_dt, r[1] * inv_dt, r[2] * inv_dt)
        self._q = sample.q
        self._t = t_s
        return self.omega


class QuanserFilter:
    """Quanser's derived-rate filter: ``wc^2 s / (s^2 + 2 zeta wc s + wc^2)`` on the angle.

    Quanser's SETUP_LAB_HOVER scripts use wc = 2 pi 20 rad/s, zeta = 0.6. Implemented as the
    equivalent low-pass ``wc^2 / (s^2 + 2 zeta wc s + wc^2)`` on the backward-difference rate,
    per body axis, discretized exactly (zero-order hold, ``scipy.linalg.expm``) for each
    interval, so irregular sample times are handled. Its low-frequency lag is
    ``2 zeta / wc`` (9.5 ms) plus the difference's dt/2.
    """

    def __init__(self, wc_rad_s: float = 2.0 * math.pi * 20.0, zeta: float = 0.6) -> None:
        if not (wc_rad_s > 0.0 and zeta > 0.0):
            raise ValueError("QuanserFilter needs wc_rad_s > 0 and zeta > 0")
        self.wc_rad_s = wc_rad_s
        self.zeta = zeta
        self._diff = RawDifference()
        self._cache: dict[float, tuple[float, float, float, float, float, float]] = {}
        self.reset()

    def reset(self) -> None:
        self._diff.reset()
        self._y = [0.0, 0.0, 0.0]
        self._yd = [0.0, 0.0, 0.0]
        self._primed = False
        self.omega: Vec3 = _ZERO3

    def _discrete(self, dt: float) -> tuple[float, float, float, float, float, float]:
        dt = round(dt, 9)  # float timestamps: 0.004 and 0.0040000000000000036 are one interval
        got = self._cache.get(dt)
        if got is None:
            wc, z = self.wc_rad_s, self.zeta
            # States (y, ydot); input u: ydot' = wc^2 (u - y) - 2 zeta wc ydot.
            m = np.zeros((3, 3))
            m[0, 1] = 1.0
            m[1, 0] = -wc * wc
            m[1, 1] = -2.0 * z * wc
            m[1, 2] = wc * wc
            e = scipy.linalg.expm(m * dt)
            got = (e[0, 0], e[0, 1], e[1, 0], e[1, 1], e[0, 2], e[1, 2])
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[dt] = got
        return got

    def update(self, sample: AttitudeSample | GyroSample, t_s: float) -> Vec3:
        if not isinstance(sample, AttitudeSample):
            return self.omega
        t_prev = self._diff._t
        had_q = self._diff._q is not None
        u = self._diff.update(sample, t_s)
        if not had_q or not t_s > t_prev:
            return self.omega
        if not self._primed:
            # Start at the first difference instead of ringing up from zero.
            self._y = [u[0], u[1], u[2]]
            self._primed = True
        else:
            a00, a01, a10, a11, b0, b1 = self._discrete(t_s - t_prev)
            for i in range(3):
                y, yd = self._y[i], self._yd[i]
                self._y[i] = a00 * y + a01 * yd + b0 * u[i]
                self._yd[i] = a10 * y + a11 * yd + b1 * u[i]
        self.omega = (self._y[0], self._y[1], self._y[2])
        return self.omega


class LevantDifferentiator:
    """Levant's robust exact differentiator of second order (the super-twisting differentiator
    family; Levant, Int. J. Control 76, 2003), for body rates from attitude alone.

    Per body axis, on the rotation from the differentiator's own attitude ``z0`` to the
    measurement (so no Euler angles), with L a bound on the angular jerk (rad/s^3)::

        v0 = -lambda2 L^(1/3) |z0 - f|^(2/3) sign(z0 - f) + z1
        v1 = -lambda1 L^(1/2) |z1 - v0|^(1/2) sign(z1 - v0) + z2
        z2' = -lambda0 L sign(z2 - v1),  z0' = v0, z1' = v1

    integrated by explicit Euler over each sample interval. ``z1`` is the rate estimate.
    Exact for noise-free input with bounded jerk; with noise epsilon its error grows like
    ``L^(1/3) epsilon^(2/3)``.
    """

    def __init__(self, jerk_bound: float, lambdas: tuple[float, float, float] = (1.1, 1.5, 2.0)):
        if not (jerk_bound > 0.0 and all(v > 0.0 for v in lambdas)):
            raise ValueError("LevantDifferentiator needs jerk_bound > 0 and positive lambdas")
        self.jerk_bound = jerk_bound
        self.lambdas = lambdas
        self.reset()

    def reset(self) -> None:
        self._q: Quat | None = None
        self._t = -math.inf
        self._z1 = [0.0, 0.0, 0.0]
        self._z2 = [0.0, 0.0, 0.0]
        self.omega: Vec3 = _ZERO3

    def update(self, sample: AttitudeSample | GyroSample, t_s: float) -> Vec3:
        if not isinstance(sample, AttitudeSample) or not t_s > self._t:
            return self.omega
        if self._q is None:
            self._q, self._t = sample.q, t_s
            return self.omega
        dt = t_s - self._t
        self._t = t_s
        lam0, lam1, lam2 = self.lambdas
        L = self.jerk_bound
        k0, k1, k2 = lam0 * L, lam1 * math.sqrt(L), lam2 * L ** (1.0 / 3.0)
        # e = f - z0 in the body frame of z0.
        e = quat.to_rotvec(quat.mul(quat.conj(self._q), sample.q))
        v0 = [0.0, 0.0, 0.0]
        for i in range(3):
            d0 = -e[i]
            v0[i] = -k2 * abs(d0) ** (2.0 / 3.0) * math.copysign(1.0, d0) + self._z1[i]
            d1 = self._z1[i] - v0[i]
            v1 = -k1 * math.sqrt(abs(d1)) * math.copysign(1.0, d1) + self._z2[i]
            d2 = self._z2[i] - v1
            self._z1[i] += v1 * dt
            self._z2[i] += -k0 * math.copysign(1.0, d2) * dt
        self._q = quat.normalize(
            quat.mul(self._q, quat.from_rotvec((v0[0] * dt, v0[1] * dt, v0[2] * dt)))
        )
        self.omega = (self._z1[0], self._z1[1], self._z1[2])
        return self.omega
