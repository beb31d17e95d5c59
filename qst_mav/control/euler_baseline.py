"""ZYX Euler-angle super-twisting attitude controller: the baseline of the singularity test.

The same super-twisting law (eq 24, :mod:`qst_mav.control.sta`) and the same interface as
:class:`~qst_mav.control.supertwisting.SuperTwistingController`, but on Euler angles
``eta = (roll, pitch, yaw)`` as the controllers the paper compares against (its ref [5],
Derafa, Benallegue and Fridman 2012) do:

* ``eta = to_euler(q)``, ``eta_d = to_euler(q_d)``, ``e = wrap(eta - eta_d)`` per angle;
* Euler rates from body rates by the inverse of the Euler-rate map (eq 6 in Euler form)::

      roll'  = p + sin(roll) tan(pitch) q + cos(roll) tan(pitch) r
      pitch' =     cos(roll) q            - sin(roll) r
      yaw'   =    (sin(roll) q            + cos(roll) r) / cos(pitch)

  which is singular at pitch = +/-90 deg (``1/cos(pitch)``): near there a small body rate is
  a huge Euler rate, and roll and yaw describe the same rotation (gimbal lock);
* sliding variable ``s = e' + Lambda e`` (eq 17 with Euler errors), the law
  ``eta''_cmd = eta''_d - Lambda e' + z`` and the torque
  ``tau = omega x J omega + J (W(eta) eta''_cmd + W'(eta, eta') eta')``, where W is the
  Euler-rate map (:func:`qst_mav.quat.euler_rates_to_body`) whose rank drops
  at pitch = +/-90 deg, so roll and yaw accelerations can no longer be told apart.

Nothing here is staged: away from pitch = +/-90 deg it converges like the quaternion law;
near it the rate transform and the angle extraction do what they do in floating point. The
only guard is that a non-finite torque component (inf - inf) is sent as 0 and flagged
saturated, since a NaN must never reach an actuator.

Saturation: per-axis torque clipping. The STA runs in Euler-acceleration space, so the
integral terms are conditioned coarsely: while any torque axis saturates, they are held, and
``|nu| <= min(tau_max / J)`` always.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from qst_mav import quat
from qst_mav.control import sta
from qst_mav.control.checks import check_update_inputs, vec3
from qst_mav.control.interface import ControlStatus
from qst_mav.control.reference import RefSample, euler_accels_to_body
from qst_mav.types import Quat, Vec3

TWO_PI = 2.0 * math.pi
RAD2DEG = 180.0 / math.pi


def _wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    a = math.fmod(a + math.pi, TWO_PI)
    if a <= 0.0:
        a += TWO_PI
    return a - math.pi


def body_to_euler_rates(roll: float, pitch: float, omega: Vec3) -> Vec3:
    """Inverse Euler-rate map: body rates to ZYX Euler rates (singular at pitch = +/-90 deg)."""
    p, q, r = omega
    sr, cr = math.sin(roll), math.cos(roll)
    cp = math.cos(pitch)
    tp = math.sin(pitch) / cp
    return (p + sr * tp * q + cr * tp * r, cr * q - sr * r, (sr * q + cr * r) / cp)


class EulerSuperTwistingController:
    """ZYX Euler-angle super-twisting control; same interface as the quaternion controller."""

    def __init__(
        self,
        inertia_kg_m2: Sequence[float],
        lambda_: Sequence[float],
        k1: Sequence[float],
        k2: Sequence[float],
        torque_limit_nm: Sequence[float] | None = None,
        *,
        discretization: str = "implicit",
        anti_windup: bool = True,
    ) -> None:
        if discretization not in ("implicit", "explicit", "proper"):
            raise ValueError(
                f"discretization {discretization!r} is not implicit, explicit or proper"
            )
        self.inertia = vec3(inertia_kg_m2, "inertia_kg_m2", positive=True)
        self.lam = vec3(lambda_, "lambda", positive=True)
        self.k1 = vec3(k1, "k1", positive=True)
        self.k2 = vec3(k2, "k2", positive=True)
        lim = (math.inf,) * 3 if torque_limit_nm is None else torque_limit_nm
        self.torque_limit_nm = vec3(lim, "torque_limit_nm", positive=True)
        self.discretization = discretization
        self.anti_windup = anti_windup
        self._step = sta.implicit_step if discretization == "implicit" else sta.explicit_step
        self.nu_max = min(t / j for t, j in zip(self.torque_limit_nm, self.inertia, strict=True))
        self._nu = [0.0, 0.0, 0.0]
        self._s_prev: tuple[float, ...] | None = None  # proper: last s and z (sta, eq P3)
        self._z_prev = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self._nu = [0.0, 0.0, 0.0]
        self._s_prev = None
        self._z_prev = [0.0, 0.0, 0.0]

    @property
    def integral(self) -> Vec3:
        return (self._nu[0], self._nu[1], self._nu[2])

    def update(
        self, q: Quat, omega_rad_s: Vec3, ref: RefSample, dt_s: float
    ) -> tuple[Vec3, ControlStatus]:
        check_update_inputs(omega_rad_s, dt_s)
        qn = quat.normalize(q)  # raises on zero / NaN
        eta = quat.to_euler(qn)
        deta = body_to_euler_rates(eta[0], eta[1], omega_rad_s)
        de, dde_d, s = self._errors(eta, deta, ref)
        z: list[float] = []
        nu_next: list[float] = []
        sp = self._s_prev if self._s_prev is not None else s
        for i in range(3):
            if self.discretization == "proper":
                zi, ni, _ = sta.proper_step(
                    s[i], self._nu[i], sp[i], self._z_prev[i], self.k1[i], self.k2[i], dt_s
                )
            else:
                zi, ni, _ = self._step(s[i], self._nu[i], self.k1[i], self.k2[i], dt_s)
            z.append(zi)
            nu_next.append(ni)
        self._s_prev, self._z_prev = s, z
        dd = [dde_d[i] - self.lam[i] * de[i] + z[i] for i in range(3)]
        wdot_cmd = euler_accels_to_body(eta[0], eta[1], *deta, dd[0], dd[1], dd[2])
        tau, sat = self._torque(omega_rad_s, wdot_cmd)
        if self.anti_windup:
            if any(sat):
                nu_next = list(self._nu)
            m = self.nu_max
            nu_next = [m if x > m else -m if x < -m else x for x in nu_next]
        self._nu = nu_next
        status = ControlStatus(
            (s[0], s[1], s[2]),
            (nu_next[0], nu_next[1], nu_next[2]),
            (z[0], z[1], z[2]),
            (sat[0], sat[1], sat[2]),
            quat.angle_between(qn, ref.q_d) * RAD2DEG,
        )
        return tau, status

    def _errors(
        self, eta: Vec3, deta: Vec3, ref: RefSample
    ) -> tuple[tuple[float, ...], Vec3, tuple[float, ...]]:
        """The Euler-rate error, the reference's Euler acceleration and the sliding variable."""
        eta_d = quat.to_euler(ref.q_d)
        deta_d = body_to_euler_rates(eta_d[0], eta_d[1], ref.omega_d_rad_s)
        # eta''_d = W(eta_d)^-1 (omegadot_d - W'(eta_d, eta'_d) eta'_d)
        wdot_d = euler_accels_to_body(eta_d[0], eta_d[1], *deta_d, 0.0, 0.0, 0.0)
        od = ref.omegadot_d_rad_s2
        dde_d = body_to_euler_rates(
            eta_d[0], eta_d[1], (od[0] - wdot_d[0], od[1] - wdot_d[1], od[2] - wdot_d[2])
        )
        e = tuple(_wrap(a - b) for a, b in zip(eta, eta_d, strict=True))
        de = tuple(a - b for a, b in zip(deta, deta_d, strict=True))
        s = tuple(de[i] + self.lam[i] * e[i] for i in range(3))
        return de, dde_d, s

    def _torque(self, w: Vec3, wdot_cmd: Vec3) -> tuple[Vec3, list[bool]]:
        """``[omega x] J omega + J omegadot_cmd``, clipped per axis (NaN -> 0, saturated)."""
        J = self.inertia
        g = quat.cross(w, (J[0] * w[0], J[1] * w[1], J[2] * w[2]))
        tau: list[float] = []
        sat: list[bool] = []
        for i in range(3):
            t = g[i] + J[i] * wdot_cmd[i]
            lim = self.torque_limit_nm[i]
            if math.isnan(t):
                tau.append(0.0)
                sat.append(True)
            elif t > lim or t < -lim:
                tau.append(lim if t > lim else -lim)
                sat.append(True)
            else:
                tau.append(t)
                sat.append(False)
        return (tau[0], tau[1], tau[2]), sat
