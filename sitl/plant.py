"""The simulated vehicle: rigid-body attitude dynamics, actuators, rig mechanics, disturbances
and sensors. No I/O and no clock: time advances only through :meth:`Plant.step`.

Dynamics (eq 6-7): ``qdot = 1/2 S(q) omega``, ``J omegadot = -[omega x] J omega + u + d``
with a diagonal (principal) inertia J, integrated by classical RK4 at ``cfg.plant.step_s`` with
the torque held over the step (zero-order hold) and the quaternion renormalized after each step.
The state is one tuple of 7 floats with the named slices :data:`Q` and :data:`OMEGA`;
:func:`f` is the right-hand side ``f(t, x, u, params)``.

No gravity torque: the Quanser rig is balanced about its pivot and the paper's model has none.

Actuators (``cfg.actuators.kind``), all fed by normalized controls -1..1 through
``qst_mav.allocation`` so both ends of the link share one normalization and one mixer:

* ``quanser``: controls -> torque (:func:`qst_mav.allocation.from_controls`) -> four voltages
  (:class:`qst_mav.allocation.QuanserMixer`) -> a first-order lag per motor on the effective
  (thrust-producing) voltage, eq 16 reduced to its time constant -> the forward model back to
  torque. The logged voltages are the amplifier outputs.
* ``rotor``: the paper's rotor model (eq 10-12, :class:`qst_mav.allocation.RotorMixer`) around
  the hover thrust ``m g``; a first-order lag per rotor speed (eq 16); logged voltages are the
  steady-state voltages of eq 15-16 for the commanded speeds.
* ``ideal``: the torque itself through the first-order lag.

Disturbances (``cfg.disturbance``): a constant torque, scheduled pulses, a sinusoid per axis
(``A sin(2 pi f t + phase)``, derivative bounded by ``2 pi f A``) and Gauss-Markov noise.

The rig's mechanics: pitch and roll gimbal angles are limited by inelastic hard stops; at a
stop the angle is held and the gimbal rate into the stop is removed (the other gimbal rates
are kept), and the contact is reported (-1 lower stop, +1 upper stop, 0 free). This is a
kinematic projection, not a solution of the constrained dynamics: pinned at both stops, the
body torque's component along the free yaw joint still turns the rig in yaw.

Gimbal / encoder axis order (the Quanser 3-DOF Hover): yaw about the vertical base axis is the
outermost joint, then pitch, then roll innermost, i.e. ZYX Euler angles,
``q = q_z(yaw) q_y(pitch) q_x(roll)`` = :func:`qst_mav.quat.from_euler`. The three encoders
(yaw, pitch, roll) measure these angles; :func:`quantize_attitude` builds the attitude from
the quantized angles, and :func:`attitude_from_encoder_counts` does so from raw counts (the
Quanser bridge uses it with the rig's real counts).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from qst_mav import quat
from qst_mav.allocation import QuanserMixer, RotorMixer, from_controls
from qst_mav.config import Config, DisturbanceConfig, actuator_torque_authority
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.types import Quat, Vec3, Volts4

G_M_S2 = 9.80665

# Named slices of the 7-float state tuple x.
Q = slice(0, 4)
OMEGA = slice(4, 7)

State = tuple[float, float, float, float, float, float, float]

LOG_COLUMNS: tuple[str, ...] = (
    "t_s",
    "q_w",
    "q_x",
    "q_y",
    "q_z",
    "omega_x_rad_s",
    "omega_y_rad_s",
    "omega_z_rad_s",
    "tau_x_nm",
    "tau_y_nm",
    "tau_z_nm",
    "v_front_v",
    "v_back_v",
    "v_left_v",
    "v_right_v",
    "d_x_nm",
    "d_y_nm",
    "d_z_nm",
    "stop_roll",
    "stop_pitch",
    "armed",
)


@dataclass(frozen=True, slots=True)
class BodyParams:
    """Principal inertia (kg m^2) of the rigid body of eq 7."""

    jx: float
    jy: float
    jz: float


def f(t: float, x: Sequence[float], u: Vec3, p: BodyParams) -> State:
    """Right-hand side of eq 6-7: ``xdot`` for ``x = (q, omega)`` and total body torque u.

    ``qdot = 1/2 S(q) omega`` (eq 6); ``omegadot = J^-1 (-[omega x] J omega + u)`` (eq 7, with
    the disturbance d already added into u). Autonomous: t is accepted for the usual signature.
    """
    qw, qx, qy, qz, wx, wy, wz = x
    jx, jy, jz = p.jx, p.jy, p.jz
    return (
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx - qz * wy + qy * wz),
        0.5 * (qz * wx + qw * wy - qx * wz),
        0.5 * (-qy * wx + qx * wy + qw * wz),
        (u[0] - (jz - jy) * wy * wz) / jx,
        (u[1] - (jx - jz) * wz * wx) / jy,
        (u[2] - (jy - jx) * wx * wy) / jz,
    )


def rk4_step(t: float, x: State, u: Vec3, p: BodyParams, h: float) -> State:
    """One classical RK4 step of :func:`f` with u held, then the quaternion renormalized.

    The four stages are :func:`f` written out inline on plain floats (the plant's hot path:
    no stage tuples, no calls); the arithmetic is the same, term for term, so the result is
    bit-identical to the generic form (``tests/test_plant.py``). t is unused (f is autonomous).
    """
    hh = 0.5 * h
    h6 = h / 6.0
    jx, jy, jz = p.jx, p.jy, p.jz
    cx, cy, cz = jz - jy, jx - jz, jy - jx
    u0, u1, u2 = u
    x0, x1, x2, x3, x4, x5, x6 = x
    # Stage a: f at x.
    a0 = 0.5 * (-x1 * x4 - x2 * x5 - x3 * x6)
    a1 = 0.5 * (x0 * x4 - x3 * x5 + x2 * x6)
    a2 = 0.5 * (x3 * x4 + x0 * x5 - x1 * x6)
    a3 = 0.5 * (-x2 * x4 + x1 * x5 + x0 * x6)
    a4 = (u0 - cx * x5 * x6) / jx
    a5 = (u1 - cy * x6 * x4) / jy
    a6 = (u2 - cz * x4 * x5) / jz
    # Stage b: f at x + h/2 a.
    s0, s1, s2, s3 = x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3
    s4, s5, s6 = x4 + hh * a4, x5 + hh * a5, x6 + hh * a6
    b0 = 0.5 * (-s1 * s4 - s2 * s5 - s3 * s6)
    b1 = 0.5 * (s0 * s4 - s3 * s5 + s2 * s6)
    b2 = 0.5 * (s3 * s4 + s0 * s5 - s1 * s6)
    b3 = 0.5 * (-s2 * s4 + s1 * s5 + s0 * s6)
    b4 = (u0 - cx * s5 * s6) / jx
    b5 = (u1 - cy * s6 * s4) / jy
    b6 = (u2 - cz * s4 * s5) / jz
    # Stage c: f at x + h/2 b.
    s0, s1, s2, s3 = x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3
    s4, s5, s6 = x4 + hh * b4, x5 + hh * b5, x6 + hh * b6
    c0 = 0.5 * (-s1 * s4 - s2 * s5 - s3 * s6)
    c1 = 0.5 * (s0 * s4 - s3 * s5 + s2 * s6)
    c2 = 0.5 * (s3 * s4 + s0 * s5 - s1 * s6)
    c3 = 0.5 * (-s2 * s4 + s1 * s5 + s0 * s6)
    c4 = (u0 - cx * s5 * s6) / jx
    c5 = (u1 - cy * s6 * s4) / jy
    c6 = (u2 - cz * s4 * s5) / jz
    # Stage d: f at x + h c.
    s0, s1, s2, s3 = x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3
    s4, s5, s6 = x4 + h * c4, x5 + h * c5, x6 + h * c6
    d0 = 0.5 * (-s1 * s4 - s2 * s5 - s3 * s6)
    d1 = 0.5 * (s0 * s4 - s3 * s5 + s2 * s6)
    d2 = 0.5 * (s3 * s4 + s0 * s5 - s1 * s6)
    d3 = 0.5 * (-s2 * s4 + s1 * s5 + s0 * s6)
    y0 = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
    y1 = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
    y2 = x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    y3 = x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
    n = 1.0 / math.sqrt(y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3)
    z4 = x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + (u0 - cx * s5 * s6) / jx)
    z5 = x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + (u1 - cy * s6 * s4) / jy)
    z6 = x6 + h6 * (a6 + 2.0 * b6 + 2.0 * c6 + (u2 - cz * s4 * s5) / jz)
    return (y0 * n, y1 * n, y2 * n, y3 * n, z4, z5, z6)


# ---- encoders ---------------------------------------------------------------------------------


def quantize_angle(angle_rad: float, counts_per_rev: int) -> float:
    """An angle as an encoder with ``counts_per_rev`` counts reports it (nearest count)."""
    res = 2.0 * math.pi / counts_per_rev
    return round(angle_rad / res) * res


def encoder_counts(q: Quat, counts_per_rev: int) -> tuple[int, int, int]:
    """The (yaw, pitch, roll) encoder counts of attitude q, in the rig's ZYX gimbal order."""
    roll, pitch, yaw = quat.to_euler(q)
    k = counts_per_rev / (2.0 * math.pi)
    return (round(yaw * k), round(pitch * k), round(roll * k))


