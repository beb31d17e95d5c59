"""The plant's rigid-body dynamics (eq 6-7) and their RK4 step.

``qdot = 1/2 S(q) omega``, ``J omegadot = -[omega x] J omega + u + d`` with a diagonal
(principal) inertia J, integrated by classical RK4 with the torque held over the step
(zero-order hold) and the quaternion renormalized after each step. The state is one tuple of 7
floats with the named slices :data:`Q` and :data:`OMEGA`; :func:`f` is the right-hand side
``f(t, x, u, params)``. No gravity torque: the Quanser rig is balanced about its pivot and the
paper's model has none.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

from qst_mav.types import Vec3

__all__ = ["OMEGA", "BodyParams", "Q", "State", "f", "kernel", "rk4", "rk4_step"]

# Named slices of the 7-float state tuple x.
Q = slice(0, 4)
OMEGA = slice(4, 7)

State = tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class BodyParams:
    """Principal inertia (kg m^2) of the rigid body of eq 7."""

    jx: float
    jy: float
    jz: float


def f(t: float, x: Sequence[float], u: Vec3, p: BodyParams) -> State:
    """Right-hand side of eq 6-7: ``xdot`` for ``x = (q, omega)`` and total body torque u.

    ``qdot = 1/2 S(q) omega`` (eq 6); ``omegadot = J^-1 (-[omega x] J omega + u)`` (eq 7, with
    the disturbance d already added into u). Autonomous: t is accepted for the usual signature.
    """
    qw, qx, qy, qz, wx, wy, wz = x
    jx, jy, jz = p.jx, p.jy, p.jz
    return (
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx - qz * wy + qy * wz),
        0.5 * (qz * wx + qw * wy - qx * wz),
        0.5 * (-qy * wx + qx * wy + qw * wz),
        (u[0] - (jz - jy) * wy * wz) / jx,
        (u[1] - (jx - jz) * wz * wx) / jy,
        (u[2] - (jy - jx) * wx * wy) / jz,
    )


def rk4_step(t: float, x: State, u: Vec3, p: BodyParams, h: float) -> State:
    """One classical RK4 step of :func:`f` with u held, then the quaternion renormalized
    (:func:`rk4` with p's inertia; t is unused, f is autonomous)."""
    return rk4(x, u, p.jx, p.jy, p.jz, h)


def rk4(x: State, u: Vec3, jx: float, jy: float, jz: float, h: float) -> State:
    """:func:`rk4_step`'s arithmetic: :func:`f`'s four stages inline on floats (the hot
    path), bit-identical to the generic form (``tests/test_plant.py``). The quaternion rates
    are kept doubled, f's ``0.5 *`` moved into the step sizes (``h/4``, ``h/12``); a factor of
    two is exact and commutes with every rounding (away from subnormals). Plain float
    operations only, so :func:`kernel` can compile it to the same bits."""
    hh = 0.5 * h
    hq = 0.5 * hh  # (h/2) * 0.5
    h6 = h / 6.0
    h12 = 0.5 * h6  # (h/6) * 0.5
    cx, cy, cz = jz - jy, jx - jz, jy - jx
    u0, u1, u2 = u
    x0, x1, x2, x3, x4, x5, x6 = x
    # Stage a: f at x (quaternion part doubled).
    a0 = -x1 * x4 - x2 * x5 - x3 * x6
    a1 = x0 * x4 - x3 * x5 + x2 * x6
    a2 = x3 * x4 + x0 * x5 - x1 * x6
    a3 = -x2 * x4 + x1 * x5 + x0 * x6
    a4 = (u0 - cx * x5 * x6) / jx
    a5 = (u1 - cy * x6 * x4) / jy
    a6 = (u2 - cz * x4 * x5) / jz
    # Stage b: f at x + h/2 a.
    s0, s1, s2, s3 = x0 + hq * a0, x1 + hq * a1, x2 + hq * a2, x3 + hq * a3
    s4, s5, s6 = x4 + hh * a4, x5 + hh * a5, x6 + hh * a6
    b0 = -s1 * s4 - s2 * s5 - s3 * s6
    b1 = s0 * s4 - s3 * s5 + s2 * s6
    b2 = s3 * s4 + s0 * s5 - s1 * s6
    b3 = -s2 * s4 + s1 * s5 + s0 * s6
    b4 = (u0 - cx * s5 * s6) / jx
    b5 = (u1 - cy * s6 * s4) / jy
    b6 = (u2 - cz * s4 * s5) / jz
    # Stage c: f at x + h/2 b.
    s0, s1, s2, s3 = x0 + hq * b0, x1 + hq * b1, x2 + hq * b2, x3 + hq * b3
    s4, s5, s6 = x4 + hh * b4, x5 + hh * b5, x6 + hh * b6
    c0 = -s1 * s4 - s2 * s5 - s3 * s6
    c1 = s0 * s4 - s3 * s5 + s2 * s6
    c2 = s3 * s4 + s0 * s5 - s1 * s6
    c3 = -s2 * s4 + s1 * s5 + s0 * s6
    c4 = (u0 - cx * s5 * s6) / jx
    c5 = (u1 - cy * s6 * s4) / jy
    c6 = (u2 - cz * s4 * s5) / jz
    # Stage d: f at x + h c.
    s0, s1, s2, s3 = x0 + hh * c0, x1 + hh * c1, x2 + hh * c2, x3 + hh * c3
    s4, s5, s6 = x4 + h * c4, x5 + h * c5, x6 + h * c6
    d0 = -s1 * s4 - s2 * s5 - s3 * s6
    d1 = s0 * s4 - s3 * s5 + s2 * s6
    d2 = s3 * s4 + s0 * s5 - s1 * s6
    d3 = -s2 * s4 + s1 * s5 + s0 * s6
    y0 = x0 + h12 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
    y1 = x1 + h12 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
    y2 = x2 + h12 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    y3 = x3 + h12 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
    n = 1.0 / math.sqrt(y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3)
    z4 = x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + (u0 - cx * s5 * s6) / jx)
    z5 = x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + (u1 - cy * s6 * s4) / jy)
    z6 = x6 + h6 * (a6 + 2.0 * b6 + 2.0 * c6 + (u2 - cz * s4 * s5) / jz)
    return (y0 * n, y1 * n, y2 * n, y3 * n, z4, z5, z6)


