"""Typed samples that cross from the link into the estimator: SI units, seconds.

``t_s`` is the vehicle's time of measurement (from the message's own timestamp), not the time
the companion received it, so the estimator's time base is the vehicle's.
"""

from __future__ import annotations

from dataclasses import dataclass

from qst_mav.quat import Quat, Vec3
from qst_mav.records import fast_init


@fast_init
@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """One ATTITUDE_QUATERNION: ``q_ned_frd`` (w, x, y, z) at vehicle time ``t_s``."""

    t_s: float
    q: Quat


@fast_init
@dataclass(frozen=True, slots=True)
class GyroSample:
    """One HIGHRES_IMU gyro reading (body FRD, rad/s) at vehicle time ``t_s``."""

    t_s: float
    omega_rad_s: Vec3


Sample = AttitudeSample | GyroSample
