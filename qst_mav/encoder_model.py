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
    """q as the rig's encoders see it: each ZYX gimbal angle rounded to one count."""
    return attitude_from_encoder_counts(*encoder_counts(q, counts_per_rev), counts_per_rev)
