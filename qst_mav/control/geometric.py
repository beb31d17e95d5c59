"""Lee, Leok and McClamroch's geometric attitude controller on SO(3), saturated to the rig.

T. Lee, M. Leok, N. H. McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)",
IEEE CDC 2010, attitude errors (eq 10, 11) and moment (eq 16)::

    e_R = 1/2 (R_d^T R - R^T R_d)^v
    e_W = W - R^T R_d W_d
    M   = -k_R e_R - k_W e_W + W x J W - J (hat(W) R^T R_d W_d - R^T R_d Wdot_d)

with R = R(q) (body FRD to NED), R_d = R(q_d), W the body rate and W_d, Wdot_d the
reference's rate and acceleration in the desired body frame. With the error quaternion
``q_e = q_d^-1 q`` (``R_d^T R = R(q_e)``): ``e_R = 2 eta_e eps_e = sin(angle) axis`` (the same
for q_e and -q_e: no unwinding, no sign choice) and ``R^T R_d v = conj(q_e) v q_e``
(:func:`qst_mav.quat.rotate_inv`), so no rotation matrix is formed. The error function
``Psi = 1/2 tr(I - R_d^T R)`` makes the closed loop almost globally stable: every start but
the exact 180 deg ones converges, the short way round (e_R points along the shortest rotation).

Gains: ``k_R = J k_r`` and ``k_W = J k_w`` per axis, a diagonal-matrix version of Lee's
scalar gains; for small errors each axis is ``e'' + k_w e' + k_r e = 0``.
../shared/notes/facts.md scales Lee's gains to J = 0.0552 as k_R 5.9, k_W 1.7, i.e.
k_r = 107 1/s^2 and k_w = 30.8 1/s (wn = 10.3 rad/s, zeta = 1.5), used on every axis
(configs/quanser_3dof_geometric.toml). M is clipped per axis to the torque limits; the law
has no integral term (its status's ``integral`` is zero).

Status (``ControlStatus``): ``s = e_W + (k_r / k_w) e_R`` (Lee's e_W + c e_R, rad/s),
``integral`` zeros, ``z`` the feedback acceleration ``-(k_r e_R + k_w e_W)`` as applied,
i.e. ``(M - feed-forward) / J`` after clipping.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from qst_mav import quat
from qst_mav.control.checks import check_update_inputs, vec3
from qst_mav.control.interface import ControlStatus, saturate
from qst_mav.control.reference import RefSample
from qst_mav.quat import Quat, Vec3

RAD2DEG = 180.0 / math.pi
ZERO3: Vec3 = (0.0, 0.0, 0.0)


class GeometricController:
    """Lee 2010's attitude moment (module docstring); torque in N m, body FRD."""

    def __init__(
        self,
        inertia_kg_m2: Sequence[float],
        torque_limit_nm: Sequence[float],
        *,
        k_r: Sequence[float],
        k_w: Sequence[float],
    ) -> None:
        self.inertia = vec3(inertia_kg_m2, "inertia_kg_m2", positive=True)
        self.torque_limit_nm = vec3(torque_limit_nm, "torque_limit_nm", positive=True)
        self.k_r = vec3(k_r, "k_r", positive=True)
        self.k_w = vec3(k_w, "k_w", positive=True)

    def reset(self) -> None:
        """Nothing to clear: the law has no memory."""

    def update(
        self, q: Quat, omega_rad_s: Vec3, ref: RefSample, dt_s: float
    ) -> tuple[Vec3, ControlStatus]:
        check_update_inputs(omega_rad_s, dt_s)
        q = quat.normalize(q)
        qe = quat.mul(quat.conj(ref.q_d), q)
        # eq 10: e_R = 1/2 vee(R_e - R_e^T) = 2 eta eps
        e_r = (2.0 * qe[0] * qe[1], 2.0 * qe[0] * qe[2], 2.0 * qe[0] * qe[3])
        wd = quat.rotate_inv(qe, ref.omega_d_rad_s)  # R^T R_d W_d
        ad = quat.rotate_inv(qe, ref.omegadot_d_rad_s2)  # R^T R_d Wdot_d
        w = omega_rad_s
        e_w = (w[0] - wd[0], w[1] - wd[1], w[2] - wd[2])  # eq 11
        j, kr, kw = self.inertia, self.k_r, self.k_w
        gyro = quat.cross(w, (j[0] * w[0], j[1] * w[1], j[2] * w[2]))
        hw = quat.cross(w, wd)  # hat(W) R^T R_d W_d
        ff = tuple(gyro[i] - j[i] * (hw[i] - ad[i]) for i in range(3))
        raw = tuple(ff[i] - j[i] * (kr[i] * e_r[i] + kw[i] * e_w[i]) for i in range(3))  # eq 16
        tau, sat, _ = saturate((raw[0], raw[1], raw[2]), self.torque_limit_nm)
        s = tuple(e_w[i] + kr[i] / kw[i] * e_r[i] for i in range(3))
        z = tuple((tau[i] - ff[i]) / j[i] for i in range(3))
        status = ControlStatus(
            (s[0], s[1], s[2]),
            ZERO3,
            (z[0], z[1], z[2]),
            sat,
            quat.angle_between(q, ref.q_d) * RAD2DEG,
        )
        return tau, status