def attitude_from_encoder_counts(
    yaw_counts: int, pitch_counts: int, roll_counts: int, counts_per_rev: int
) -> Quat:
    """The attitude ``q_z(yaw) q_y(pitch) q_x(roll)`` from the rig's three encoder counts."""
    res = 2.0 * math.pi / counts_per_rev
    return quat.from_euler(roll_counts * res, pitch_counts * res, yaw_counts * res)


def quantize_attitude(q: Quat, counts_per_rev: int) -> Quat:
    """q as the rig's encoders see it: each ZYX gimbal angle rounded to one count."""
    return attitude_from_encoder_counts(*encoder_counts(q, counts_per_rev), counts_per_rev)


# ---- helpers ----------------------------------------------------------------------------------


class _Normals:
    """Standard normal triples from a Generator, drawn in blocks (one numpy call per 1024)."""

    def __init__(self, rng: np.random.Generator, block: int = 1024) -> None:
        self._rng = rng
        self._block = block
        self._buf: list[list[float]] = []
        self._i = 0

    def next3(self) -> tuple[float, float, float]:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal((self._block, 3)).tolist()
            self._i = 0
        a = self._buf[self._i]
        self._i += 1
        return (a[0], a[1], a[2])


def _lag_alpha(h: float, tau_s: float) -> float:
    """Exact first-order-lag gain over a step h with the input held (1 = no lag)."""
    return 1.0 if tau_s <= 0.0 else 1.0 - math.exp(-h / tau_s)


