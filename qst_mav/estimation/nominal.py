"""The rate estimator's nominal-state algebra, written out on plain floats.

Each function is a composition of :mod:`qst_mav.quat` functions with the same arithmetic,
operation for operation, so its result is bit-identical to the composition named in its
docstring (``tests/test_estimation_nominal.py`` checks it): the filter runs these once or
twice per sample, and the composed forms spend about as long on calls and intermediate tuples
as on the arithmetic. A zero, NaN or infinite quaternion raises
:class:`~qst_mav.quat.QuaternionError` where the composition would.
"""

from __future__ import annotations

import math

from qst_mav import quat
from qst_mav.types import Quat, Vec3

__all__ = ["attitude_innovation", "fold_rotation", "propagate_attitude"]

Rot9 = tuple[float, float, float, float, float, float, float, float, float]


def _half_exp(r0: float, r1: float, r2: float) -> Quat:
    """``quat.from_rotvec((r0, r1, r2))``, i.e. ``quat.exp`` of half the rotation vector."""
    x, y, z = 0.5 * r0, 0.5 * r1, 0.5 * r2
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-8:
        s = 1.0 - a * a / 6.0
        return (1.0 - 0.5 * a * a, x * s, y * s, z * s)
    s = math.sin(a) / a
    return (math.cos(a), x * s, y * s, z * s)


def _unit_scale(q: Quat) -> float:
    """``1 / norm(q)``, raising as ``quat.normalize`` does on a zero or non-finite q."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not math.isfinite(n) or n < 1e-12:
        quat.normalize(q)  # raises QuaternionError with its message
    return 1.0 / n


def propagate_attitude(q: Quat, w: Vec3, a: Vec3, dt: float) -> tuple[Quat, Rot9]:
    """The nominal attitude over dt at the mid-step rate (eq 6): ``dq = quat.from_rotvec((w
    + a dt / 2) dt)``; returns ``quat.mul(q, dq)`` and ``quat.to_matrix(quat.conj(dq))``
    row-major (the error state's rotation ``exp(-[step x])`` in F)."""
    hdt = 0.5 * dt
    dw, dx, dy, dz = _half_exp(
        (w[0] + a[0] * hdt) * dt, (w[1] + a[1] * hdt) * dt, (w[2] + a[2] * hdt) * dt
    )
    aw, ax, ay, az = q
    qn = (
        aw * dw - ax * dx - ay * dy - az * dz,
        aw * dx + ax * dw + ay * dz - az * dy,
        aw * dy - ax * dz + ay * dw + az * dx,
        aw * dz + ax * dy - ay * dx + az * dw,
    )
    c = (dw, -dx, -dy, -dz)
    s = _unit_scale(c)
    w0, x, y, z = c[0] * s, c[1] * s, c[2] * s, c[3] * s
    return qn, (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w0 * z),
        2 * (x * z + w0 * y),
        2 * (x * y + w0 * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w0 * x),
        2 * (x * z - w0 * y),
        2 * (y * z + w0 * x),
        1 - 2 * (x * x + y * y),
    )


def attitude_innovation(q: Quat, q_m: Quat) -> Vec3:
    """``quat.to_rotvec(quat.mul(quat.conj(q), q_m))``: the body-frame rotation vector from
    q to q_m on the shortest path (q and -q are one attitude)."""
    aw, ax, ay, az = q[0], -q[1], -q[2], -q[3]
    bw, bx, by, bz = q_m
    e = (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )
    if e[0] < 0.0:  # quat.canonical
        e = (-e[0], -e[1], -e[2], -e[3])
    s = _unit_scale(e)  # quat.log normalizes first
    w0, x, y, z = e[0] * s, e[1] * s, e[2] * s, e[3] * s
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        v: Vec3 = (0.0, 0.0, 0.0)
    else:
        k = math.atan2(n, w0) / n
        v = (x * k, y * k, z * k)
    return (2.0 * v[0], 2.0 * v[1], 2.0 * v[2])


def fold_rotation(q: Quat, r0: float, r1: float, r2: float) -> Quat:
    """``quat.normalize(quat.mul(q, quat.from_rotvec((r0, r1, r2))))``: an accepted angle
    correction folded into the nominal attitude."""
    bw, bx, by, bz = _half_exp(r0, r1, r2)
    aw, ax, ay, az = q
    p = (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )
    s = _unit_scale(p)
    return (p[0] * s, p[1] * s, p[2] * s, p[3] * s)
