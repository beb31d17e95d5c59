"""The quaternion super-twisting attitude controller (eq 17-24), with saturation.

Plant (eq 6-7): ``qdot = 1/2 S(q) omega``, ``J omegadot = -[omega x] J omega + tau + d``, J the
diagonal principal inertia. Sliding variable (eq 17) ``s = e_w + Lambda e_q``, Lambda =
diag(lambda). The torque (eq 23, J multiplied out, the unknown d taken as d_hat = 0)::

    tau = [omega x] J omega + J (a_ff + z)

with z the super-twisting term of eq 24 (per axis, see :mod:`qst_mav.control.sta`), and a_ff
the feed-forward that makes the closed loop ``s' = z + J^-1 d`` (eq 25-26). The two error
formulations differ in e_q, e_w and hence a_ff.

``paper`` (eq 18-19 as printed). The paper is loose about dimensions: S(Q) is 4x3 but s, e_q
and lambda are 3-vectors, so e_q can only be the *vector part*: ``e_q = vec(q) - vec(q_d)``,
``e_w = omega - omega_d``. Differentiating (eq 22) with ``vec(qdot) = 1/2 (q0 I + [q x])
omega`` (the vector rows of eq 6/8) gives the eq 23 feed-forward with the paper's own terms::

    a_ff = omegadot_d - 1/2 Lambda (q0 omega + q x omega) + Lambda vec(qdot_d)

where ``qdot_d = 1/2 q_d * (0, omega_d)`` and ``omega_d`` is read in the desired body frame
(eq 20 writes ``2 S(Q)^T Qdot_d``; only ``S(Q_d)`` makes that the desired body rate). This
error is additive on the unit sphere: q and -q are one attitude but give different e_q, and
there is no shortest-path (unwinding) fix, so a sign flip of the measured quaternion is a
jump of e_q by -2 vec(q); it is kept as printed, for faithfulness. Its e_w compares the body
rate with the desired rate expressed in another frame, which is exact only when q = q_d.

``multiplicative`` (default). Error quaternion on the shortest path ``q_e = q_d^-1 * q``,
sign chosen so that its scalar part is >= 0 (the measured sign does not matter), ``e_q =
vec(q_e)`` (body frame, ``sin(angle/2) axis``), and the rate error in the body frame ``e_w =
omega - R(q_e)^T omega_d`` (R(q_e) rotates body vectors into the desired body frame). The
kinematics that replace the paper's in eq 22::

    q_e' = 1/2 q_e * (0, e_w)  =>  e_q' = 1/2 (eta_e I + [eps_e x]) e_w
    d/dt (R(q_e)^T omega_d) = R(q_e)^T omegadot_d - omega x (R(q_e)^T omega_d)

(the second because ``R(q_e)' = R(q_e) [e_w x]``; the same term as the ``hat(W) R^T R_d W_d``
of Lee, Leok and McClamroch 2010). So ``s' = omegadot - R^T omegadot_d + omega x (R^T
omega_d) + 1/2 Lambda T(q_e) e_w`` and::

    a_ff = R(q_e)^T omegadot_d - omega x (R(q_e)^T omega_d) - 1/2 Lambda (eta_e e_w + eps_e x e_w)

On s = 0, ``eta_e' = 1/2 eps_e^T Lambda eps_e >= 0``: the attitude converges from every start
but the exact 180 deg one, where the shortest-path sign switches (almost global). It differs
from the paper in three places: the error is a rotation (invariant to the sign of q), the rate
error is compared in one frame, and the feed-forward carries the frame-rotation term.

Surface (``surface``): ``linear`` is eq 17, ``s = e_w + Lambda e_q``; on s = 0 the loop asks
for the deceleration lambda / 2 |omega|, which from far away exceeds any authority unless lambda
is small (the gain designer's lambda_auth). ``limited`` (multiplicative error only) replaces
``Lambda e_q`` per axis by ``phi(e_q)``, linear with slope lambda near zero and, beyond ``e_lin
= 2 D / lambda^2``, the braking curve ``phi(e) = sign(e) (4 D (|e| - e_lin / 2))^(1/2)``, D =
``surface_accel_fraction`` tau_max / J: with e' = omega / 2 (small angles) a motion on s = 0
decelerates at exactly D there, and at most D in the linear part. phi is C1 (value lambda e_lin
and slope lambda at e_lin), the shape of ArduPilot's ``sqrt_controller`` (AC_AttitudeControl)
in the e_q coordinate. Eq 23's feed-forward then carries ``phi'(e_q) e_q'`` in place of
``lambda e_q'``, ``phi'(e) = 2 D / |phi(e)|`` on the curve. So lambda sets only the final
approach (exp(-lambda t / 2)) and the rest noise, no longer the authority far away.

Decoupled sliding (``decoupled``, multiplicative error only; not in the paper). Eq 17 puts
one sliding variable on each axis, but the error kinematics couple them off the surface: with
``e_w = s - Lambda e_q`` and one lambda,

    e_q' = 1/2 (eta I + [e_q x]) s - 1/2 lambda eta e_q

(the ``e_q x Lambda e_q`` term vanishes), so an axis on its own surface (s_i = 0) is still
driven by ``1/2 (e_q x s)_i`` while another axis is off its surface, as the rig's yaw is while
it reaches at its limit: in the comparison's motor-lag-4x run of seed 2 the roll, started 6 deg
off, ran 0.29 deg past zero while pitch and yaw came in from 17 deg (its overshoot rows). With
``decoupled`` the law is applied per axis to::

    sigma = M s,   M = I + [a x],   a = e_q / eta

so that ``e_q' = 1/2 eta sigma - 1/2 lambda eta e_q``: each axis on sigma_i = 0 decays at lambda
eta / 2 whatever the others do. sigma = 0 exactly where s = 0 (det M = 1 + |a|^2), so the
surface and its convergence are eq 17's; only the reaching differs. ``sigma' = M s' + a' x s``,
so z is computed for sigma without limits and mapped back, ``z_s = M^-1 (z - a' x s)`` with
``M^-1 = (I - [a x] + a a^T) / (1 + |a|^2)``, within the axis limits: an axis past its limit
is held there and the other rows of ``M z_s = z - a' x s`` are solved again with it, so the
axes inside their limits still get exactly their sigma-rates (a yaw at its limit does not drag
the roll along) and only the held axes, reported saturated, get less. A held axis's step is
then given the sigma-rate it gets, ``(M z_s + a' x s)_i``, as its limit, so the conditioned
update (C) and the anti-windup act on what is realizable, and the proper step's perturbation
estimate reads the sigma-rates that were applied. eta is floored at ``ETA_MIN`` (0.5: errors
up to 120 deg exact; beyond, a = e_q / ETA_MIN, at most 2 |e_q|, and a' jumps where the floor
starts), so M stays bounded near the 180 deg error. With unequal lambdas or the limited
surface the term ``e_q x phi(e_q)`` remains: only the s part is decoupled. Not with the
explicit step: where it chatters (the paper's k1 on the rig, yaw switching between its limits
every step) the product ``a' x s`` of two chattering signals has a mean, a bias that held the
pitch 0.28 deg off in a test where the coupled law holds 0.08; the implicit and proper steps
do not chatter. The perturbation
the sigma-step sees is ``M J^-1 d``, up to (1 + |a|^2)^(1/2) times J^-1 d far from the goal
(sqrt 2 at 90 deg) and J^-1 d near it. Cost, measured by ``qst-mav bench controller`` on its
closed-loop states (many of them saturated): 9.8 -> 24.8 us per update with the designed rig
gains, about 5 % of the daemon loop's median cycle.

Saturation: per-axis torque limits (``cfg.torque_limits_nm()``). z is limited to what the
limits leave after the feed-forward, so the command never exceeds them; the integral term is
kept from winding up (anti-windup, :mod:`qst_mav.control.sta`): ``|nu| <= tau_max / J``, and
no integration further into an active saturation (explicit, implicit) or the conditioned
update (proper, eq C).

Discretization (:mod:`qst_mav.control.sta`): ``implicit`` (this constructor's default, kept
for the tests and callers written against it; ``controller.discretization`` defaults to
``proper``), ``explicit``, or ``proper``, which keeps per axis the last s and z and a model
of the actuator lag (``actuator_time_constant_s``, from ``cfg.actuators``) to reconstruct the
perturbation (eq P3-P3'), low-passed with ``perturbation_filter_s`` (eq P3f; 0 = none), and
takes the generalized super-twisting linear terms ``k3`` [1/s], ``k4`` [1/s^2] (default 0;
only with ``proper``).

Hot path: plain floats and tuples, no numpy, no I/O, no clock; ``dt_s`` (the sampling and
hold interval, > 0) is passed in. Measured by ``qst-mav bench controller``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from qst_mav import quat
from qst_mav.control import sta
from qst_mav.control.checks import vec3
from qst_mav.control.interface import Bool3, ControlStatus
from qst_mav.control.reference import RefSample
from qst_mav.types import Quat, Vec3

__all__ = [
    "DISCRETIZATIONS",
    "ERRORS",
    "SURFACES",
    "Bool3",
    "ControlStatus",
    "SuperTwistingController",
    "decoupling",
    "limited_terms",
    "surface_limited",
]

RAD2DEG = 180.0 / math.pi
ERRORS = ("multiplicative", "paper")
DISCRETIZATIONS = ("implicit", "explicit", "proper")
SURFACES = ("linear", "limited")
INF = math.inf
EXPLICIT_DECOUPLED = (
    "decoupled sliding needs the implicit or proper discretization: the explicit step's "
    "chattering rectifies through a' x s into a bias"
)
ETA_MIN = 0.5  # decoupled sliding: the floor on eta (module docstring)
_ZERO3: Vec3 = (0.0, 0.0, 0.0)
# (s0, s1, s2, a_ff x, y, z): the sliding variable (eq 17) and the feed-forward (eq 23)
Terms = tuple[float, float, float, float, float, float]


def _angle_deg(q: Quat, q_d: Quat) -> float:
    d = abs(q[0] * q_d[0] + q[1] * q_d[1] + q[2] * q_d[2] + q[3] * q_d[3])
    return 2.0 * math.acos(d if d < 1.0 else 1.0) * RAD2DEG


def multiplicative_terms(q: Quat, w: Vec3, ref: RefSample, lam: Vec3) -> Terms:
    """s (eq 17) and a_ff on the shortest-path error quaternion (module docstring); q unit."""
    qw, qx, qy, qz = q
    wx, wy, wz = w
    dw, dx, dy, dz = ref.q_d
    odx, ody, odz = ref.omega_d_rad_s
    adx, ady, adz = ref.omegadot_d_rad_s2
    lx, ly, lz = lam
    # q_e = conj(q_d) * q = (eta, ex, ey, ez), shortest path (eta >= 0).
    eta = dw * qw + dx * qx + dy * qy + dz * qz
    ex = dw * qx - dx * qw - dy * qz + dz * qy
    ey = dw * qy + dx * qz - dy * qw - dz * qx
    ez = dw * qz - dx * qy + dy * qx - dz * qw
    if eta < 0.0:
        eta, ex, ey, ez = -eta, -ex, -ey, -ez
    # R(q_e)^T v = conj(q_e) v q_e: desired-frame vectors in the body frame.
    rx, ry, rz = _rotate_inv(eta, ex, ey, ez, odx, ody, odz)
    bx, by, bz = _rotate_inv(eta, ex, ey, ez, adx, ady, adz)
    # e_w = omega - R^T omega_d
    vx, vy, vz = wx - rx, wy - ry, wz - rz
    # e_q' = 1/2 (eta I + [eps x]) e_w
    tx = eta * vx + (ey * vz - ez * vy)
    ty = eta * vy + (ez * vx - ex * vz)
    tz = eta * vz + (ex * vy - ey * vx)
    # a_ff = R^T omegadot_d - omega x (R^T omega_d) - 1/2 Lambda T(q_e) e_w
    return (
        vx + lx * ex,
        vy + ly * ey,
        vz + lz * ez,
        bx - (wy * rz - wz * ry) - 0.5 * lx * tx,
        by - (wz * rx - wx * rz) - 0.5 * ly * ty,
        bz - (wx * ry - wy * rx) - 0.5 * lz * tz,
    )


def surface_limited(e: float, lam: float, d: float) -> tuple[float, float]:
    """``(phi(e), phi'(e))`` of the limited surface (module docstring), d = D > 0."""
    a = e if e >= 0.0 else -e
    e_lin = 2.0 * d / (lam * lam)
    if a <= e_lin:
        return lam * e, lam
    r = math.sqrt(4.0 * d * (a - 0.5 * e_lin))
    return (r if e >= 0.0 else -r), 2.0 * d / r


def limited_terms(q: Quat, w: Vec3, ref: RefSample, lam: Vec3, dlim: Vec3) -> Terms:
    """:func:`multiplicative_terms` on the limited surface: ``s = e_w + phi(e_q)``, the
    feed-forward with ``phi'(e_q) e_q'`` (module docstring, "Surface"); q unit."""
    # lambda 0: s = e_w and a_ff without the surface's term (exact: x + 0 e = x); the default
    # linear path stays one inline function (a shared helper cost it ~1 us per cycle)
    vx, vy, vz, fx, fy, fz = multiplicative_terms(q, w, ref, _ZERO3)
    eta, ex, ey, ez = quat.error(q, ref.q_d)
    tx = eta * vx + (ey * vz - ez * vy)
    ty = eta * vy + (ez * vx - ex * vz)
    tz = eta * vz + (ex * vy - ey * vx)
    px, gx = surface_limited(ex, lam[0], dlim[0])
    py, gy = surface_limited(ey, lam[1], dlim[1])
    pz, gz = surface_limited(ez, lam[2], dlim[2])
    return (vx + px, vy + py, vz + pz, fx - 0.5 * gx * tx, fy - 0.5 * gy * ty, fz - 0.5 * gz * tz)


def paper_terms(q: Quat, w: Vec3, ref: RefSample, lam: Vec3) -> Terms:
    """s (eq 17) and a_ff (eq 23) with eq 18-19 as printed, vector parts; no sign fix (see the
    module docstring); q unit."""
    qw, qx, qy, qz = q
    wx, wy, wz = w
    dw, dx, dy, dz = ref.q_d
    odx, ody, odz = ref.omega_d_rad_s
    adx, ady, adz = ref.omegadot_d_rad_s2
    lx, ly, lz = lam
    # vec(S(Q) omega) = q0 omega + q x omega; vec(qdot_d) = 1/2 (q_d0 w_d + q_d x w_d)
    sx = qw * wx + (qy * wz - qz * wy)
    sy = qw * wy + (qz * wx - qx * wz)
    sz = qw * wz + (qx * wy - qy * wx)
    px = 0.5 * (dw * odx + (dy * odz - dz * ody))
    py = 0.5 * (dw * ody + (dz * odx - dx * odz))
    pz = 0.5 * (dw * odz + (dx * ody - dy * odx))
    # eq 17 with e_q = vec(q) - vec(q_d), e_w = omega - omega_d; eq 23:
    # omegadot_d - 1/2 lambda S(Q) omega + lambda qdot_d
    return (
        wx - odx + lx * (qx - dx),
        wy - ody + ly * (qy - dy),
        wz - odz + lz * (qz - dz),
        adx - 0.5 * lx * sx + lx * px,
        ady - 0.5 * ly * sy + ly * py,
        adz - 0.5 * lz * sz + lz * pz,
    )


class SuperTwistingController:
    """Quaternion super-twisting attitude control (module docstring): torque in N m, body FRD.

    ``update(q, omega_rad_s, ref, dt_s)`` returns ``(tau_nm, ControlStatus)``; ``reset()``
    clears the integral terms. ``q`` is normalized here; a non-finite input or ``dt_s <= 0``
    raises ValueError. Built from a configuration by
    :func:`qst_mav.control.factory.controller_from_config`.
    """

    def __init__(
        self,
        inertia_kg_m2: Sequence[float],
        lambda_: Sequence[float],
        k1: Sequence[float],
        k2: Sequence[float],
        torque_limit_nm: Sequence[float] | None = None,
        *,
        error: str = "multiplicative",
        discretization: str = "implicit",
        anti_windup: bool = True,
        k3: Sequence[float] = (0.0, 0.0, 0.0),
        k4: Sequence[float] = (0.0, 0.0, 0.0),
        actuator_time_constant_s: float = 0.0,
        perturbation_filter_s: float = 0.0,
        surface: str = "linear",
        surface_accel_fraction: float = 0.5,
        decoupled: bool = False,
    ) -> None:
        if error not in ERRORS:
            raise ValueError(f"error formulation {error!r} is not one of {', '.join(ERRORS)}")
        if discretization not in DISCRETIZATIONS:
            raise ValueError(
                f"discretization {discretization!r} is not one of {', '.join(DISCRETIZATIONS)}"
            )
        self.inertia = vec3(inertia_kg_m2, "inertia_kg_m2", positive=True)
        self.lam = vec3(lambda_, "lambda", positive=True)
        self.k1 = vec3(k1, "k1", positive=True)
        self.k2 = vec3(k2, "k2", positive=True)
        self._set_proper_terms(discretization, k3, k4, actuator_time_constant_s,
                               perturbation_filter_s)  # fmt: skip
        lim = (math.inf,) * 3 if torque_limit_nm is None else torque_limit_nm
        self.torque_limit_nm = vec3(lim, "torque_limit_nm", positive=True)
        self.error = error
        self.discretization = discretization
        self.anti_windup = anti_windup
        self._step = sta.implicit_step if discretization == "implicit" else sta.explicit_step
        self._terms = multiplicative_terms if error == "multiplicative" else paper_terms
        self._set_surface(surface, surface_accel_fraction)
        if decoupled and error != "multiplicative":
            raise ValueError("decoupled sliding needs the multiplicative error")
        if decoupled and discretization == "explicit":
            raise ValueError(EXPLICIT_DECOUPLED)
        self.decoupled = decoupled
        self._proper = discretization == "proper"
        self._corrective = (
            self._corrective_proper if discretization == "proper" else self._corrective_classic
        )
        self.nu_max = tuple(t / j for t, j in zip(self.torque_limit_nm, self.inertia, strict=True))
        self.reset()

    def _set_proper_terms(
        self, disc: str, k3: Sequence[float], k4: Sequence[float], t_m: float, t_p: float
    ) -> None:
        # generalized super-twisting linear terms (sta, eq P1-P5), proper discretization only
        self.k3 = vec3(k3, "k3")
        self.k4 = vec3(k4, "k4")
        if not all(x >= 0.0 for x in self.k3 + self.k4):
            raise ValueError(f"k3 and k4 must be >= 0, got {k3!r}, {k4!r}")
        if disc != "proper" and any(self.k3 + self.k4):
            raise ValueError("k3 and k4 are only implemented in the proper discretization")
        for name, v in (("actuator_time_constant_s", t_m), ("perturbation_filter_s", t_p)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        self.actuator_time_constant_s = t_m
        self.perturbation_filter_s = t_p
        self._alpha_h = (-1.0, 1.0)  # (h, alpha of eq P3f at h), cached

    def _set_surface(self, surface: str, fraction: float) -> None:
        if surface not in SURFACES:
            raise ValueError(f"surface {surface!r} is not one of {', '.join(SURFACES)}")
        self.surface = surface
        if surface == "linear":
            return
        if self.error != "multiplicative":
            raise ValueError('surface "limited" needs the multiplicative error')
        if not (0.0 < fraction <= 1.0) or not all(map(math.isfinite, self.torque_limit_nm)):
            raise ValueError(
                f'surface "limited" needs torque limits and 0 < surface_accel_fraction <= 1, '
                f"got {fraction!r}"
            )
        (tx, ty, tz), (jx, jy, jz) = self.torque_limit_nm, self.inertia
        dlim = (fraction * tx / jx, fraction * ty / jy, fraction * tz / jz)
        self.surface_decel_rad_s2 = dlim

        def terms(q: Quat, w: Vec3, ref: RefSample, lam: Vec3) -> Terms:
            return limited_terms(q, w, ref, lam, dlim)

        self._terms = terms

    def reset(self) -> None:
        """Clear the integral terms (eq 24's integral starts again from 0) and, for the proper
        discretization, the perturbation estimate's memory."""
        self._nu = [0.0, 0.0, 0.0]
        # proper: the last step's s and z, the actuator lag's state, p^ (sta, eq P3-P3f)
        self._s_prev: list[float] | None = None
        self._z_prev = [0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]
        self._p = [0.0, 0.0, 0.0]

    @property
    def integral(self) -> Vec3:
        return (self._nu[0], self._nu[1], self._nu[2])

    def _corrective_classic(
        self, s0: float, s1: float, s2: float, h: float, b: tuple[float, ...]
    ) -> tuple[float, float, float, bool, bool, bool]:
        """The explicit or implicit step per axis (:mod:`qst_mav.control.sta`), z within the
        bounds ``b = (lo0, hi0, lo1, hi1, lo2, hi2)``."""
        nu, k1, k2, aw, nm, st = (
            self._nu,
            self.k1,
            self.k2,
            self.anti_windup,
            self.nu_max,
            self._step,
        )
        z0, nu[0], sat0 = st(s0, nu[0], k1[0], k2[0], h, b[0], b[1], aw, nm[0])
        z1, nu[1], sat1 = st(s1, nu[1], k1[1], k2[1], h, b[2], b[3], aw, nm[1])
        z2, nu[2], sat2 = st(s2, nu[2], k1[2], k2[2], h, b[4], b[5], aw, nm[2])
        return z0, z1, z2, sat0, sat1, sat2

    def _perturbation(self, s0: float, s1: float, s2: float, h: float) -> list[float]:
        """p^ per axis: (P3') through the actuator lag, low-passed by (P3f)."""
        sp = self._s_prev if self._s_prev is not None else (s0, s1, s2)
        zp, a, p, tm = self._z_prev, self._a, self._p, self.actuator_time_constant_s
        if self._alpha_h[0] != h:
            t_p = self.perturbation_filter_s
            self._alpha_h = (h, 1.0 if t_p <= 0.0 else -math.expm1(-h / t_p))
        al = self._alpha_h[1]
        m0, a[0] = sta.lag(a[0], zp[0], h, tm)
        m1, a[1] = sta.lag(a[1], zp[1], h, tm)
        m2, a[2] = sta.lag(a[2], zp[2], h, tm)
        if al == 1.0:  # no filter: (P3') exactly
            p[0], p[1], p[2] = (s0 - sp[0]) / h - m0, (s1 - sp[1]) / h - m1, (s2 - sp[2]) / h - m2
        else:
            p[0] += al * ((s0 - sp[0]) / h - m0 - p[0])
            p[1] += al * ((s1 - sp[1]) / h - m1 - p[1])
            p[2] += al * ((s2 - sp[2]) / h - m2 - p[2])
        return p

    def _corrective_proper(
        self, s0: float, s1: float, s2: float, h: float, b: tuple[float, ...]
    ) -> tuple[float, float, float, bool, bool, bool]:
        """The proper step per axis (:mod:`qst_mav.control.sta`, eq P3-P5, C)."""
        p = self._perturbation(s0, s1, s2, h)
        nu, k1, k2, aw, nm = self._nu, self.k1, self.k2, self.anti_windup, self.nu_max
        ps, k3, k4 = sta.proper_step_p, self.k3, self.k4
        z0, nu[0], sat0 = ps(s0, nu[0], p[0], k1[0], k2[0], h, b[0], b[1], aw, nm[0], k3[0], k4[0])
        z1, nu[1], sat1 = ps(s1, nu[1], p[1], k1[1], k2[1], h, b[2], b[3], aw, nm[1], k3[1], k4[1])
        z2, nu[2], sat2 = ps(s2, nu[2], p[2], k1[2], k2[2], h, b[4], b[5], aw, nm[2], k3[2], k4[2])
        self._s_prev = [s0, s1, s2]
        self._z_prev = [z0, z1, z2]
        return z0, z1, z2, sat0, sat1, sat2

    def _sigma_step(
        self, i: int, g: float, h: float, lo: float, hi: float, p: float
    ) -> tuple[float, float, bool]:
        """One axis of the discretization's step on sigma_i = g, z within [lo, hi]; pure (the
        integral's next value is returned, not stored)."""
        k1, k2, aw, nm = self.k1[i], self.k2[i], self.anti_windup, self.nu_max[i]
        if self._proper:
            return sta.proper_step_p(g, self._nu[i], p, k1, k2, h, lo, hi, aw, nm,
                                     self.k3[i], self.k4[i])  # fmt: skip
        return self._step(g, self._nu[i], k1, k2, h, lo, hi, aw, nm)

    def _decoupled(
        self, q: Quat, w: Vec3, ref: RefSample, s: Vec3, h: float, b: tuple[float, ...]
    ) -> tuple[Vec3, Vec3, Bool3]:
        """The corrective step on sigma = M s (module docstring, "Decoupled sliding"): returns
        (sigma, z in s coordinates within the bounds b, the axes at their limits)."""
        a, m = decoupling(q, w, ref, s)
        g = _m_times(a, s)
        proper = self._proper
        p = self._perturbation(g[0], g[1], g[2], h) if proper else _ZERO3
        # unconstrained, then mapped back and clipped in the actuators' coordinates
        step = self._sigma_step
        steps = (
            step(0, g[0], h, -INF, INF, p[0]),
            step(1, g[1], h, -INF, INF, p[1]),
            step(2, g[2], h, -INF, INF, p[2]),
        )
        z: Vec3 = (steps[0][0], steps[1][0], steps[2][0])
        u, sat = _to_axes(z, a, m, b)
        if sat[0] or sat[1] or sat[2]:
            # an axis at its limit gets the sigma-rate it is given, and its step is held to it
            # (the conditioned update (C) / the anti-windup); the others get what they asked for
            za = _m_times(a, u, m)
            z = (za[0] if sat[0] else z[0], za[1] if sat[1] else z[1], za[2] if sat[2] else z[2])
            steps = (
                step(0, g[0], h, z[0], z[0], p[0]) if sat[0] else steps[0],
                step(1, g[1], h, z[1], z[1], p[1]) if sat[1] else steps[1],
                step(2, g[2], h, z[2], z[2], p[2]) if sat[2] else steps[2],
            )
        nu = self._nu
        nu[0], nu[1], nu[2] = steps[0][1], steps[1][1], steps[2][1]
        if proper:
            self._s_prev = [g[0], g[1], g[2]]
            self._z_prev = [z[0], z[1], z[2]]
        return g, u, sat

    def update(
        self, q: Quat, omega_rad_s: Vec3, ref: RefSample, dt_s: float
    ) -> tuple[Vec3, ControlStatus]:
        if not dt_s > 0.0 or dt_s == math.inf:
            raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
        wx, wy, wz = omega_rad_s
        if not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wz)):
            raise ValueError(f"omega_rad_s {omega_rad_s!r} has a NaN or infinite component")
        n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
        if not (n2 > 1e-24 and n2 != math.inf):
            raise ValueError(f"quaternion {q!r} is zero, NaN or infinite")
        inv_n = 1.0 / math.sqrt(n2)
        qn = (q[0] * inv_n, q[1] * inv_n, q[2] * inv_n, q[3] * inv_n)
        s0, s1, s2, ax, ay, az = self._terms(qn, omega_rad_s, ref, self.lam)
        jx, jy, jz = self.inertia
        # Gyroscopic feed-forward [omega x] J omega (eq 23), then the z-independent torque f.
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        fx = (wy * hz - wz * hy) + jx * ax
        fy = (wz * hx - wx * hz) + jy * ay
        fz = (wx * hy - wy * hx) + jz * az
        tlx, tly, tlz = self.torque_limit_nm
        # z limited to what the torque limits leave after the feed-forward f
        bounds = ((-tlx - fx) / jx, (tlx - fx) / jx, (-tly - fy) / jy, (tly - fy) / jy,
                  (-tlz - fz) / jz, (tlz - fz) / jz)  # fmt: skip
        if self.decoupled:
            (s0, s1, s2), (z0, z1, z2), (sat0, sat1, sat2) = self._decoupled(
                qn, omega_rad_s, ref, (s0, s1, s2), dt_s, bounds
            )
        else:
            z0, z1, z2, sat0, sat1, sat2 = self._corrective(s0, s1, s2, dt_s, bounds)
        nu = self._nu
        tau = (
            _clip(fx + jx * z0, tlx),
            _clip(fy + jy * z1, tly),
            _clip(fz + jz * z2, tlz),
        )
        status = ControlStatus(
            (s0, s1, s2),
            (nu[0], nu[1], nu[2]),
            (z0, z1, z2),
            (sat0, sat1, sat2),
            _angle_deg(qn, ref.q_d),
        )
        return tau, status