def _euler_rates(q: Quat, w: Vec3) -> tuple[float, float, float, float, float, float]:
    """ZYX angles and their rates from body rates: (roll, pitch, yaw, rolld, pitchd, yawd)."""
    roll, pitch, yaw = quat.to_euler(q)
    sr, cr = math.sin(roll), math.cos(roll)
    cp, tp = math.cos(pitch), math.tan(pitch)
    wx, wy, wz = w
    rolld = wx + (sr * wy + cr * wz) * tp
    pitchd = cr * wy - sr * wz
    yawd = (sr * wy + cr * wz) / cp
    return roll, pitch, yaw, rolld, pitchd, yawd


def _body_rates(roll: float, pitch: float, rolld: float, pitchd: float, yawd: float) -> Vec3:
    """Body rates from ZYX angle rates (the inverse of :func:`_euler_rates`)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (rolld - sp * yawd, cr * pitchd + sr * cp * yawd, -sr * pitchd + cr * cp * yawd)


# ---- the plant --------------------------------------------------------------------------------


class Plant:
    """Rigid body + actuators + hard stops + disturbances + sensors, stepped at ``step_s``.

    Build with :meth:`from_config`. ``t_s``, ``q`` and ``omega_rad_s`` are the true state;
    :meth:`measure_attitude` / :meth:`measure_gyro` are what the vehicle's sensors report.
    """

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        pc, ac, dc, sc = cfg.plant, cfg.actuators, cfg.disturbance, cfg.sensors
        self.cfg = cfg
        self.params = BodyParams(*pc.inertia_kg_m2)
        self.step_s = pc.step_s
        self._k = 0
        self._t_goal_s = 0.0
        q0 = quat.normalize(pc.initial_attitude)
        self._x: State = (*q0, *pc.initial_rate_rad_s)

        # Independent streams, so that e.g. a changed sensor rate leaves the disturbance alone.
        rng_dist, rng_gyro, rng_att = rng.spawn(3)

        # Actuators.
        self.kind = ac.kind
        self.authority_nm: Vec3 = actuator_torque_authority(ac)
        self._alpha = _lag_alpha(self.step_s, ac.time_constant_s)
        self._quanser = QuanserMixer(ac) if ac.kind == "quanser" else None
        self._rotor = RotorMixer(ac) if ac.kind == "rotor" else None
        self._hover_thrust_n = pc.mass_kg * G_M_S2
        self._vmax = ac.voltage_limit_v
        self._cmd4: Volts4 = (0.0, 0.0, 0.0, 0.0)  # volts (quanser) or rotor speeds (rotor)
        self._act4: Volts4 = (0.0, 0.0, 0.0, 0.0)  # lagged state of the same
        self._v_cmd: Volts4 = (0.0, 0.0, 0.0, 0.0)
        self._tau_cmd: Vec3 = (0.0, 0.0, 0.0)
        self._tau_act: Vec3 = (0.0, 0.0, 0.0)  # lagged / produced torque
        self._tau_applied: Vec3 = (0.0, 0.0, 0.0)  # held over the last step (for the log)

        # Mechanics.
        self._stop_roll = pc.hard_stop_roll_rad
        self._stop_pitch = pc.hard_stop_pitch_rad
        self._has_stops = self._stop_roll is not None or self._stop_pitch is not None
        self._sin_stop_pitch = math.sin(self._stop_pitch) if self._stop_pitch is not None else 2.0
        self.stop_contact: tuple[int, int] = (0, 0)  # (roll, pitch): -1, 0, +1

        self._init_disturbance(dc, rng_dist)

        # Sensors.
        self._gyro_noise = _Normals(rng_gyro)
        self._att_noise = _Normals(rng_att)
        self._gyro_sigma = sc.gyro_noise_density * math.sqrt(sc.imu_rate_hz)
        self._bias_rw = sc.gyro_bias_random_walk
        self.gyro_bias_rad_s: Vec3 = sc.gyro_initial_bias_rad_s
        self._last_gyro_t_s = 0.0
        self._counts = sc.encoder_counts_per_rev
        self._att_sigma = sc.attitude_noise_rad
        self._delay_steps = round(sc.transport_delay_s / self.step_s)
        self._history: deque[State] = deque(maxlen=self._delay_steps + 1)
        self._history.append(self._x)

    def _init_disturbance(self, dc: DisturbanceConfig, rng_dist: np.random.Generator) -> None:
        """Disturbances (body frame, added to u in eq 7)."""
        self._d_const: Vec3 = dc.constant_nm
        # Pulse windows in whole steps [k0, k1), so float round-off cannot move an edge.
        self._pulses: list[tuple[int, int, Vec3]] = []
        for p in dc.pulses:
            m = p.magnitude_nm
            v: Vec3 = {
                "roll": (m, 0.0, 0.0),
                "pitch": (0.0, m, 0.0),
                "yaw": (0.0, 0.0, m),
                "roll+pitch": (m, m, 0.0),
            }[p.axis]
            k0 = round(p.t_s / self.step_s)
            self._pulses.append((k0, k0 + max(1, round(p.duration_s / self.step_s)), v))
        self._rand_std = dc.random_std_nm
        # Gauss-Markov (first-order low-pass) random torque with the configured stationary std.
        self._rand_a = math.exp(-2.0 * math.pi * dc.random_bandwidth_hz * self.step_s)
        self._rand_b = self._rand_std * math.sqrt(1.0 - self._rand_a * self._rand_a)
        self._rand: Vec3 = (0.0, 0.0, 0.0)
        self._dist_noise = _Normals(rng_dist)
        if self._rand_std > 0.0:
            n = self._dist_noise.next3()
            s = self._rand_std
            self._rand = (s * n[0], s * n[1], s * n[2])
        self._sine_amp: Vec3 = dc.sine_amplitude_nm
        self._sine_on = any(a > 0.0 for a in dc.sine_amplitude_nm)
        self._sine_w = 2.0 * math.pi * dc.sine_frequency_hz
        self._sine_phase: Vec3 = dc.sine_phase_rad
        self.disturbance_nm: Vec3 = (0.0, 0.0, 0.0)

    @classmethod
    def from_config(cls, cfg: Config, rng: np.random.Generator) -> Plant:
        """A plant at ``cfg.plant.initial_attitude`` and rate, motors off, t = 0."""
        return cls(cfg, rng)

    # ---- state ----

    @property
    def t_s(self) -> float:
        return self._k * self.step_s

    @property
    def steps(self) -> int:
        return self._k

    @property
    def q(self) -> Quat:
        x = self._x
        return (x[0], x[1], x[2], x[3])

    @property
    def omega_rad_s(self) -> Vec3:
        x = self._x
        return (x[4], x[5], x[6])

    @property
    def state(self) -> State:
        return self._x

    def set_state(self, q: Quat, omega_rad_s: Vec3) -> None:
        """Place the body at attitude q (normalized) with body rates omega; time unchanged."""
        qn = quat.normalize(q)
        w = tuple(float(v) for v in omega_rad_s)
        if len(w) != 3 or not all(math.isfinite(v) for v in w):
            raise ValueError(f"omega_rad_s must be three finite numbers, got {omega_rad_s!r}")
        self._x = (qn[0], qn[1], qn[2], qn[3], w[0], w[1], w[2])
        self._history.clear()
        self._history.append(self._x)

    # ---- actuators ----

    @property
    def applied_torque_nm(self) -> Vec3:
        """Actuator torque held over the last step (without the disturbance)."""
        return self._tau_applied

    @property
    def commanded_torque_nm(self) -> Vec3:
        return self._tau_cmd

    @property
    def voltages_v(self) -> Volts4:
        """Motor voltages (front, back, left, right); zeros for ideal actuators."""
        return self._v_cmd

    def command_controls(self, c: Sequence[float]) -> None:
        """Normalized roll, pitch, yaw controls in -1..1 (SET_ACTUATOR_CONTROL_TARGET group 0).

        Raises ValueError on a NaN, infinite or out-of-range control: nothing is applied.
        """
        if len(c) < 3:
            raise ValueError(f"need three controls (roll, pitch, yaw), got {len(c)}")
        c3 = (float(c[0]), float(c[1]), float(c[2]))
        for v in c3:
            if not (-1.0 <= v <= 1.0):  # also false for NaN
                raise ValueError(f"control {v!r} is not a number in -1..1")
        self.command_torque(from_controls(c3, self.authority_nm))

    def command_torque(self, tau_nm: Vec3) -> None:
        """Body torque demand (N m), through the mixer and its limits."""
        t3 = (float(tau_nm[0]), float(tau_nm[1]), float(tau_nm[2]))
        if not all(math.isfinite(v) for v in t3):
            raise ValueError(f"torque {tau_nm!r} is not finite")
        if self._quanser is not None:
            alloc = self._quanser.allocate(t3)
            self._cmd4 = alloc.commands
            self._v_cmd = alloc.commands
            self._tau_cmd = alloc.achieved_nm
        elif self._rotor is not None:
            alloc = self._rotor.allocate(t3, self._hover_thrust_n)
            speeds = tuple(math.sqrt(max(w2, 0.0)) for w2 in alloc.commands)
            self._cmd4 = speeds  # type: ignore[assignment]
            vm = self._vmax
            self._v_cmd = tuple(  # type: ignore[assignment]
                min(self._rotor.steady_state_voltage(s), vm) for s in speeds
            )
            # Rotor numbering 1..4 = front, left, back, right; voltages are front, back, l, r.
            v = self._v_cmd
            self._v_cmd = (v[0], v[2], v[1], v[3])
            self._tau_cmd = alloc.achieved_nm
        else:
            lim = self.authority_nm
            self._tau_cmd = (
                max(-lim[0], min(lim[0], t3[0])),
                max(-lim[1], min(lim[1], t3[1])),
                max(-lim[2], min(lim[2], t3[2])),
            )

    def motors_off(self) -> None:
        """Disarmed: no voltage, no rotor speed, no torque (the lag still applies)."""
        self._cmd4 = (0.0, 0.0, 0.0, 0.0)
        self._v_cmd = (0.0, 0.0, 0.0, 0.0)
        self._tau_cmd = (0.0, 0.0, 0.0)

    def command_voltages(self, v: Sequence[float]) -> None:
        """Four motor voltages (front, back, left, right) as the rig bridge writes them to the
        amplifiers (Quanser actuators only), limited to +/-V_max; the same lag and forward model
        as :meth:`command_torque`. Raises ValueError on other actuators or a non-finite voltage:
        nothing is applied."""
        if self._quanser is None:
            raise ValueError(f"command_voltages needs quanser actuators, not {self.kind!r}")
        if len(v) != 4:
            raise ValueError(f"need four voltages (front, back, left, right), got {len(v)}")
        v4 = (float(v[0]), float(v[1]), float(v[2]), float(v[3]))
        if not all(math.isfinite(x) for x in v4):
            raise ValueError(f"voltages {v!r} are not finite")
        v4 = self._quanser.clip(v4)
        self._cmd4 = v4
        self._v_cmd = v4
        self._tau_cmd = self._quanser.torques(v4)

    def _update_actuators(self) -> None:
        a = self._alpha
        if self._quanser is not None or self._rotor is not None:
            s, c = self._act4, self._cmd4
            self._act4 = (
                s[0] + a * (c[0] - s[0]),
                s[1] + a * (c[1] - s[1]),
                s[2] + a * (c[2] - s[2]),
                s[3] + a * (c[3] - s[3]),
            )
            if self._quanser is not None:
                self._tau_act = self._quanser.torques(self._act4)
            else:
                assert self._rotor is not None
                sp = self._act4
                self._tau_act = self._rotor.torques(
                    (sp[0] * sp[0], sp[1] * sp[1], sp[2] * sp[2], sp[3] * sp[3])
                )[0]
        else:
            s3, c3 = self._tau_act, self._tau_cmd
            self._tau_act = (
                s3[0] + a * (c3[0] - s3[0]),
                s3[1] + a * (c3[1] - s3[1]),
                s3[2] + a * (c3[2] - s3[2]),
            )

    # ---- disturbance ----

    def _disturbance(self, k: int) -> Vec3:
        """d of eq 7 held over step k: constant + scheduled pulses + a sinusoid (its value at
        the step's start) + Gauss-Markov noise."""
        dx, dy, dz = self._d_const
        if self._sine_on:
            wt, amp, ph = self._sine_w * k * self.step_s, self._sine_amp, self._sine_phase
            dx += amp[0] * math.sin(wt + ph[0])
            dy += amp[1] * math.sin(wt + ph[1])
            dz += amp[2] * math.sin(wt + ph[2])
        for k0, k1, v in self._pulses:
            if k0 <= k < k1:
                dx += v[0]
                dy += v[1]
                dz += v[2]
        if self._rand_std > 0.0:
            r, a, b = self._rand, self._rand_a, self._rand_b
            dx += r[0]
            dy += r[1]
            dz += r[2]
            n = self._dist_noise.next3()
            self._rand = (a * r[0] + b * n[0], a * r[1] + b * n[1], a * r[2] + b * n[2])
        return (dx, dy, dz)

    # ---- stepping ----

    def step(self) -> None:
        """Advance one ``step_s``: actuator torque and disturbance held over the step."""
        h = self.step_s
        t = self._k * h
        self._update_actuators()
        tau = self._tau_act
        d = self._disturbance(self._k)
        self._tau_applied = tau
        self.disturbance_nm = d
        x = rk4_step(t, self._x, (tau[0] + d[0], tau[1] + d[1], tau[2] + d[2]), self.params, h)
        if self._has_stops:
            x = self._hard_stops(x)
        self._x = x
        self._k += 1
        if self._delay_steps:
            self._history.append(x)

    def advance(self, dt_s: float) -> int:
        """Advance by dt_s (rounded to whole steps, remainders carried); returns steps taken."""
        self._t_goal_s = max(self._t_goal_s, self.t_s) + dt_s
        n = 0
        h = self.step_s
        while (self._k + 1) * h <= self._t_goal_s + 1e-9 * h:
            self.step()
            n += 1
        return n

    def _hard_stops(self, x: State) -> State:
        """Inelastic pitch/roll stops on the ZYX gimbal angles: hold the angle at the limit and
        remove the gimbal rate into the stop."""
        qw, qx, qy, qz = x[0], x[1], x[2], x[3]
        sinp = 2.0 * (qw * qy - qx * qz)
        lim_r = self._stop_roll
        need = abs(sinp) > self._sin_stop_pitch
        if not need and lim_r is not None:
            roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
            need = abs(roll) > lim_r
        if not need:
            self.stop_contact = (0, 0)
            return x
        q = (qw, qx, qy, qz)
        roll, pitch, yaw, rolld, pitchd, yawd = _euler_rates(q, (x[4], x[5], x[6]))
        cr = cp = 0
        lim_p = self._stop_pitch
        if lim_p is not None and abs(pitch) > lim_p:
            cp = 1 if pitch > 0 else -1
            pitch = cp * lim_p
            if pitchd * cp > 0.0:
                pitchd = 0.0
        if lim_r is not None and abs(roll) > lim_r:
            cr = 1 if roll > 0 else -1
            roll = cr * lim_r
            if rolld * cr > 0.0:
                rolld = 0.0
        self.stop_contact = (cr, cp)
        qn = quat.from_euler(roll, pitch, yaw)
        if qn[0] * qw + qn[1] * qx + qn[2] * qy + qn[3] * qz < 0.0:  # keep the sign continuous
            qn = (-qn[0], -qn[1], -qn[2], -qn[3])
        w = _body_rates(roll, pitch, rolld, pitchd, yawd)
        return (qn[0], qn[1], qn[2], qn[3], w[0], w[1], w[2])

    # ---- sensors ----

    def _measured_state(self) -> State:
        return self._history[0] if self._delay_steps else self._x

    def measure_attitude(self) -> AttitudeSample:
        """The attitude sensor: true q (``transport_delay_s`` old, stamped now), rotated by
        white noise of ``attitude_noise_rad`` per body axis, then quantized by the encoders."""
        x = self._measured_state()
        q: Quat = (x[0], x[1], x[2], x[3])
        if self._att_sigma > 0.0:
            n = self._att_noise.next3()
            s = self._att_sigma
            q = quat.mul(q, quat.from_rotvec((s * n[0], s * n[1], s * n[2])))
        if self._counts > 0:
            q = quantize_attitude(q, self._counts)
        return AttitudeSample(self.t_s, q)

    def measure_gyro(self) -> GyroSample:
        """The gyro: true rate + bias + white noise. White noise std is
        ``gyro_noise_density * sqrt(imu_rate_hz)`` per sample; the bias is a random walk with
        ``gyro_bias_random_walk * sqrt(dt)`` per elapsed dt since the last reading."""
        t = self.t_s
        dt = t - self._last_gyro_t_s
        self._last_gyro_t_s = t
        b = self.gyro_bias_rad_s
        if self._bias_rw > 0.0 and dt > 0.0:
            n = self._gyro_noise.next3()
            s = self._bias_rw * math.sqrt(dt)
            b = (b[0] + s * n[0], b[1] + s * n[1], b[2] + s * n[2])
            self.gyro_bias_rad_s = b
        x = self._measured_state()
        w0, w1, w2 = x[4] + b[0], x[5] + b[1], x[6] + b[2]
        if self._gyro_sigma > 0.0:
            n = self._gyro_noise.next3()
            s = self._gyro_sigma
            w0, w1, w2 = w0 + s * n[0], w1 + s * n[1], w2 + s * n[2]
        return GyroSample(t, (w0, w1, w2))

    # ---- log ----

    def log_values(self, armed: bool) -> tuple[float | int, ...]:
        """One ground-truth row in :data:`LOG_COLUMNS` order: the state at ``t_s`` and the
        torque, voltages and disturbance held over the step that ended there."""
        x = self._x
        tau = self._tau_applied
        v = self._v_cmd
        d = self.disturbance_nm
        c = self.stop_contact
        return (
            self._k * self.step_s,
            *x,
            *tau,
            *v,
            *d,
            c[0],
            c[1],
            1 if armed else 0,
        )