Rk4 = Callable[[State, Vec3, float, float, float, float], State]
_SIGNATURE = "UniTuple(float64, 7)(UniTuple(float64, 7), UniTuple(float64, 3), f8, f8, f8, f8)"
_compiled: list[Rk4] = []  # the compiled rk4, once per process


def kernel() -> Rk4:
    """:func:`rk4` compiled by numba, else :func:`rk4` itself (numba missing, or
    ``QST_MAV_JIT=0``). The same bits either way: numba compiles without fast-math, so every
    product, sum, quotient and the square root are the IEEE operations Python performs, in
    the same order, none fused (``tests/test_plant.py`` checks both against each other); only
    a NaN's sign and payload may differ, once the state has already blown up. The
    Python RK4 was a seventh of the in-process loop's time; compiled it costs a fifth of that
    (0.7 against 3.5 us). Cached on disk (``cache=True``): a later process loads it instead of
    compiling (numba's import and the load, about 0.6 s)."""
    if os.environ.get("QST_MAV_JIT", "1") == "0":
        return rk4
    if not _compiled:
        try:
            import numba
        except ImportError:
            return rk4
        _compiled.append(_compile(numba))
    return _compiled[0]


def _compile(numba: Any) -> Rk4:
    """The cached build; a cache it cannot load (written by another import path of this
    module, say) costs a fresh compile, and a failing compile the Python kernel."""
    for cache in (True, False):
        try:
            return cast(Rk4, numba.njit(_SIGNATURE, cache=cache)(rk4))
        except Exception as e:  # numba's errors have no common root; rk4 gives the same bits
            why = e
    warnings.warn(
        f"numba could not compile the plant's RK4 ({why}); flying the Python one", stacklevel=3
    )
    return rk4