def decoupling(q: Quat, w: Vec3, ref: RefSample, s: Vec3) -> tuple[Vec3, Vec3]:
    """``(a, a' x s)`` of the decoupled sliding variable sigma = s + a x s, a = e_q / eta
    (module docstring), eta floored at ETA_MIN; q unit."""
    eta, ex, ey, ez = quat.error(q, ref.q_d)
    od = ref.omega_d_rad_s
    rx, ry, rz = _rotate_inv(eta, ex, ey, ez, od[0], od[1], od[2])
    vx, vy, vz = w[0] - rx, w[1] - ry, w[2] - rz  # e_w
    # e_q' = 1/2 (eta e_w + e_q x e_w), eta' = -1/2 e_q . e_w
    dx = 0.5 * (eta * vx + (ey * vz - ez * vy))
    dy = 0.5 * (eta * vy + (ez * vx - ex * vz))
    dz = 0.5 * (eta * vz + (ex * vy - ey * vx))
    if eta >= ETA_MIN:
        k, c = 1.0 / eta, 0.5 * (ex * vx + ey * vy + ez * vz) / (eta * eta)
    else:  # a = e_q / ETA_MIN, so a' = e_q' / ETA_MIN
        k, c = 1.0 / ETA_MIN, 0.0
    ax, ay, az = ex * k, ey * k, ez * k
    # a' = e_q' / eta - e_q eta' / eta^2
    px, py, pz = dx * k + ex * c, dy * k + ey * c, dz * k + ez * c
    s0, s1, s2 = s
    return (ax, ay, az), (py * s2 - pz * s1, pz * s0 - px * s2, px * s1 - py * s0)


