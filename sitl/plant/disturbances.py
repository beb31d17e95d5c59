"""The plant's disturbance torque d of eq 7 (body frame, added to the actuators' torque).

``cfg.disturbance``: a constant torque, scheduled pulses, a sinusoid per axis (``A sin(2 pi f
t + phase)``, derivative bounded by ``2 pi f A``) and Gauss-Markov (first-order low-pass)
noise with the configured stationary standard deviation, drawn from its own random stream.
"""

from __future__ import annotations

import math

import numpy as np

from qst_mav.config import DisturbanceConfig
from qst_mav.sitl.plant.noise import Normals
from qst_mav.types import Vec3

__all__ = ["Disturbances"]

_AXES: dict[str, tuple[float, float, float]] = {
    "roll": (1.0, 0.0, 0.0),
    "pitch": (0.0, 1.0, 0.0),
    "yaw": (0.0, 0.0, 1.0),
    "roll+pitch": (1.0, 1.0, 0.0),
}


def _pulse_windows(dc: DisturbanceConfig, step_s: float) -> list[tuple[int, int, Vec3]]:
    """Pulse windows in whole steps [k0, k1), so float round-off cannot move an edge."""
    out: list[tuple[int, int, Vec3]] = []
    for p in dc.pulses:
        m = p.magnitude_nm
        e = _AXES[p.axis]
        v: Vec3 = (m if e[0] else 0.0, m if e[1] else 0.0, m if e[2] else 0.0)
        k0 = round(p.t_s / step_s)
        out.append((k0, k0 + max(1, round(p.duration_s / step_s)), v))
    return out


class Disturbances:
    """d of eq 7 held over plant step k: see the module docstring."""

    def __init__(self, dc: DisturbanceConfig, step_s: float, rng: np.random.Generator) -> None:
        self.step_s = step_s
        self.constant_nm: Vec3 = dc.constant_nm
        self._pulses = _pulse_windows(dc, step_s)
        self._rand_std = dc.random_std_nm
        self._rand_a = math.exp(-2.0 * math.pi * dc.random_bandwidth_hz * step_s)
        self._rand_b = self._rand_std * math.sqrt(1.0 - self._rand_a * self._rand_a)
        self._rand: Vec3 = (0.0, 0.0, 0.0)
        self._noise = Normals(rng)
        if self._rand_std > 0.0:
            n = self._noise.next3()
            s = self._rand_std
            self._rand = (s * n[0], s * n[1], s * n[2])  # start in the stationary law
        self._sine_amp: Vec3 = dc.sine_amplitude_nm
        self._sine_on = any(a > 0.0 for a in dc.sine_amplitude_nm)
        self._sine_w = 2.0 * math.pi * dc.sine_frequency_hz
        self._sine_phase: Vec3 = dc.sine_phase_rad
        # The steps [lo, hi) where at() adds more than the constant (which the parameter
        # protocol may change): outside them d is the constant, and the plant skips at().
        if self._sine_on or self._rand_std > 0.0:
            self.busy = (0, 1 << 62)
        elif self._pulses:
            self.busy = (min(p[0] for p in self._pulses), max(p[1] for p in self._pulses))
        else:
            self.busy = (0, 0)

    def at(self, k: int) -> Vec3:
        """d held over step k: constant + scheduled pulses + a sinusoid (its value at the
        step's start) + Gauss-Markov noise (advanced one step)."""
        dx, dy, dz = self.constant_nm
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
            n = self._noise.next3()
            self._rand = (a * r[0] + b * n[0], a * r[1] + b * n[1], a * r[2] + b * n[2])
        return (dx, dy, dz)
