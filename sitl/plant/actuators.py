"""The plant's actuators: normalized controls or torques in, the produced torque out.

``cfg.actuators.kind``, all fed by normalized controls -1..1 through :mod:`qst_mav.allocation`
so both ends of the link share one normalization and one mixer:

* ``quanser``: controls -> torque (:func:`qst_mav.allocation.from_controls`) -> four voltages
  (:class:`qst_mav.allocation.QuanserMixer`) -> a first-order lag per motor on the effective
  (thrust-producing) voltage, eq 16 reduced to its time constant -> the forward model back to
  torque. The logged voltages are the amplifier outputs.
* ``rotor``: the paper's rotor model (eq 10-12, :class:`qst_mav.allocation.RotorMixer`) around
  the hover thrust ``m g``; a first-order lag per rotor speed (eq 16); logged voltages are the
  steady-state voltages of eq 15-16 for the commanded speeds.
* ``ideal``: the torque itself through the first-order lag.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from qst_mav.allocation import QuanserMixer, RotorMixer, from_controls
from qst_mav.config import ActuatorConfig, actuator_torque_authority
from qst_mav.types import Vec3, Volts4

__all__ = ["G_M_S2", "Actuators", "Volts4", "lag_alpha"]

G_M_S2 = 9.80665

_ZERO4: Volts4 = (0.0, 0.0, 0.0, 0.0)
_ZERO3: Vec3 = (0.0, 0.0, 0.0)


def lag_alpha(h: float, tau_s: float) -> float:
    """Exact first-order-lag gain over a step h with the input held (1 = no lag)."""
    return 1.0 if tau_s <= 0.0 else 1.0 - math.exp(-h / tau_s)


class Actuators:
    """Mixer, limits and the first-order lag of one actuator kind, stepped with the plant."""

    def __init__(self, ac: ActuatorConfig, step_s: float, mass_kg: float) -> None:
        self.kind = ac.kind
        self.authority_nm: Vec3 = actuator_torque_authority(ac)
        self._alpha = lag_alpha(step_s, ac.time_constant_s)
        self._quanser = QuanserMixer(ac) if ac.kind == "quanser" else None
        self._rotor = RotorMixer(ac) if ac.kind == "rotor" else None
        self._hover_thrust_n = mass_kg * G_M_S2
        self._vmax = ac.voltage_limit_v
        self._cmd4: Volts4 = _ZERO4  # volts (quanser) or rotor speeds (rotor)
        self._act4: Volts4 = _ZERO4  # lagged state of the same
        self.voltages_v: Volts4 = _ZERO4  # what the amplifiers are told (the log's voltages)
        self.commanded_nm: Vec3 = _ZERO3
        self.produced_nm: Vec3 = _ZERO3  # lagged / produced torque
        if self._quanser is not None:
            self._lk = self._quanser.arm * self._quanser.kf
            self._kt = self._quanser.kt
        # One plant step of the lag (the command held); returns the torque produced over it.
        self.step: Callable[[], Vec3] = {
            "quanser": self._step_quanser,
            "rotor": self._step_rotor,
        }.get(ac.kind, self._step_ideal)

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
            self.voltages_v = alloc.commands
            self.commanded_nm = alloc.achieved_nm
        elif self._rotor is not None:
            self._command_rotors(t3)
        else:
            lim = self.authority_nm
            self.commanded_nm = (
                max(-lim[0], min(lim[0], t3[0])),
                max(-lim[1], min(lim[1], t3[1])),
                max(-lim[2], min(lim[2], t3[2])),
            )

    def _command_rotors(self, t3: Vec3) -> None:
        rotor = self._rotor
        assert rotor is not None
        alloc = rotor.allocate(t3, self._hover_thrust_n)
        w2 = alloc.commands
        speeds = tuple(math.sqrt(max(v, 0.0)) for v in w2)
        self._cmd4 = (speeds[0], speeds[1], speeds[2], speeds[3])
        vm = self._vmax
        v = [min(rotor.steady_state_voltage(s), vm) for s in speeds]
        # Rotor numbering 1..4 = front, left, back, right; voltages are front, back, l, r.
        self.voltages_v = (v[0], v[2], v[1], v[3])
        self.commanded_nm = alloc.achieved_nm

    def motors_off(self) -> None:
        """Disarmed: no voltage, no rotor speed, no torque (the lag still applies)."""
        self._cmd4 = _ZERO4
        self.voltages_v = _ZERO4
        self.commanded_nm = _ZERO3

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
        self.voltages_v = v4
        self.commanded_nm = self._quanser.torques(v4)

    def _step_ideal(self) -> Vec3:
        a = self._alpha
        s3, c3 = self.produced_nm, self.commanded_nm
        self.produced_nm = (
            s3[0] + a * (c3[0] - s3[0]),
            s3[1] + a * (c3[1] - s3[1]),
            s3[2] + a * (c3[2] - s3[2]),
        )
        return self.produced_nm

    def _lag4(self) -> Volts4:
        a = self._alpha
        s, c = self._act4, self._cmd4
        self._act4 = (
            s[0] + a * (c[0] - s[0]),
            s[1] + a * (c[1] - s[1]),
            s[2] + a * (c[2] - s[2]),
            s[3] + a * (c[3] - s[3]),
        )
        return self._act4

    def _step_quanser(self) -> Vec3:
        # QuanserMixer.torques written out (the plant's hot path): the same arithmetic.
        vf, vb, vl, vr = self._lag4()
        lk, kt = self._lk, self._kt
        self.produced_nm = (lk * (vl - vr), lk * (vf - vb), kt * (vl + vr - vf - vb))
        return self.produced_nm

    def _step_rotor(self) -> Vec3:
        assert self._rotor is not None
        sp = self._lag4()
        self.produced_nm = self._rotor.torques(
            (sp[0] * sp[0], sp[1] * sp[1], sp[2] * sp[2], sp[3] * sp[3])
        )[0]
        return self.produced_nm
