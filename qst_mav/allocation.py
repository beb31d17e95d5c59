"""Torque allocation: body torques to actuator commands and back.

Three pieces, shared by the daemon, the SITL and the rig bridge so both ends of the link agree:

* :func:`to_controls` / :func:`from_controls`: torques (N m) to SET_ACTUATOR_CONTROL_TARGET
  group 0 controls in -1..1 (roll, pitch, yaw; throttle 0..1), normalized by the actuators'
  per-axis authority (:func:`qst_mav.config.actuator_torque_authority`).
* :class:`QuanserMixer`: the 3-DOF Hover's linear voltage model (Quanser user manual), torques
  to the four motor voltages (front, back, left, right) around the bias voltage, and back.
* :class:`RotorMixer`: the paper's rotor model (eq 10-12) to squared rotor speeds, and eq 15-16
  at steady state to motor voltages.

Frames: body FRD. Positive roll lowers the right arm, positive pitch raises the nose, positive
yaw turns the nose right.

Both mixers are written per motor pair: the pair that makes a roll (or pitch) torque runs at
``c +/- a``, its differential ``a`` giving the torque and its common mode ``c`` sharing in the
yaw torque (the two pairs spin opposite ways) and in the bias (Quanser) or thrust (rotor
model). When a demand is infeasible the priority is, as in PX4's mixer: (1) roll and pitch,
each clipped only to what its pair can give on its own; (2) yaw, from what the common modes
have left; (3) the bias voltage (or the thrust), kept exactly whenever the torques allow and
otherwise moved as little as the limits need. So a roll or pitch demand is never distorted by a
yaw demand, and the full per-axis authority of :func:`qst_mav.config.actuator_torque_authority`
(which the normalization to -1..1 uses) is really reachable: with the rig's 2 V bias held
fixed, a pair's differential could only reach 2 x 22 V instead of 2 x 24 V, and a control of
1.0 would make 8 % less torque than the normalization says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from qst_mav.config import ActuatorConfig
from qst_mav.types import Vec3, Volts4


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _beyond(x: float, limit: float) -> bool:
    """Clipping x to limit is a real saturation, not rounding at exactly full authority."""
    return abs(x) - abs(limit) > 1e-9 * max(abs(limit), 1.0)


def to_controls(tau_nm: Vec3, authority_nm: Vec3) -> tuple[Vec3, tuple[bool, bool, bool]]:
    """Torques to normalized controls in -1..1, with a per-axis saturation flag."""
    out = []
    sat = []
    for t, a in zip(tau_nm, authority_nm, strict=True):
        c = t / a
        s = c > 1.0 or c < -1.0
        out.append(1.0 if c > 1.0 else -1.0 if c < -1.0 else c)
        sat.append(s)
    return (out[0], out[1], out[2]), (sat[0], sat[1], sat[2])


def from_controls(controls: Vec3, authority_nm: Vec3) -> Vec3:
    """Normalized controls back to torques (N m); the vehicle side of :func:`to_controls`."""
    return (
        controls[0] * authority_nm[0],
        controls[1] * authority_nm[1],
        controls[2] * authority_nm[2],
    )


@dataclass(frozen=True)
class Allocation:
    """A mixer's answer: actuator commands, the torque they really make, and saturation."""

    commands: Volts4  # volts (Quanser) or squared rotor speeds (rotor model)
    achieved_nm: Vec3
    saturated: bool


