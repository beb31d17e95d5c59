"""LQR with integral action on the rig linearized about level: a local baseline.

Linearized about the attitude at rest (``q = q_d``, ``omega = 0``), eq 6-7 of the paper are
three decoupled double integrators ``J_i e_i'' = tau_i`` (the gyroscopic term
``omega x J omega`` is second order and dropped). Per axis the state is
``x = (int e, e, e_w)`` with

* ``e = 2 vec(q_e)``, ``q_e = q_d^-1 q`` on the shortest path (scalar part >= 0): the
  shortest-path quaternion error, vector part times 2 (= the rotation vector to first order);
* ``e_w = omega - R(q_e)^T omega_d``, the rate error in the body frame;

so ``x' = A x + B tau``, ``A = [[0, 1, 0], [0, 0, 1], [0, 0, 0]]``, ``B = (0, 0, 1/J)``. The
gain ``K = R^-1 B^T P`` comes from the continuous algebraic Riccati equation
(``scipy.linalg.solve_continuous_are``) with ``Q = diag(q_integral, q_attitude, q_rate)`` and
``R = torque_weight / tau_max^2`` (Bryson's rule: the torque limit costs ``torque_weight``);
the law is ``tau = -K x + J R(q_e)^T omegadot_d`` (the reference's acceleration fed forward),
clipped to the torque limits. The continuous design is flown at the control rate; at 250 Hz
and a loop bandwidth near 10 rad/s the sampling costs about 1 deg of phase.

It is a local controller: its model is exact only near level and at low rates. Because the
error is the shortest-path quaternion one it still turns the short way from any attitude
but the 180 deg one, but nothing is claimed (or tested) beyond 90 deg from the reference.

Anti-windup: the integral is not advanced while the torque is clipped in the direction it
would push, and its torque ``k_i int e`` is limited to ``integral_limit`` of the torque limit.

Status (``ControlStatus``): ``s = e_w + (k_e / k_w) e`` (the surface the PD part drives to
zero, rad/s), ``integral = -k_i int e / J`` (rad/s^2), ``z`` the feedback acceleration
``(tau - J R^T omegadot_d) / J`` as applied.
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


def lqr_axis_gains(
    inertia: float, torque_limit: float, q: tuple[float, float, float], torque_weight: float
) -> tuple[float, float, float]:
    """``(k_i, k_e, k_w)`` of one axis (torque per rad s, per rad, per rad/s) from the CARE."""
    import numpy as np
    from scipy.linalg import solve_continuous_are

    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    b = np.array([[0.0], [0.0], [1.0 / inertia]])
    r = np.array([[torque_weight / (torque_limit * torque_limit)]])
    p = solve_continuous_are(a, b, np.diag(q), r)
    k = np.linalg.solve(r, b.T @ p)[0]
    return (float(k[0]), float(k[1]), float(k[2]))


class LqrController:
    """LQR with integral action (module docstring); torque in N m, body FRD.

    ``q_integral``, ``q_attitude``, ``q_rate`` per axis are Q's diagonal; ``torque_weight``
    scales R; ``integral_limit`` is a fraction of ``torque_limit_nm``. The gains are in
    ``self.k_int``, ``self.k_att``, ``self.k_rate``.
    """

    def __init__(
        self,
        inertia_kg_m2: Sequence[float],
        torque_limit_nm: Sequence[float],
        *,
        q_integral: Sequence[float],
        q_attitude: Sequence[float],
        q_rate: Sequence[float],
        torque_weight: float,
        integral_limit: float,
    ) -> None:
        if not (torque_weight > 0.0 and 0.0 <= integral_limit <= 1.0):
            raise ValueError("torque_weight must be positive and integral_limit in [0, 1]")
        self.inertia = vec3(inertia_kg_m2, "inertia_kg_m2", positive=True)
        self.torque_limit_nm = vec3(torque_limit_nm, "torque_limit_nm", positive=True)
        qi = vec3(q_integral, "q_integral", positive=True)
        qa = vec3(q_attitude, "q_attitude", positive=True)
        qr = vec3(q_rate, "q_rate")
        gains = [
            lqr_axis_gains(self.inertia[i], self.torque_limit_nm[i], (qi[i], qa[i], qr[i]),
                           torque_weight)
            for i in range(3)
        ]  # fmt: skip
        self.k_int: Vec3 = (gains[0][0], gains[1][0], gains[2][0])
        self.k_att: Vec3 = (gains[0][1], gains[1][1], gains[2][1])
        self.k_rate: Vec3 = (gains[0][2], gains[1][2], gains[2][2])
        self.int_max = tuple(
            integral_limit * t / k for t, k in zip(self.torque_limit_nm, self.k_int, strict=True)
        )
        self.reset()

    def reset(self) -> None:
        """Clear the integral of the attitude error."""
        self._int = [0.0, 0.0, 0.0]

    def update(
        self, q: Quat, omega_rad_s: Vec3, ref: RefSample, dt_s: float
    ) -> tuple[Vec3, ControlStatus]:
        check_update_inputs(omega_rad_s, dt_s)
        q = quat.normalize(q)
        qe = quat.error(q, ref.q_d)
        e = (2.0 * qe[1], 2.0 * qe[2], 2.0 * qe[3])
        wd = quat.rotate_inv(qe, ref.omega_d_rad_s)
        ad = quat.rotate_inv(qe, ref.omegadot_d_rad_s2)
        w = omega_rad_s
        ew = (w[0] - wd[0], w[1] - wd[1], w[2] - wd[2])
        j, ki, ke, kw, it = self.inertia, self.k_int, self.k_att, self.k_rate, self._int
        ff = (j[0] * ad[0], j[1] * ad[1], j[2] * ad[2])
        raw = tuple(ff[i] - ki[i] * it[i] - ke[i] * e[i] - kw[i] * ew[i] for i in range(3))
        tau, sat, sign = saturate((raw[0], raw[1], raw[2]), self.torque_limit_nm)
        for i in range(3):
            # -k_i e dt is the integral's push on the torque: hold it against a clipped side.
            push = -e[i]
            if not ((sign[i] > 0 and push > 0.0) or (sign[i] < 0 and push < 0.0)):
                m = self.int_max[i]
                it[i] = max(-m, min(m, it[i] + e[i] * dt_s))
        s = tuple(ew[i] + ke[i] / kw[i] * e[i] for i in range(3))
        status = ControlStatus(
            (s[0], s[1], s[2]),
            (-ki[0] * it[0] / j[0], -ki[1] * it[1] / j[1], -ki[2] * it[2] / j[2]),
            ((tau[0] - ff[0]) / j[0], (tau[1] - ff[1]) / j[1], (tau[2] - ff[2]) / j[2]),
            sat,
            quat.angle_between(q, ref.q_d) * RAD2DEG,
        )
        return tau, status
