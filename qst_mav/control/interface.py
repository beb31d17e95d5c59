"""The one interface every attitude law implements (``controller.kind``), and its saturation.

A law is a plain object: ``update(q, omega_rad_s, ref, dt_s)`` returns the body torque in N m
and a read-only :class:`ControlStatus`; ``reset()`` clears its
memory (integrators, filters). No I/O, no clock, no ``Config`` inside a law: the wiring is
:func:`qst_mav.control.factory.controller_from_config`.

The status fields are the super-twisting law's (eq 17, 24); the daemon logs them every cycle
(``cycles.csv`` and the DEBUG_VECT telemetry), so each law gives its nearest equivalent and
says which in its docstring:

* ``s`` the surface the law drives to zero, rad/s (STA: eq 17; cascade: the rate error
  ``omega - omega_sp``; LQR and geometric: ``e_w + c e`` with their own ratio c);
* ``integral`` the integral state as an angular acceleration, rad/s^2 (zeros without one);
* ``z`` the feedback angular acceleration as applied (after saturation), rad/s^2;
* ``saturated`` per axis, and ``error_deg`` the attitude error angle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from qst_mav.control.reference import RefSample
from qst_mav.quat import Quat, Vec3

Bool3 = tuple[bool, bool, bool]


@dataclass(frozen=True, slots=True)
class ControlStatus:
    """Read-only internals of one update.

    ``s`` sliding variable (eq 17, rad/s), ``integral`` the integral term ``nu = -k2 int
    sign(s)`` of eq 24 after this update (rad/s^2), ``z`` the corrective term of eq 24 as
    applied (after saturation, rad/s^2), ``saturated`` per axis, ``error_deg`` the attitude
    error angle (shortest rotation between q and q_d).
    """

    s: Vec3
    integral: Vec3
    z: Vec3
    saturated: Bool3
    error_deg: float


class AttitudeController(Protocol):
    """What :class:`~qst_mav.pipeline.ControlPipeline` flies."""

    def update(
        self, q: Quat, omega_rad_s: Vec3, ref: RefSample, dt_s: float
    ) -> tuple[Vec3, ControlStatus]: ...

    def reset(self) -> None: ...


def saturate(tau: Vec3, limit: Vec3) -> tuple[Vec3, Bool3, tuple[int, int, int]]:
    """Per-axis clip of ``tau`` to ``+/-limit``: the torque, which axes clipped, and the sign
    of each clip (+1 at the upper limit, -1 at the lower, 0 inside)."""
    out = [0.0, 0.0, 0.0]
    sign = [0, 0, 0]
    for i in range(3):
        t, lim = tau[i], limit[i]
        if t > lim:
            out[i], sign[i] = lim, 1
        elif t < -lim:
            out[i], sign[i] = -lim, -1
        else:
            out[i] = t
    return (
        (out[0], out[1], out[2]),
        (sign[0] != 0, sign[1] != 0, sign[2] != 0),
        (sign[0], sign[1], sign[2]),
    )
