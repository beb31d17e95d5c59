"""PX4's multicopter attitude cascade on the rig: quaternion attitude P, then a rate PID.

Structure as PX4-Autopilot's ``src/modules/mc_att_control/AttitudeControl/AttitudeControl.cpp``
(``AttitudeControl::update``, after Brescianini, Hehn and D'Andrea 2013) and
``src/lib/rate_control/rate_control.cpp`` (``RateControl::update``, ``updateIntegral``):

Attitude loop (``_rate_setpoint``)
    Reduced attitude first: ``qd_red`` is the shortest rotation taking the body z axis to the
    desired one (world frame), times q; the yaw left over, ``q_mix = qd_red^-1 qd`` (canonical),
    is only followed by the fraction ``yaw_weight`` (MC_YAW_WEIGHT):
    ``qd' = qd_red (cos(w acos q_mix0), 0, 0, sin(w asin q_mix3))``. Near a 180 deg tilt PX4
    falls back to the full attitude. Error ``qe = q^-1 qd'`` made canonical (w >= 0: the
    shortest rotation), ``e = 2 vec(qe)``, ``omega_sp = P e`` with the yaw P divided by the
    yaw weight (``setProportionalGain``) so the yaw gain is the configured one, plus the
    reference's rate ``R(q)^T R(q_d) omega_d`` (PX4 feeds the yaw-rate setpoint forward the same
    way), clamped per axis to the rate limits (MC_*RATE_MAX).

Rate loop (``_rate_loop``, ``_integrate``)
    ``a = rate_p (omega_sp - omega) + I - rate_d domega/dt`` with the derivative on the
    measurement through a first-order low-pass (PX4: IMU_DGYRO_CUTOFF), and the torque
    ``tau = J a + omega x J omega``. The gyroscopic feed-forward is this project's addition
    (PX4 has none; eq 23 of the paper has it), and so is the scaling by J: PX4's gains act on
    a normalized torque, so its P 0.15 on roll means ``0.15 tau_max / J`` 1/s. Here one gain
    gives the same rate bandwidth on every axis. The integral (PX4 ``updateIntegral``): not
    integrated further into a clipped torque (anti-windup), the gain faded for rate errors near
    400 deg/s, and limited to ``integral_limit`` of the torque limit (MC_*R_INT_LIM). The
    torque is clipped to the limits.

Gains for the rig (configs/quanser_3dof_px4_cascade.toml): the rate loop is ``omega' =
rate_p (omega_sp - omega)``, a first-order lag of bandwidth rate_p; closing the attitude loop
gives ``s^2 + rate_p s + rate_p P`` per axis. rate_p = 20 1/s (far under the 250 Hz
sampling, 1571 rad/s; the 4.8 ms motor lag plus one sample of delay and the hold cost about
13 deg of phase at 20 rad/s) and P = 6.5 1/s give wn = 11.4 rad/s, zeta = 0.88: the cascade of
../shared/notes/facts.md ("Measured on main": 0.67 s from the paper's start); the same on
yaw (P = 4.0 there, for its 3.1 rad/s^2 of authority, settled in 0.85 s, not 0.56 s).
rate_i = 20 1/s^2 puts the integral's zero at 1 rad/s, a decade under the loop. rate_d =
0.02 (dimensionless), small on purpose: were the rate estimate's noise (about 0.009 rad/s RMS)
white at 250 Hz, its difference low-passed at 30 Hz would be about 1.7 rad/s^2 RMS, so the
D term adds at most about 0.03 rad/s^2 against rate_p's 0.18 rad/s^2 from the same noise
(measured from the paper's start: torque total variation 7.7 -> 8.6 N m on roll over 8 s
for rate_d 0 -> 0.02, settling unchanged).

Status (``ControlStatus``): ``s`` the rate error ``omega - omega_sp`` (rad/s), ``integral``
the integral term (rad/s^2), ``z`` the feedback acceleration ``(tau - omega x J omega) / J``
as applied.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from qst_mav import quat
from qst_mav.control.checks import check_update_inputs, vec3
from qst_mav.control.interface import ControlStatus, saturate
from qst_mav.control.reference import RefSample
from qst_mav.quat import Quat, Vec3

RAD2DEG = 180.0 / math.pi
I_FADE_RATE_RAD_S = math.radians(400.0)  # RateControl::updateIntegral's i_factor
Z_AXIS: Vec3 = (0.0, 0.0, 1.0)


def _clamp(x: float, lim: float) -> float:
    return lim if x > lim else -lim if x < -lim else x


class Px4CascadeController:
    """PX4-style cascade (module docstring); torque in N m, body FRD.

    Gains per axis (roll, pitch, yaw): ``attitude_p`` 1/s, ``rate_p`` 1/s, ``rate_i`` 1/s^2,
    ``rate_d`` dimensionless (all J-scaled: ``tau = J a``), ``rate_limit_rad_s``;
    ``integral_limit`` a fraction of ``torque_limit_nm``; ``d_cutoff_hz`` the D low-pass.
    """

    def __init__(
        self,
        inertia_kg_m2: Sequence[float],
        torque_limit_nm: Sequence[float],
        *,
        attitude_p: Sequence[float],
        yaw_weight: float,
        rate_limit_rad_s: Sequence[float],
        rate_p: Sequence[float],
        rate_i: Sequence[float],
        rate_d: Sequence[float],
        integral_limit: float,
        d_cutoff_hz: float = 30.0,
    ) -> None:
        if not 0.0 < yaw_weight <= 1.0:
            raise ValueError(f"yaw_weight must be in (0, 1], got {yaw_weight!r}")
        if not (0.0 <= integral_limit <= 1.0 and d_cutoff_hz > 0.0):
            raise ValueError("integral_limit must be in [0, 1] and d_cutoff_hz positive")
        self.inertia = vec3(inertia_kg_m2, "inertia_kg_m2", positive=True)
        self.torque_limit_nm = vec3(torque_limit_nm, "torque_limit_nm", positive=True)
        p = vec3(attitude_p, "attitude_p", positive=True)
        self.attitude_p: Vec3 = (p[0], p[1], p[2] / yaw_weight)  # setProportionalGain
        self.yaw_weight = yaw_weight
        self.rate_limit = vec3(rate_limit_rad_s, "rate_limit_rad_s", positive=True)
        self.rate_p = vec3(rate_p, "rate_p", positive=True)
        self.rate_i = vec3(rate_i, "rate_i")
        self.rate_d = vec3(rate_d, "rate_d")
        self.i_limit = tuple(
            integral_limit * t / j for t, j in zip(self.torque_limit_nm, self.inertia, strict=True)
        )
        self.d_tau_s = 1.0 / (2.0 * math.pi * d_cutoff_hz)
        self.reset()

    def reset(self) -> None:
        """Clear the integral and the derivative filter."""
        self._int = [0.0, 0.0, 0.0]
        self._omega_prev: Vec3 | None = None
        self._accel = [0.0, 0.0, 0.0]

    def _rate_setpoint(self, q: Quat, ref: RefSample) -> Vec3:
        """AttitudeControl::update: reduced attitude, yaw weight, P, feed-forward, limits."""
        qd = ref.q_d
        qd_red = quat.from_two_vectors(quat.rotate(q, Z_AXIS), quat.rotate(qd, Z_AXIS))
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = qd  # a tilt near 180 deg: the full attitude, as PX4
        else:
            qd_red = quat.mul(qd_red, q)
        mw, _, _, mz = quat.canonical(quat.mul(quat.conj(qd_red), qd))
        mw, mz = max(-1.0, min(1.0, mw)), max(-1.0, min(1.0, mz))
        w = self.yaw_weight
        yaw_part = (math.cos(w * math.acos(mw)), 0.0, 0.0, math.sin(w * math.asin(mz)))
        qd_w = quat.mul(qd_red, yaw_part)
        _, ex, ey, ez = quat.canonical(quat.mul(quat.conj(q), qd_w))
        ff = quat.rotate_inv(q, quat.rotate(qd, ref.omega_d_rad_s))
        p, lim = self.attitude_p, self.rate_limit
        return (
            _clamp(2.0 * ex * p[0] + ff[0], lim[0]),
            _clamp(2.0 * ey * p[1] + ff[1], lim[1]),
            _clamp(2.0 * ez * p[2] + ff[2], lim[2]),
        )

    def _measured_accel(self, omega: Vec3, dt_s: float) -> list[float]:
        """Low-passed finite difference of the measured rate (the D term's input)."""
        prev = self._omega_prev
        self._omega_prev = omega
        if prev is None:
            return self._accel
        alpha = dt_s / (dt_s + self.d_tau_s)
        a = self._accel
        for i in range(3):
            a[i] += alpha * ((omega[i] - prev[i]) / dt_s - a[i])
        return a

    def _integrate(self, err: Vec3, sign: tuple[int, int, int], dt_s: float) -> None:
        """RateControl::updateIntegral: anti-windup, i_factor fade, integrator limit."""
        for i in range(3):
            e = err[i]
            if sign[i] > 0:
                e = min(e, 0.0)
            elif sign[i] < 0:
                e = max(e, 0.0)
            f = e / I_FADE_RATE_RAD_S
            f = max(0.0, 1.0 - f * f)
            self._int[i] = _clamp(self._int[i] + f * self.rate_i[i] * e * dt_s, self.i_limit[i])

    def update(
        self, q: Quat, omega_rad_s: Vec3, ref: RefSample, dt_s: float
    ) -> tuple[Vec3, ControlStatus]:
        check_update_inputs(omega_rad_s, dt_s)
        q = quat.normalize(q)
        sp = self._rate_setpoint(q, ref)
        w = omega_rad_s
        err = (sp[0] - w[0], sp[1] - w[1], sp[2] - w[2])
        acc = self._measured_accel(w, dt_s)
        j, kp, kd, it = self.inertia, self.rate_p, self.rate_d, self._int
        gyro = quat.cross(w, (j[0] * w[0], j[1] * w[1], j[2] * w[2]))
        raw = tuple(j[i] * (kp[i] * err[i] + it[i] - kd[i] * acc[i]) + gyro[i] for i in range(3))
        tau, sat, sign = saturate((raw[0], raw[1], raw[2]), self.torque_limit_nm)
        self._integrate(err, sign, dt_s)
        z = tuple((tau[i] - gyro[i]) / j[i] for i in range(3))
        status = ControlStatus(
            (-err[0], -err[1], -err[2]),
            (it[0], it[1], it[2]),
            (z[0], z[1], z[2]),
            sat,
            quat.angle_between(q, ref.q_d) * RAD2DEG,
        )
        return tau, status
