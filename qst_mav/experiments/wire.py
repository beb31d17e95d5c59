"""What MAVLink does to the numbers that cross it, for the in-process transport.

ATTITUDE_QUATERNION carries ``time_boot_ms`` (uint32 milliseconds) and the quaternion as
float32; HIGHRES_IMU ``time_usec`` (uint64 microseconds) and the gyro as float32;
SET_ACTUATOR_CONTROL_TARGET the controls as float32. Passing the in-process samples and
commands through the same roundings makes the in-process run the same computation as the
MAVLink one, not merely a close one.
"""

from __future__ import annotations

import struct

from qst_mav.quat import Quat, Vec3
from qst_mav.samples import AttitudeSample, GyroSample

_F3 = struct.Struct("<3f")
_F4 = struct.Struct("<4f")


def f32x3(v: Vec3) -> Vec3:
    """Three floats rounded to float32 and back."""
    return _F3.unpack(_F3.pack(*v))  # a 3-tuple of floats already: no re-tupling


def f32x4(v: Quat) -> Quat:
    """Four floats rounded to float32 and back."""
    return _F4.unpack(_F4.pack(*v))


def time_boot_ms(t_s: float) -> int:
    return round(t_s * 1e3)


def time_usec(t_s: float) -> int:
    return round(t_s * 1e6)


def attitude(s: AttitudeSample) -> AttitudeSample:
    """An attitude sample as the daemon decodes it from ATTITUDE_QUATERNION."""
    return AttitudeSample(time_boot_ms(s.t_s) * 1e-3, f32x4(s.q))


def gyro(s: GyroSample) -> GyroSample:
    """A gyro sample as the daemon decodes it from HIGHRES_IMU."""
    return GyroSample(time_usec(s.t_s) * 1e-6, f32x3(s.omega_rad_s))


def controls(c: Vec3) -> Vec3:
    """Controls as the vehicle decodes them from SET_ACTUATOR_CONTROL_TARGET."""
    return f32x3(c)