class QuanserMixer:
    """The Quanser 3-DOF Hover's mixer, linear in voltage.

    Forward model: ``tau_roll = L Kf (V_l - V_r)``, ``tau_pitch = L Kf (V_f - V_b)``,
    ``tau_yaw = Kt (V_l + V_r - V_f - V_b)`` (front/back propellers turn one way, left/right
    the other). Motors idle at the bias voltage; voltages are limited to +/-V_max.
    """

    def __init__(self, a: ActuatorConfig) -> None:
        self.kf = a.kf_n_per_v
        self.kt = a.kt_nm_per_v
        self.arm = a.arm_length_m
        self.vmax = a.voltage_limit_v
        self.bias = a.bias_voltage_v
        self._rp_gain = 1.0 / (2.0 * self.arm * self.kf)  # V per N m of roll/pitch
        self._y_gain = 1.0 / (4.0 * self.kt)  # V per N m of yaw

    def torques(self, v: Volts4) -> Vec3:
        """Forward model: four voltages (front, back, left, right) to body torques."""
        vf, vb, vl, vr = v
        lk = self.arm * self.kf
        return (lk * (vl - vr), lk * (vf - vb), self.kt * (vl + vr - vf - vb))

    def allocate(self, tau_nm: Vec3) -> Allocation:
        """Torques to voltages (front, back, left, right): roll/pitch, then yaw, then bias.

        ``V_f,b = c_fb +/- a_p``, ``V_l,r = c_lr +/- a_r`` with ``a = tau / (2 L Kf)`` and
        ``c_lr - c_fb = tau_yaw / (2 Kt)``; the mean of c_lr and c_fb is the bias if the limits
        allow it (see the module docstring).
        """
        vmax = self.vmax
        a_r = self._rp_gain * tau_nm[0]
        a_p = self._rp_gain * tau_nm[1]
        sat = False
        if abs(a_r) > vmax:
            a_r, sat = math.copysign(vmax, a_r), sat or _beyond(a_r, vmax)
        if abs(a_p) > vmax:
            a_p, sat = math.copysign(vmax, a_p), sat or _beyond(a_p, vmax)
        m_lr = vmax - abs(a_r)  # |c_lr| <= m_lr keeps both of that pair within +/-vmax
        m_fb = vmax - abs(a_p)
        y = 2.0 * self._y_gain * tau_nm[2]  # c_lr - c_fb
        if abs(y) > m_lr + m_fb:
            y, sat = math.copysign(m_lr + m_fb, y), sat or _beyond(y, m_lr + m_fb)
        c_lr, c_fb = _common_modes(y, -m_lr, m_lr, -m_fb, m_fb, self.bias)
        v = (c_fb + a_p, c_fb - a_p, c_lr + a_r, c_lr - a_r)
        return Allocation(v, self.torques(v), sat)

    def clip(self, v: Volts4) -> Volts4:
        """The amplifier's output limit applied to each motor."""
        m = self.vmax
        return (_clip(v[0], -m, m), _clip(v[1], -m, m), _clip(v[2], -m, m), _clip(v[3], -m, m))


