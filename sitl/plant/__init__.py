"""The simulated vehicle: rigid-body attitude dynamics, actuators, rig mechanics, disturbances
and sensors. No I/O and no clock: time advances only through :meth:`Plant.step`.

:class:`Plant` composes the parts, each in its own module:

* :mod:`qst_mav.sitl.plant.dynamics`: eq 6-7, ``f(t, x, u, params)`` and its RK4 step at
  ``cfg.plant.step_s`` (torque held over the step, quaternion renormalized);
* :mod:`qst_mav.sitl.plant.actuators`: ``cfg.actuators.kind`` (Quanser motors, the paper's
  rotors, ideal), fed by normalized controls through :mod:`qst_mav.allocation`, with lags;
* :mod:`qst_mav.sitl.plant.disturbances`: constant, pulses, sinusoid, Gauss-Markov noise (the
  d of eq 7);
* :mod:`qst_mav.sitl.plant.mechanics`: the pitch and roll gimbals' inelastic hard stops;
* :mod:`qst_mav.sitl.plant.sensors`: the attitude sensor (the encoders) and the gyro, with the
  transport delay.

Random streams: each random part draws from its own generator, spawned from the one the
plant is given in the order of :data:`STREAMS` (``Generator.spawn``, i.e.
``SeedSequence.spawn``: child i is the same whatever comes after it), so a new part appended to
:data:`STREAMS` never shifts the others' draws, and a changed sensor rate leaves the
disturbance alone.

Gimbal / encoder axis order (the Quanser 3-DOF Hover): yaw about the vertical base axis is the
outermost joint, then pitch, then roll innermost, i.e. ZYX Euler angles,
``q = q_z(yaw) q_y(pitch) q_x(roll)`` = :func:`qst_mav.quat.from_euler`. The encoder model
(:func:`encoder_counts`, :func:`attitude_from_encoder_counts`, :func:`quantize_attitude`) is
:mod:`qst_mav.encoder_model`'s, the one the rig bridge uses too; it is re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from qst_mav import quat
from qst_mav.config import Config
from qst_mav.encoder_model import (
    attitude_from_encoder_counts,
    encoder_counts,
    quantize_angle,
    quantize_attitude,
)
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.sitl.plant.actuators import G_M_S2, Actuators, Volts4
from qst_mav.sitl.plant.disturbances import Disturbances
from qst_mav.sitl.plant.dynamics import OMEGA, BodyParams, Q, State, f, kernel, rk4_step
from qst_mav.sitl.plant.mechanics import HardStops
from qst_mav.sitl.plant.sensors import AttitudeSensor, DelayLine, Gyro
from qst_mav.types import Quat, Vec3

__all__ = [
    "G_M_S2",
    "LOG_COLUMNS",
    "OMEGA",
    "STREAMS",
    "BodyParams",
    "Plant",
    "Q",
    "State",
    "Volts4",
    "attitude_from_encoder_counts",
    "encoder_counts",
    "f",
    "quantize_angle",
    "quantize_attitude",
    "rk4_step",
]

# The plant's random streams, in spawn order: append new ones, never reorder.
STREAMS = ("disturbance", "gyro", "attitude")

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

_ZERO3: Vec3 = (0.0, 0.0, 0.0)


class Plant:
    """Rigid body + actuators + hard stops + disturbances + sensors, stepped at ``step_s``.

    Build with :meth:`from_config`. ``t_s``, ``q`` and ``omega_rad_s`` are the true state;
    :meth:`measure_attitude` / :meth:`measure_gyro` are what the vehicle's sensors report.
    """

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        pc, sc = cfg.plant, cfg.sensors
        self.cfg = cfg
        self.params = BodyParams(*pc.inertia_kg_m2)
        self._rk4 = kernel()  # rk4, compiled when numba is there (the same bits)
        self.step_s = pc.step_s
        self._k = 0
        self._t_goal_s = 0.0
        q0 = quat.normalize(pc.initial_attitude)
        self._x: State = (*q0, *pc.initial_rate_rad_s)
        streams = dict(zip(STREAMS, rng.spawn(len(STREAMS)), strict=True))
        self.actuators = Actuators(cfg.actuators, self.step_s, pc.mass_kg)
        self.stops = HardStops(pc.hard_stop_roll_rad, pc.hard_stop_pitch_rad)
        self.disturbances = Disturbances(cfg.disturbance, self.step_s, streams["disturbance"])
        self.gyro = Gyro(sc, streams["gyro"])
        self.attitude_sensor = AttitudeSensor(sc, streams["attitude"])
        self.delay = DelayLine(round(sc.transport_delay_s / self.step_s), self._x)
        self._tau_applied: Vec3 = _ZERO3  # held over the last step (for the log)
        self.disturbance_nm: Vec3 = _ZERO3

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
        self.delay.restart(self._x)

    # ---- the parts' public faces ----

    @property
    def kind(self) -> str:
        return self.actuators.kind

    @property
    def authority_nm(self) -> Vec3:
        return self.actuators.authority_nm

    @property
    def stop_contact(self) -> tuple[int, int]:
        """(roll, pitch) hard-stop contact after the last step: -1, 0, +1."""
        return self.stops.contact

    @property
    def gyro_bias_rad_s(self) -> Vec3:
        return self.gyro.bias_rad_s

    @property
    def constant_disturbance_nm(self) -> Vec3:
        return self.disturbances.constant_nm

    @constant_disturbance_nm.setter
    def constant_disturbance_nm(self, d: Vec3) -> None:
        self.disturbances.constant_nm = (float(d[0]), float(d[1]), float(d[2]))

    @property
    def attitude_noise_rad(self) -> float:
        return self.attitude_sensor.noise_rad

    @attitude_noise_rad.setter
    def attitude_noise_rad(self, v: float) -> None:
        self.attitude_sensor.noise_rad = float(v)

    # sitl/params.py (QST_DIST_*, QST_ATT_NOISE) still uses these names.
    _d_const = constant_disturbance_nm
    _att_sigma = attitude_noise_rad

    # ---- actuators ----

    @property
    def applied_torque_nm(self) -> Vec3:
        """Actuator torque held over the last step (without the disturbance)."""
        return self._tau_applied

    @property
    def commanded_torque_nm(self) -> Vec3:
        return self.actuators.commanded_nm

    @property
    def voltages_v(self) -> Volts4:
        """Motor voltages (front, back, left, right); zeros for ideal actuators."""
        return self.actuators.voltages_v

    def command_controls(self, c: Sequence[float]) -> None:
        """:meth:`Actuators.command_controls`: normalized roll, pitch, yaw controls in -1..1;
        ValueError (nothing applied) on a NaN, infinite or out-of-range control."""
        self.actuators.command_controls(c)

    def command_torque(self, tau_nm: Vec3) -> None:
        """Body torque demand (N m), through the mixer and its limits."""
        self.actuators.command_torque(tau_nm)

    def motors_off(self) -> None:
        """Disarmed: no voltage, no rotor speed, no torque (the lag still applies)."""
        self.actuators.motors_off()

    def command_voltages(self, v: Sequence[float]) -> None:
        """:meth:`Actuators.command_voltages`: the rig bridge's four motor voltages."""
        self.actuators.command_voltages(v)

    # ---- stepping ----

    def step(self) -> None:
        """Advance one ``step_s``: actuator torque and disturbance held over the step."""
        h = self.step_s
        k = self._k
        tau = self.actuators.step()
        dist = self.disturbances
        lo, hi = dist.busy
        d = dist.at(k) if lo <= k < hi else dist.constant_nm
        self._tau_applied = tau
        self.disturbance_nm = d
        p = self.params
        x = self._rk4(self._x, (tau[0] + d[0], tau[1] + d[1], tau[2] + d[2]), p.jx, p.jy, p.jz, h)
        stops = self.stops
        if stops.active:
            x = stops.apply(x)
        self._x = x
        self._k = k + 1
        if self.delay.steps:
            self.delay.push(x)

    def advance(self, dt_s: float) -> int:
        """Advance by dt_s (rounded to whole steps, remainders carried); returns steps taken."""
        self._t_goal_s = max(self._t_goal_s, self.t_s) + dt_s
        n = 0
        h = self.step_s
        while (self._k + 1) * h <= self._t_goal_s + 1e-9 * h:
            self.step()
            n += 1
        return n

    # ---- sensors ----

    def _measured_state(self) -> State:
        return self.delay.oldest() if self.delay.steps else self._x

    def measure_attitude(self) -> AttitudeSample:
        """The attitude sensor (:class:`~qst_mav.sitl.plant.sensors.AttitudeSensor`): true q
        (``transport_delay_s`` old, stamped now) with noise, quantized by the encoders."""
        return self.attitude_sensor.measure(self._measured_state(), self.t_s)

    def measure_gyro(self) -> GyroSample:
        """The gyro (:class:`~qst_mav.sitl.plant.sensors.Gyro`): true rate + bias + white noise."""
        return self.gyro.measure(self._measured_state(), self.t_s)

    # ---- log ----

    def log_values(self, armed: bool) -> tuple[float | int, ...]:
        """One ground-truth row in :data:`LOG_COLUMNS` order: the state at ``t_s`` and the
        torque, voltages and disturbance held over the step that ended there."""
        c = self.stops.contact
        return (
            self._k * self.step_s,
            *self._x,
            *self._tau_applied,
            *self.actuators.voltages_v,
            *self.disturbance_nm,
            c[0],
            c[1],
            1 if armed else 0,
        )
