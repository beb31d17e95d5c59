"""The rig's mechanics: the pitch and roll gimbals' inelastic hard stops.

At a stop the angle is held and the gimbal rate into the stop is removed (the other gimbal
rates are kept), and the contact is reported (-1 lower stop, +1 upper stop, 0 free). This is a
kinematic projection, not a solution of the constrained dynamics: pinned at both stops, the
body torque's component along the free yaw joint still turns the rig in yaw. The gimbal
angles are ZYX Euler angles (yaw outermost, roll innermost), their rates the ZYX kinematics
of :func:`qst_mav.quat.body_to_euler_rates`.
"""

from __future__ import annotations

import math

from qst_mav import quat
from qst_mav.sitl.plant.dynamics import State
from qst_mav.types import Quat, Vec3

__all__ = ["HardStops"]


class HardStops:
    """Pitch and roll limits in rad (None: that gimbal is free)."""

    def __init__(self, roll_rad: float | None, pitch_rad: float | None) -> None:
        self.roll_rad = roll_rad
        self.pitch_rad = pitch_rad
        self.active = roll_rad is not None or pitch_rad is not None
        self._sin_pitch = math.sin(pitch_rad) if pitch_rad is not None else 2.0
        # |roll| < limit for sure when b > 0 and |a| < tan(limit) b (roll = atan2(a, b)), with
        # a margin far above atan2's and tan's rounding: most steps skip the atan2. A limit
        # of 90 deg or more has no such test (-1: never true for b > 0).
        self._tan_roll = (
            math.tan(roll_rad) * (1.0 - 1e-6)
            if roll_rad is not None and 0.0 < roll_rad < 0.5 * math.pi
            else -1.0
        )
        self.contact: tuple[int, int] = (0, 0)  # (roll, pitch): -1, 0, +1

    def apply(self, x: State) -> State:
        """The state after the stops: the angle held at a limit it passed, the gimbal rate
        into the stop removed; ``contact`` updated."""
        qw, qx, qy, qz = x[0], x[1], x[2], x[3]
        sinp = 2.0 * (qw * qy - qx * qz)
        lim_r = self.roll_rad
        need = abs(sinp) > self._sin_pitch
        if not need and lim_r is not None:
            a, b = 2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)
            if not (b > 0.0 and abs(a) < self._tan_roll * b):  # else inside: no atan2
                need = abs(math.atan2(a, b)) > lim_r
        if not need:
            self.contact = (0, 0)
            return x
        return self._project((qw, qx, qy, qz), (x[4], x[5], x[6]))

    def _project(self, q: Quat, w: Vec3) -> State:
        roll, pitch, yaw = quat.to_euler(q)
        rolld, pitchd, yawd = quat.body_to_euler_rates(roll, pitch, w)
        cr = cp = 0
        lim_p, lim_r = self.pitch_rad, self.roll_rad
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
        self.contact = (cr, cp)
        qn = quat.from_euler(roll, pitch, yaw)
        if qn[0] * q[0] + qn[1] * q[1] + qn[2] * q[2] + qn[3] * q[3] < 0.0:  # sign continuous
            qn = (-qn[0], -qn[1], -qn[2], -qn[3])
        wn = quat.euler_rates_to_body(roll, pitch, rolld, pitchd, yawd)
        return (qn[0], qn[1], qn[2], qn[3], wn[0], wn[1], wn[2])
