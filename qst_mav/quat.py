"""Quaternion math on plain floats.

The one convention of the project: Hamilton product, scalar first ``(w, x, y, z)``, the
quaternion ``q_ned_frd`` rotating body-FRD vectors into NED (``v_ned = q v_frd q*``), exactly
as MAVLink's ATTITUDE_QUATERNION sends it. Body rates ``omega`` are in the body frame.

The paper writes ``Q = q0 + q1 i + q2 j + q3 k`` (eq 1) but stacks ``S(Q)`` vector-first
(eq 8: the first three rows are ``q0 I + [q x]``, the last is ``-q^T``). Here ``S(q)`` keeps
the same columns with the rows in scalar-first order (``-q^T`` first) so that
``qdot = 1/2 S(q) omega`` holds with ``qdot`` scalar first; the two differ only by that row
permutation.

Single quaternions are tuples of floats: at 1 kHz the controller calls these a few times per
cycle, and tuple arithmetic is several times faster than 4-element numpy arrays (see
``qst-mav bench quat`` and BENCHMARKS.md). Batched numpy versions carry a ``_batch``
suffix and take arrays of shape (N, 4) / (N, 3).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from qst_mav.errors import QstMavError
from qst_mav.types import FloatArray, Mat3, Quat, Vec3

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)


class QuaternionError(QstMavError, ValueError):
    """A quaternion that cannot be used: zero, NaN or infinite."""


def mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def conj(q: Quat) -> Quat:
    """Conjugate; for a unit quaternion this is the inverse rotation."""
    return (q[0], -q[1], -q[2], -q[3])


def norm(q: Quat) -> float:
    """Euclidean norm (the paper's eq 2 writes its square)."""
    return math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def _checked_norm(q: Quat) -> float:
    n = norm(q)
    if not math.isfinite(n):
        raise QuaternionError(f"quaternion {q!r} has a NaN or infinite component")
    if n < 1e-12:
        raise QuaternionError(f"quaternion {q!r} has zero norm and no direction")
    return n


def inv(q: Quat) -> Quat:
    """Multiplicative inverse ``q^-1 = q* / |q|^2``; raises on a zero or non-finite q."""
    n = _checked_norm(q)
    s = 1.0 / (n * n)
    return (q[0] * s, -q[1] * s, -q[2] * s, -q[3] * s)


def normalize(q: Quat) -> Quat:
    """Unit quaternion in the direction of q; raises QuaternionError on zero, NaN or inf."""
    s = 1.0 / _checked_norm(q)
    return (q[0] * s, q[1] * s, q[2] * s, q[3] * s)


def canonical(q: Quat) -> Quat:
    """The representative of the rotation with ``w >= 0`` (q and -q are one attitude)."""
    if q[0] < 0.0:
        return (-q[0], -q[1], -q[2], -q[3])
    return q


def rotate(q: Quat, v: Vec3) -> Vec3:
    """``q v q*``: a body-frame vector expressed in the reference (NED) frame."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (q_vec x v); v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def rotate_inv(q: Quat, v: Vec3) -> Vec3:
    """``q* v q``: a reference-frame vector expressed in the body frame."""
    return rotate(conj(q), v)


def to_matrix(q: Quat) -> Mat3:
    """Rotation matrix R with ``R @ v_body = v_ned`` (q need not be exactly unit)."""
    w, x, y, z = normalize(q)
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def from_matrix(m: Mat3 | FloatArray) -> Quat:
    """Unit quaternion (w >= 0) of a rotation matrix, by Shepperd's method."""
    r = [[float(m[i][j]) for j in range(3)] for i in range(3)]
    tr = r[0][0] + r[1][1] + r[2][2]
    if not math.isfinite(tr):
        raise QuaternionError("rotation matrix has a NaN or infinite entry")
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s)
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(max(1.0 + r[0][0] - r[1][1] - r[2][2], 0.0))
        q = ((r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s)
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(max(1.0 + r[1][1] - r[0][0] - r[2][2], 0.0))
        q = ((r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + r[2][2] - r[0][0] - r[1][1], 0.0))
        q = ((r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s)
    return canonical(normalize(q))


def from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """ZYX (yaw, then pitch, then roll) Euler angles in rad to a unit quaternion."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


# |sin(pitch)| within this of 1 is gimbal lock. The lock branch drops a pitch deviation of up
# to sqrt(2 TOL) (4.5e-7 rad here; 1e-9 lost 4.5e-5 rad, which hypothesis found); above it
# the general formula's atan2 arguments are ~sqrt(TOL) against 1e-16 rounding: ~1e-9 rad.
GIMBAL_LOCK_TOL = 1e-13


def to_euler(q: Quat) -> Vec3:
    """ZYX Euler angles (roll, pitch, yaw) in rad, roll and yaw in (-pi, pi].

    At pitch = +/-90 deg only roll -/+ yaw is defined; the result then has roll = 0 and the
    whole rotation about the vertical in yaw, so ``from_euler(*to_euler(q))`` is still q.
    """
    w, x, y, z = normalize(q)
    sinp = 2.0 * (w * y - x * z)
    if sinp >= 1.0 - GIMBAL_LOCK_TOL or sinp <= -1.0 + GIMBAL_LOCK_TOL:
        pitch = math.copysign(0.5 * math.pi, sinp)
        # With roll = 0: q = (cos(y/2)cos(p/2), -sin(y/2)sin(p/2), cos(y/2)sin(p/2), ...)
        yaw = -2.0 * math.atan2(x, w) if sinp > 0 else 2.0 * math.atan2(x, w)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        return (0.0, pitch, yaw)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(sinp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def euler_rates_to_body(
    roll: float, pitch: float, droll: float, dpitch: float, dyaw: float
) -> Vec3:
    """ZYX Euler-angle rates to body rates, ``omega = W(roll, pitch) (roll', pitch', yaw')``.

    W is regular everywhere; its inverse (:func:`body_to_euler_rates`) has ``1/cos(pitch)``
    and is singular at pitch = +/-90 deg. The one copy of the ZYX rate kinematics: the plant's
    hard stops, the rig bridge's rate filter and the Euler references use it.
    """
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (
        droll - sp * dyaw,
        cr * dpitch + sr * cp * dyaw,
        -sr * dpitch + cr * cp * dyaw,
    )


def body_to_euler_rates(roll: float, pitch: float, omega: Vec3) -> Vec3:
    """Body rates to ZYX Euler-angle rates ``(roll', pitch', yaw')``, the inverse of
    :func:`euler_rates_to_body` (singular at pitch = +/-90 deg)."""
    sr, cr = math.sin(roll), math.cos(roll)
    cp, tp = math.cos(pitch), math.tan(pitch)
    wx, wy, wz = omega
    return (wx + (sr * wy + cr * wz) * tp, cr * wy - sr * wz, (sr * wy + cr * wz) / cp)


def skew(v: Vec3) -> Mat3:
    """``[v x]`` of eq 9: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v
    return ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))


def S(q: Quat) -> FloatArray:
    """The 4x3 matrix S(Q) of eq 8, rows in scalar-first order (see the module docstring).

    ``qdot = 1/2 S(q) omega`` (eq 6) and ``S(q)^T S(q) = I`` for a unit q (Property 1).
    """
    w, x, y, z = q
    return np.array(
        [
            [-x, -y, -z],
            [w, -z, y],
            [z, w, -x],
            [-y, x, w],
        ]
    )


def qdot(q: Quat, omega: Vec3) -> Quat:
    """Quaternion rate from body rates, eq 6: ``qdot = 1/2 S(q) omega = 1/2 q * (0, omega)``."""
    w, x, y, z = q
    p, r_, s = omega
    return (
        0.5 * (-x * p - y * r_ - z * s),
        0.5 * (w * p - z * r_ + y * s),
        0.5 * (z * p + w * r_ - x * s),
        0.5 * (-y * p + x * r_ + w * s),
    )


def omega_from_qdot(q: Quat, qd: Quat) -> Vec3:
    """Body rates ``omega = 2 S(q)^T qdot`` (Property 1, eq 20); q must be unit."""
    w, x, y, z = q
    a, b, c, d = qd
    return (
        2.0 * (-x * a + w * b + z * c - y * d),
        2.0 * (-y * a - z * b + w * c + x * d),
        2.0 * (-z * a + y * b - x * c + w * d),
    )


def exp(v: Vec3) -> Quat:
    """Exponential of the pure quaternion (0, v): ``(cos|v|, sin|v| v/|v|)``."""
    x, y, z = v
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-8:
        # Taylor series: sin(a)/a = 1 - a^2/6, exact to float precision here.
        s = 1.0 - a * a / 6.0
        return (1.0 - 0.5 * a * a, x * s, y * s, z * s)
    s = math.sin(a) / a
    return (math.cos(a), x * s, y * s, z * s)


def log(q: Quat) -> Vec3:
    """Logarithm of a unit quaternion, the inverse of :func:`exp` for angles |v| <= pi."""
    w, x, y, z = normalize(q)
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (0.0, 0.0, 0.0)
    a = math.atan2(n, w)
    s = a / n
    return (x * s, y * s, z * s)


def from_rotvec(r: Vec3) -> Quat:
    """Rotation vector (axis times angle, rad) to quaternion: ``exp(r / 2)``."""
    return exp((0.5 * r[0], 0.5 * r[1], 0.5 * r[2]))


def to_rotvec(q: Quat) -> Vec3:
    """Rotation vector of the shortest rotation q represents (angle in [0, pi])."""
    v = log(canonical(q))
    return (2.0 * v[0], 2.0 * v[1], 2.0 * v[2])


def error(q: Quat, q_d: Quat) -> Quat:
    """Error quaternion ``q_e = q_d^-1 * q`` on the shortest path (``w >= 0``).

    q_e rotates the desired body frame into the actual one; its vector part is
    ``sin(angle/2) * axis`` in body coordinates.
    """
    return canonical(mul(conj(q_d), q))


def angle_between(q: Quat, q_d: Quat) -> float:
    """Angle (rad, in [0, pi]) of the shortest rotation between two attitudes."""
    d = abs(q[0] * q_d[0] + q[1] * q_d[1] + q[2] * q_d[2] + q[3] * q_d[3])
    d /= norm(q) * norm(q_d)
    return 2.0 * math.acos(min(1.0, d))


def integrate(q: Quat, omega: Vec3, dt: float) -> Quat:
    """Exact attitude after dt at constant body rate omega: ``q * exp(omega dt / 2)``."""
    h = 0.5 * dt
    return mul(q, exp((omega[0] * h, omega[1] * h, omega[2] * h)))


def from_two_vectors(src: Vec3, dst: Vec3) -> Quat:
    """Unit quaternion of the shortest rotation taking the direction of ``src`` to that of
    ``dst`` (as PX4's ``matrix::Quaternion(src, dst)``); for opposite vectors, a half turn
    about an axis perpendicular to ``src``."""
    sx, sy, sz = src
    dx, dy, dz = dst
    cx, cy, cz = sy * dz - sz * dy, sz * dx - sx * dz, sx * dy - sy * dx
    dot = sx * dx + sy * dy + sz * dz
    ns = math.sqrt(sx * sx + sy * sy + sz * sz)
    nd = math.sqrt(dx * dx + dy * dy + dz * dz)
    nc = math.sqrt(cx * cx + cy * cy + cz * cz)
    if dot < 0.0 and nc > 0.0:
        # Obtuse: dot + ns nd below cancels; the angle from atan2 and the axis c / |c| stay
        # accurate up to exactly opposite vectors.
        half = 0.5 * math.atan2(nc, dot)
        k = math.sin(half) / nc
        return normalize((math.cos(half), k * cx, k * cy, k * cz))
    if dot < 0.0:
        # Half turn: the axis is src crossed with the base vector it is least aligned with.
        ax, ay, az = abs(sx), abs(sy), abs(sz)
        if ax <= ay and ax <= az:
            cx, cy, cz = 0.0, sz, -sy
        elif ay <= az:
            cx, cy, cz = -sz, 0.0, sx
        else:
            cx, cy, cz = sy, -sx, 0.0
        return normalize((0.0, cx, cy, cz))
    return normalize((dot + ns * nd, cx, cy, cz))


def cross(a: Vec3, b: Vec3) -> Vec3:
    """Cross product of 3-vectors."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# ---- batched versions (numpy, shape (N, 4) / (N, 3)) ----------------------------------------


def _arr(x: npt.ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def mul_batch(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Hamilton product row by row (broadcasting allowed)."""
    aw, ax, ay, az = np.moveaxis(_arr(a), -1, 0)
    bw, bx, by, bz = np.moveaxis(_arr(b), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conj_batch(q: npt.ArrayLike) -> FloatArray:
    """Conjugate of each row."""
    out = np.array(q, dtype=np.float64)
    out[..., 1:] *= -1.0
    return out


def to_euler_batch(q: npt.ArrayLike) -> FloatArray:
    """ZYX Euler angles (roll, pitch, yaw) in rad for each row, as :func:`to_euler`: at
    gimbal lock roll = 0 and the rotation about the vertical all in yaw."""
    qa = _arr(q)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(qa, -1, 0)
    sinp = np.clip(2.0 * (w * y - x * z), -1.0, 1.0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(sinp)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    lock = np.abs(sinp) >= 1.0 - GIMBAL_LOCK_TOL
    if np.any(lock):  # the scalar version's branch, element by element
        lock_yaw = np.where(sinp > 0, -2.0, 2.0) * np.arctan2(x, w)
        roll = np.where(lock, 0.0, roll)
        pitch = np.where(lock, np.copysign(0.5 * np.pi, sinp), pitch)
        yaw = np.where(lock, np.arctan2(np.sin(lock_yaw), np.cos(lock_yaw)), yaw)
    return np.stack([roll, pitch, yaw], axis=-1)


def angle_between_batch(q: npt.ArrayLike, q_d: npt.ArrayLike) -> FloatArray:
    """Shortest-rotation angle (rad) between rows of q and q_d."""
    qa, qb = _arr(q), _arr(q_d)
    d = np.abs(np.sum(qa * qb, axis=-1))
    d = d / (np.linalg.norm(qa, axis=-1) * np.linalg.norm(qb, axis=-1))
    return 2.0 * np.arccos(np.minimum(1.0, d))


def rotate_batch(q: npt.ArrayLike, v: npt.ArrayLike) -> FloatArray:
    """``q v q*`` row by row."""
    qa, va = _arr(q), _arr(v)
    w = qa[..., :1]
    u = qa[..., 1:]
    t = 2.0 * np.cross(u, va)
    return va + w * t + np.cross(u, t)