class RotorMixer:
    """The paper's rotor model, eq 10-12: squared rotor speeds to torques and thrust.

    Rotors 1..4 are front, left, back, right (the paper's Fig 1 numbering): ``u1 = l b
    (W2 - W4)``, ``u2 = l b (W1 - W3)``, ``u3 = rho (W1 - W2 + W3 - W4)``, ``uz = b sum W``
    with ``W = Omega^2``. The paper's roll "to the right" with rotor 2 is taken as positive
    FRD roll. Speeds are limited to 0..Omega_max.
    """

    def __init__(self, a: ActuatorConfig) -> None:
        self.l = a.arm_length_m
        self.b = a.thrust_factor
        self.rho = a.drag_factor
        self.speed_sq_max = (
            a.max_rotor_speed_rad_s**2
        )  # (rad/s)^2: the mixer works in squared speeds
        self.r = a.motor_resistance_ohm
        self.ke = a.motor_ke_v_s
        self.km = a.motor_km_nm_a

    def torques(self, w: Volts4) -> tuple[Vec3, float]:
        """Eq 10-12 and the thrust equation: squared speeds to (torques, thrust)."""
        w1, w2, w3, w4 = w
        lb = self.l * self.b
        return (
            (lb * (w2 - w4), lb * (w1 - w3), self.rho * (w1 - w2 + w3 - w4)),
            self.b * (w1 + w2 + w3 + w4),
        )

    def allocate(self, tau_nm: Vec3, thrust_n: float) -> Allocation:
        """Inverse of eq 10-12 with speeds kept in range: roll/pitch, then yaw, then thrust.

        ``W1,3 = c13 +/- d_p``, ``W2,4 = c24 +/- d_r`` with ``d = tau / (2 l b)`` and
        ``c13 - c24 = tau_yaw / (2 rho)``; the mean of c13 and c24 is ``thrust / (4 b)`` if
        the limits allow it (see the module docstring).
        """
        lb = self.l * self.b
        half = 0.5 * self.speed_sq_max
        d_r = tau_nm[0] / (2.0 * lb)
        d_p = tau_nm[1] / (2.0 * lb)
        sat = False
        if abs(d_r) > half:
            d_r, sat = math.copysign(half, d_r), sat or _beyond(d_r, half)
        if abs(d_p) > half:
            d_p, sat = math.copysign(half, d_p), sat or _beyond(d_p, half)
        # 0 <= c +/- d <= speed_sq_max
        lo13, hi13 = abs(d_p), self.speed_sq_max - abs(d_p)
        lo24, hi24 = abs(d_r), self.speed_sq_max - abs(d_r)
        y = tau_nm[2] / (2.0 * self.rho)  # c13 - c24
        if y > hi13 - lo24:
            y, sat = hi13 - lo24, sat or _beyond(y, hi13 - lo24)
        elif y < lo13 - hi24:
            y, sat = lo13 - hi24, sat or _beyond(y, lo13 - hi24)
        c13, c24 = _common_modes(y, lo13, hi13, lo24, hi24, thrust_n / (4.0 * self.b))
        w = (c13 + d_p, c24 + d_r, c13 - d_p, c24 - d_r)
        return Allocation(w, self.torques(w)[0], sat)

    def steady_state_voltage(self, omega_rad_s: float) -> float:
        """Eq 15-16 at steady state, with the propeller's drag load rho Omega^2 that eq 16
        drops (without it the motor would need only ``Ke Omega``): ``v = Ke Omega + R rho
        Omega^2 / K_M``."""
        return self.ke * omega_rad_s + self.r * self.rho * omega_rad_s * omega_rad_s / self.km


def _common_modes(
    y: float, lo1: float, hi1: float, lo2: float, hi2: float, mean: float
) -> tuple[float, float]:
    """Common modes c1, c2 with ``c1 - c2 = y``, ``c1`` in [lo1, hi1], ``c2`` in [lo2, hi2] and
    their mean as close to ``mean`` as those allow (y must be feasible)."""
    lo = max(lo1 - 0.5 * y, lo2 + 0.5 * y)
    hi = min(hi1 - 0.5 * y, hi2 + 0.5 * y)
    m = _clip(mean, lo, hi) if lo <= hi else 0.5 * (lo + hi)  # lo > hi only by rounding
    return m + 0.5 * y, m - 0.5 * y


def max_thrust_n(a: ActuatorConfig) -> float:
    """Total thrust at full command (N): Quanser ``4 Kf V_max``, rotor model ``4 b Omega_max^2``;
    ideal actuators make no thrust (0)."""
    if a.kind == "quanser":
        return 4.0 * a.kf_n_per_v * a.voltage_limit_v
    if a.kind == "rotor":
        return 4.0 * a.thrust_factor * a.max_rotor_speed_rad_s**2
    return 0.0


def to_throttle(thrust_n: float, max_thrust: float) -> float:
    """Thrust (N) to the group-0 throttle control in 0..1 (0 when there is no thrust)."""
    if max_thrust <= 0.0 or not thrust_n > 0.0:
        return 0.0
    return _clip(thrust_n / max_thrust, 0.0, 1.0)
