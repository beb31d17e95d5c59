"""The plant's sensors: the attitude sensor (the rig's encoders) and the gyro.

Each sensor draws from its own random stream (the plant spawns one per sensor,
:data:`qst_mav.sitl.plant.STREAMS`), so a sensor's noise never depends on how often another one is
read. Both see the true state ``transport_delay_s`` old (:class:`DelayLine`), stamped now.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from qst_mav.config import SensorConfig
from qst_mav.encoder_model import quantize_attitude
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.sitl.plant.dynamics import State
from qst_mav.sitl.plant.noise import Normals
from qst_mav.types import Quat, Vec3

__all__ = ["AttitudeSensor", "DelayLine", "Gyro"]


class DelayLine:
    """The last ``steps + 1`` plant states: what a sensor ``steps`` plant steps late sees."""

    def __init__(self, steps: int, x: State) -> None:
        self.steps = steps
        self._history: deque[State] = deque(maxlen=steps + 1)
        self._history.append(x)

    def restart(self, x: State) -> None:
        self._history.clear()
        self._history.append(x)

    def push(self, x: State) -> None:
        self._history.append(x)

    def oldest(self) -> State:
        return self._history[0]


def rotated(q: Quat, r0: float, r1: float, r2: float) -> Quat:
    """``quat.mul(q, quat.from_rotvec((r0, r1, r2)))`` written out, the same arithmetic (the
    attitude sensor runs it on every sample; tests/test_plant.py checks it bit for bit)."""
    x, y, z = 0.5 * r0, 0.5 * r1, 0.5 * r2
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-8:  # quat.exp's Taylor branch
        k = 1.0 - a * a / 6.0
        bw, bx, by, bz = 1.0 - 0.5 * a * a, x * k, y * k, z * k
    else:
        k = math.sin(a) / a
        bw, bx, by, bz = math.cos(a), x * k, y * k, z * k
    aw, ax, ay, az = q
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


class AttitudeSensor:
    """True q rotated by white noise of ``attitude_noise_rad`` per body axis, then quantized
    by the encoders (``encoder_counts_per_rev``; 0: no quantization)."""

    def __init__(self, sc: SensorConfig, rng: np.random.Generator) -> None:
        self.noise_rad = sc.attitude_noise_rad
        self.counts_per_rev = sc.encoder_counts_per_rev
        self._noise = Normals(rng)

    def measure(self, x: State, t_s: float) -> AttitudeSample:
        q: Quat = (x[0], x[1], x[2], x[3])
        if self.noise_rad > 0.0:
            n = self._noise.next3()
            s = self.noise_rad
            q = rotated(q, s * n[0], s * n[1], s * n[2])
        if self.counts_per_rev > 0:
            q = quantize_attitude(q, self.counts_per_rev)
        return AttitudeSample(t_s, q)


class Gyro:
    """True rate + bias + white noise. White noise std is ``gyro_noise_density *
    sqrt(imu_rate_hz)`` per sample; the bias is a random walk with ``gyro_bias_random_walk *
    sqrt(dt)`` per elapsed dt since the last reading, from ``gyro_initial_bias_rad_s``."""

    def __init__(self, sc: SensorConfig, rng: np.random.Generator) -> None:
        self.sigma_rad_s = sc.gyro_noise_density * math.sqrt(sc.imu_rate_hz)
        self.bias_random_walk = sc.gyro_bias_random_walk
        self.bias_rad_s: Vec3 = sc.gyro_initial_bias_rad_s
        self._last_t_s = 0.0
        self._noise = Normals(rng)

    def measure(self, x: State, t_s: float) -> GyroSample:
        dt = t_s - self._last_t_s
        self._last_t_s = t_s
        b = self.bias_rad_s
        if self.bias_random_walk > 0.0 and dt > 0.0:
            n = self._noise.next3()
            s = self.bias_random_walk * math.sqrt(dt)
            b = (b[0] + s * n[0], b[1] + s * n[1], b[2] + s * n[2])
            self.bias_rad_s = b
        w0, w1, w2 = x[4] + b[0], x[5] + b[1], x[6] + b[2]
        if self.sigma_rad_s > 0.0:
            n = self._noise.next3()
            s = self.sigma_rad_s
            w0, w1, w2 = w0 + s * n[0], w1 + s * n[1], w2 + s * n[2]
        return GyroSample(t_s, (w0, w1, w2))