def _m_times(a: Vec3, x: Vec3, c: Vec3 = _ZERO3) -> Vec3:
    """``M x + c = x + a x x + c``, M = I + [a x]."""
    return (
        x[0] + (a[1] * x[2] - a[2] * x[1]) + c[0],
        x[1] + (a[2] * x[0] - a[0] * x[2]) + c[1],
        x[2] + (a[0] * x[1] - a[1] * x[0]) + c[2],
    )


def _to_axes(z: Vec3, a: Vec3, m: Vec3, b: tuple[float, ...]) -> tuple[Vec3, Bool3]:
    """The accelerations u within the bounds b that deliver the sigma-rates z (``M u + m =
    z``) on every axis whose u is inside its bounds; returns (u, the axes at a bound). An axis
    past a bound is held there and the others solved again with it (at most three rounds), so
    an axis at its limit does not take another's sigma-rate with it."""
    r0, r1, r2 = z[0] - m[0], z[1] - m[1], z[2] - m[2]
    ax, ay, az = a
    ar = ax * r0 + ay * r1 + az * r2
    inv = 1.0 / (1.0 + ax * ax + ay * ay + az * az)
    u0 = (r0 - (ay * r2 - az * r1) + ax * ar) * inv
    u1 = (r1 - (az * r0 - ax * r2) + ay * ar) * inv
    u2 = (r2 - (ax * r1 - ay * r0) + az * ar) * inv
    if b[0] <= u0 <= b[1] and b[2] <= u1 <= b[3] and b[4] <= u2 <= b[5]:
        return (u0, u1, u2), (False, False, False)
    r = (r0, r1, r2)
    mm = ((1.0, -az, ay), (az, 1.0, -ax), (-ay, ax, 1.0))  # M = I + [a x]
    u = [u0, u1, u2]
    held = [False, False, False]
    for _ in range(3):
        over = [i for i in range(3) if not held[i] and not b[2 * i] <= u[i] <= b[2 * i + 1]]
        if not over:
            break
        for i in over:
            held[i], u[i] = True, _box(u[i], b[2 * i], b[2 * i + 1])
        _solve_free(mm, r, u, held)
    return (u[0], u[1], u[2]), (held[0], held[1], held[2])


