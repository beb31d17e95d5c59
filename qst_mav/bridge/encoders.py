"""The rig's three encoders to an attitude quaternion and body rates.

The Quanser 3-DOF Hover is a gimbal: the yaw encoder measures the vertical shaft (the outermost
joint, turning freely through a slip ring), the pitch encoder the joint carried by the yaw
shaft, and the roll encoder the innermost joint carried by the pitch joint. The body attitude is
therefore the ZYX Euler sequence

    q_ned_frd = q_z(yaw) * q_y(pitch) * q_x(roll)        (= qst_mav.quat.from_euler)

with each angle ``sign * counts * 2 pi / counts_per_rev``; counts are zero where the encoders
were reset (the rig level, nose on the yaw reference). The counting itself is
:mod:`qst_mav.encoder_model`'s, the one model the SITL plant and the sim rig use too, so the
simulated and the real rig report alike.

Rates: the rig has no gyro. :class:`GimbalRateFilter` differentiates the three angles through
Quanser's own second-order filter (``wc = 2 pi 20 rad/s``, ``zeta = 0.6``, the SETUP_LAB_HOVER
scripts) and turns the Euler-angle rates into body rates with the ZYX kinematics
(:func:`qst_mav.quat.euler_rates_to_body`); the companion's
estimator makes its own, the bridge's go into ATTITUDE_QUATERNION for monitors and logs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from qst_mav import encoder_model, quat
from qst_mav.config import Config, ConfigError
from qst_mav.encoder_model import Counts3
from qst_mav.types import Quat, Vec3

__all__ = ["Counts3", "EncoderGeometry", "GimbalRateFilter", "body_rates_from_euler_rates"]

# ZYX kinematics, Euler-angle rates to body rates (p, q, r): the one copy in qst_mav.quat.
body_rates_from_euler_rates = quat.euler_rates_to_body


@dataclass(frozen=True, slots=True)
class EncoderGeometry:
    """How counts become angles, and where the mechanical range ends.

    ``sign`` is (yaw, pitch, roll), each +1 or -1, so that positive angles are FRD-positive
    (nose right, nose up, right arm down). ``pitch_limit_rad`` / ``roll_limit_rad`` are the hard
    stops plus the configured margin (None: that axis is free).
    """

    counts_per_rev: int
    sign: tuple[int, int, int] = (1, 1, 1)
    pitch_limit_rad: float | None = None
    roll_limit_rad: float | None = None

    @classmethod
    def from_config(cls, cfg: Config) -> EncoderGeometry:
        n = cfg.sensors.encoder_counts_per_rev
        if n <= 0:
            raise ConfigError(
                f"{cfg.source}: [sensors.encoder_counts_per_rev] the bridge needs the encoder "
                f"resolution (8192 for the 3-DOF Hover), got {n}"
            )
        signs = []
        for axis, s in zip(("yaw", "pitch", "roll"), cfg.bridge.encoder_sign, strict=True):
            if s not in (1.0, -1.0):
                raise ConfigError(
                    f"{cfg.source}: [bridge.encoder_sign] the {axis} sign must be 1 or -1, got {s}"
                )
            signs.append(int(s))
        m = cfg.bridge.range_margin_rad
        sp, sr = cfg.plant.hard_stop_pitch_rad, cfg.plant.hard_stop_roll_rad
        return cls(
            counts_per_rev=n,
            sign=(signs[0], signs[1], signs[2]),
            pitch_limit_rad=None if sp is None else sp + m,
            roll_limit_rad=None if sr is None else sr + m,
        )

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / self.counts_per_rev

    def angles(self, counts: Counts3) -> Vec3:
        """(yaw, pitch, roll) in rad from (yaw, pitch, roll) counts."""
        return encoder_model.angles_from_counts(counts, self.counts_per_rev, self.sign)

    def attitude(self, counts: Counts3) -> Quat:
        """``q_z(yaw) q_y(pitch) q_x(roll)``, body FRD to NED, from the three counts."""
        yaw, pitch, roll = self.angles(counts)
        return quat.from_euler(roll, pitch, yaw)

    def counts(self, yaw_rad: float, pitch_rad: float, roll_rad: float) -> Counts3:
        """The counts an encoder set with this geometry reports for the three angles."""
        return encoder_model.counts_from_angles(
            yaw_rad, pitch_rad, roll_rad, self.counts_per_rev, self.sign
        )

    def range_fault(self, counts: Counts3) -> str | None:
        """None inside the mechanical range, else what left it (for STATUSTEXT and the log)."""
        _, pitch, roll = self.angles(counts)
        if self.pitch_limit_rad is not None and abs(pitch) > self.pitch_limit_rad:
            return (
                f"pitch encoder {math.degrees(pitch):.1f} deg beyond "
                f"+/-{math.degrees(self.pitch_limit_rad):.1f} deg"
            )
        if self.roll_limit_rad is not None and abs(roll) > self.roll_limit_rad:
            return (
                f"roll encoder {math.degrees(roll):.1f} deg beyond "
                f"+/-{math.degrees(self.roll_limit_rad):.1f} deg"
            )
        return None


class GimbalRateFilter:
    """Quanser's derivative filter ``wc^2 s / (s^2 + 2 zeta wc s + wc^2)`` on each gimbal angle,
    discretized by implicit Euler (stable at any read interval), then body rates.

    One count differentiated at 500 Hz is 0.38 rad/s; the filter brings the count noise down to
    a few hundredths of a rad/s at the cost of about ``2 zeta / wc`` = 10 ms of lag.
    """

    def __init__(self, wc_rad_s: float = 2.0 * math.pi * 20.0, zeta: float = 0.6) -> None:
        self.wc = wc_rad_s
        self.zeta = zeta
        self._x: list[float] | None = None  # filtered yaw, pitch, roll, then their rates
        self._t_s = 0.0

    def reset(self) -> None:
        self._x = None

    def update(self, t_s: float, yaw: float, pitch: float, roll: float) -> Vec3:
        """Feed one reading at time ``t_s``; returns body rates (rad/s)."""
        u = (yaw, pitch, roll)
        x = self._x
        dt = t_s - self._t_s
        self._t_s = t_s
        if x is None or dt <= 0.0 or dt > 0.5:
            self._x = [yaw, pitch, roll, 0.0, 0.0, 0.0]
            return (0.0, 0.0, 0.0)
        w2dt = self.wc * self.wc * dt
        a = 1.0 + 2.0 * self.zeta * self.wc * dt
        det = a + dt * w2dt
        for i in range(3):
            p, v = x[i], x[i + 3]
            rhs_v = v + w2dt * u[i]
            x[i] = (a * p + dt * rhs_v) / det
            x[i + 3] = (-w2dt * p + rhs_v) / det
        return body_rates_from_euler_rates(roll, pitch, x[5], x[4], x[3])
