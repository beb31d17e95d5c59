"""The rig's encoder model, once: ZYX gimbal angles <-> encoder counts <-> attitude.

The Quanser 3-DOF Hover is a gimbal: yaw about the vertical base axis is the outermost joint,
then pitch, then roll innermost, so the attitude is ``q = q_z(yaw) q_y(pitch) q_x(roll)``
(:func:`qst_mav.quat.from_euler`) and its three encoders count those angles, ``counts_per_rev``
counts a turn (8192 on the rig, in quadrature), each with a sign (+1 or -1) that makes the
angle FRD-positive. The SITL plant (simulated encoders), the sim rig and the real rig's bridge
(:class:`qst_mav.bridge.encoders.EncoderGeometry`) all count through these functions, so the
simulated and the real rig report alike.
"""

from __future__ import annotations

import math

from qst_mav import quat
from qst_mav.types import Quat, Vec3

__all__ = [
    "UNSIGNED",
    "angles_from_counts",
    "attitude_from_encoder_counts",
    "counts_from_angles",
    "encoder_counts",
    "quantize_angle",
    "quantize_attitude",
]

Counts3 = tuple[int, int, int]  # yaw, pitch, roll
Signs3 = tuple[int, int, int]
UNSIGNED: Signs3 = (1, 1, 1)


def counts_from_angles(
    yaw_rad: float, pitch_rad: float, roll_rad: float, counts_per_rev: int, sign: Signs3 = UNSIGNED
) -> Counts3:
    """The (yaw, pitch, roll) counts encoders with these signs report (nearest count)."""
    k = counts_per_rev / (2.0 * math.pi)
    s = sign
    return (round(s[0] * yaw_rad * k), round(s[1] * pitch_rad * k), round(s[2] * roll_rad * k))


def angles_from_counts(counts: Counts3, counts_per_rev: int, sign: Signs3 = UNSIGNED) -> Vec3:
    """(yaw, pitch, roll) in rad from (yaw, pitch, roll) counts."""
    k = 2.0 * math.pi / counts_per_rev
    s = sign
    return (s[0] * counts[0] * k, s[1] * counts[1] * k, s[2] * counts[2] * k)


def encoder_counts(q: Quat, counts_per_rev: int) -> Counts3:
    """The (yaw, pitch, roll) encoder counts of attitude q, in the rig's ZYX gimbal order."""
    roll, pitch, yaw = quat.to_euler(q)
    return counts_from_angles(yaw, pitch, roll, counts_per_rev)


def attitude_from_encoder_counts(
    yaw_counts: int, pitch_counts: int, roll_counts: int, counts_per_rev: int
) -> Quat:
    """The attitude ``q_z(yaw) q_y(pitch) q_x(roll)`` from the rig's three encoder counts."""
    yaw, pitch, roll = angles_from_counts((yaw_counts, pitch_counts, roll_counts), counts_per_rev)
    return quat.from_euler(roll, pitch, yaw)


def quantize_angle(angle_rad: float, counts_per_rev: int) -> float:
    """An angle as an encoder with ``counts_per_rev`` counts reports it (nearest count)."""
    res = 2.0 * math.pi / counts_per_rev
    return round(angle_rad / res) * res


def quantize_attitude(q: Quat, counts_per_rev: int) -> Quat:
    """q as the rig's encoders see it: each ZYX gimbal angle rounded to one count.

    ``attitude_from_encoder_counts(*encoder_counts(q, n), n)`` with the count and angle steps
    written out (the SITL's encoders run it on every attitude sample), the same arithmetic:
    bit-identical (tests/test_plant.py). ``quat.to_euler`` and ``quat.from_euler`` are written
    out too (their normalization and its errors included), but for the gimbal-lock branch."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not math.isfinite(n) or n < 1e-12:
        quat.normalize(q)  # raises QuaternionError with its message
    s = 1.0 / n
    w, x, y, z = q[0] * s, q[1] * s, q[2] * s, q[3] * s
    sinp = 2.0 * (w * y - x * z)
    if sinp >= 1.0 - quat.GIMBAL_LOCK_TOL or sinp <= -1.0 + quat.GIMBAL_LOCK_TOL:
        roll, pitch, yaw = quat.to_euler(q)
    else:
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = math.asin(sinp)
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    k = counts_per_rev / (2.0 * math.pi)
    r = 2.0 * math.pi / counts_per_rev
    hr, hp, hy = (
        0.5 * (round(roll * k) * r),
        0.5 * (round(pitch * k) * r),
        0.5 * (round(yaw * k) * r),
    )
    cr, sr = math.cos(hr), math.sin(hr)
    cp, sp = math.cos(hp), math.sin(hp)
    cy, sy = math.cos(hy), math.sin(hy)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