def _solve_free(mm: tuple[Vec3, Vec3, Vec3], r: Vec3, u: list[float], held: list[bool]) -> None:
    """Rows of the free axes of ``M u = r`` solved for their u, the held u fixed (M's 1x1 and
    2x2 diagonal blocks are 1 and 1 + a_k^2 > 0: always solvable)."""
    free = [i for i in range(3) if not held[i]]
    rhs = [r[i] - sum(mm[i][k] * u[k] for k in range(3) if held[k]) for i in free]
    if len(free) == 1:
        u[free[0]] = rhs[0] / mm[free[0]][free[0]]
    elif len(free) == 2:
        i, j = free
        det = mm[i][i] * mm[j][j] - mm[i][j] * mm[j][i]
        u[i] = (rhs[0] * mm[j][j] - mm[i][j] * rhs[1]) / det
        u[j] = (mm[i][i] * rhs[1] - mm[j][i] * rhs[0]) / det


def _box(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _clip(x: float, lim: float) -> float:
    # Guards rounding only: z is already limited so that |f + J z| <= lim.
    return lim if x > lim else -lim if x < -lim else x


def _rotate_inv(w: float, x: float, y: float, z: float, vx: float, vy: float, vz: float) -> Vec3:
    """``conj(q) v q`` for the unit quaternion (w, x, y, z): v in the rotated (body) frame."""
    x, y, z = -x, -y, -z
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )
