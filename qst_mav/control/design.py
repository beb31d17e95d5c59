"""Gain design for the proper super-twisting law (``qst-mav gains CONFIG --design``).

Given a rig (inertia J, torque authority tau_max, control period h, the start attitude q0 of
``experiment.initial_attitude``), a settling time S (2 %) and a bound L on the perturbation's
slope (rad/s^3, eq 35), choose lambda, k1, k2, k3, k4 by these rules, in this order.

**lambda: from the authority and the initial error** (the surface must respect the authority
from far away). Per axis, with theta0 = 2 asin |vec(q0)_i| the axis's initial error and a =
tau_max / J its acceleration authority, the closed loop starts at rest with s0 = lambda
sin(theta0 / 2) and saturates (the conditioned step keeps it at the limit, no windup) until it
reaches s = 0. Reaching at -a from rest (small angles, e_q = theta / 2)::

    s(t) = -a t + lambda / 2 (theta0 - a t^2 / 2) = 0
    t_r = (sqrt(a^2 + lambda^2 a theta0 / 2) - a) / (lambda a / 2),   theta_r = theta0 - a t_r^2 / 2

then on s = 0 the error decays as exp(-lambda t / 2), so it is inside the band eps = 0.02
theta_tot / sqrt(3) (theta_tot the initial error angle; each axis within its share of the 2 %
band) after ``T(lambda) = t_r + (2 / lambda) ln(theta_r / eps)``. On the surface the loop asks
for a deceleration lambda / 2 |omega|, largest right after reaching: ``lambda^2 theta_r / 4``.
The surface respects the authority when that is at most ``BETA`` (90 %) of a (the rest is
left to the corrective terms and the disturbance): this bounds lambda from above,
``lambda <= lambda_auth``. The designer takes the *smallest* lambda (the least noise, the most
delay margin) with ``T(lambda) <= S`` on every axis, one lambda for the three axes (so the
error rotation keeps its axis); if even lambda_auth of some axis does not give T <= S, the
target is beyond the authority from that start and :class:`DesignError` says which axis needs
how long. For a start farther than the designed one the same surface asks for more than the
authority; the conditioned step then saturates without windup, and settles later.

**lambda on the limited surface** (``--surface-accel-fraction B``, ``controller.surface =
"limited"``, :mod:`qst_mav.control.supertwisting` "Surface"): far from the goal the surface is
the braking curve of D = B a, so it never asks for more than D and lambda_auth does not apply.
In theta = 2 e_q the loop accelerates from rest at a until the curve ``omega^2 = 2 D (theta -
theta_lin / 2)``, ``t_r = (D (2 theta0 - theta_lin) / (a (a + D)))^(1/2)``, brakes along it at
D down to ``theta_lin = 4 D / lambda^2`` and then decays as exp(-lambda t / 2)
(:func:`settling_limited`); the smallest lambda that meets S is taken as before, and a target
even lambda = LAMBDA_MAX misses is refused. The other rules are the same.

**k3, k4: the linear terms** (generalized super-twisting, Moreno and Osorio 2012) carry the
loop near s = 0, where they act as a PI on s: ``s' = -k3 s - k4 int s``. k3 = lambda on every
axis: the s-loop decays at k3, twice as fast as the error on the surface (lambda / 2), so the
two loops stay apart. k4 is the integral that absorbs a disturbance (the larger, the smaller a
pulse's peak) and costs phase: it is the *largest* k4 (up to ``(k3 / (2 ZETA_MIN))^2``) that
keeps the phase margin of the linear loop at least ``PM_MIN_DEG`` with the link's round-trip
delay tau (``link_delay_s``, default 30 ms: 15 ms each way), the motor lag T_m and the
zero-order hold h / 2 (a loop in accelerations, the same on every axis), on the lightest axis;
an axis with a larger inertia gets it scaled by ``J_min / J``, so that the integral's torque
``J k4 int s`` is the same on every axis (the rig's yaw, twice the inertia and a sixth of the
acceleration authority, gets half, and keeps more margin). An earlier rule scaled k3 by
``J_min / J`` instead: the yaw's s-loop then decayed at lambda / 2, as fast as its surface,
and on the rig model (4 seeds, the comparison's rig scenarios) the yaw set the settling time
(1.21 s at +30 % inertia, against 0.82 s with this rule; docs/COMPARISON.md).
The loop, per axis, small angles (theta'' = u, e_q = theta / 2, the eq 23 feed-forward's
-lambda/2 omega included)::

    L(p) = [(lambda/2 + k3) p + k3 lambda/2 + k4 + k4 lambda / (2 p)] / p^2
           * exp(-p (tau + h/2)) / (1 + p T_m)

(measured on the rig, 15 ms each way, lambda 9, k3 10: k4 = 400 leaves -18 deg and holds a
2.7 deg limit cycle at the limits; 200, +3 deg, 0.52 deg; 150, +11 deg, 0.34 deg; 100,
+21 deg, 0.20 deg. The nonlinear terms and the perturbation estimate are not in L; the
closed-loop runs are the check.)

**k1: against the noise, then for the delay margin.** The rate estimate's noise
(``RATE_NOISE_RAD_S`` = 0.009 rad/s RMS, measured: docs/EXPERIMENTS.md) is the floor of |s| at
rest; the k1 |s|^(1/2) term's local gain there is k1 / (2 sigma^(1/2)). k1 = 2 lambda
sigma^(1/2) makes it equal to lambda (to k3): the finite-time term adds no
more noise than the linear one. That is the cap. At rest the term is not small next to k3: its
describing function at an amplitude A of s is ``N(A) = c k1 / A^(1/2)``, with
``c = (4 / pi) int_0^(pi/2) sin^(3/2) = 1.113`` (``DF_SQRT``), a gain on s beside k3. So L(p)
at rest has k3 + N(sigma) where the design of k4 had k3, and with the cap on the rig (lambda
9.9, k1 1.88, N 22 against k3 9.9) the phase margin with 30 ms of round trip is -0.6 deg: the
15 ms delay scenario holds a small limit cycle (0.13 deg). k1 is therefore the one that
gives L(p) with k3 + N(sigma) its *largest* phase margin (a little of N adds lead through the
(lambda/2 + k3) p term, more adds crossover frequency the delay eats), when that is below the
cap: on the rig 0.52 (roll, pitch) and 0.19 (yaw, whose smaller k4 leaves more margin),
margin 15 and 27 deg. A slow design
(lambda 3.3 for 2.5 s) or a short delay keeps the cap: the rule only takes gain away where
the delay cannot carry it. (Measured before the rule, 2 seeds over every scenario,
k1 = 0.47 on all axes: 15 ms delay 0.127 -> 0.044 deg, tracking and free-body torque
variation 192 -> 103 and 144 -> 77 N m, pulses 1.79 -> 2.00 deg: docs/STA_NOISE.md, "k1".)

When no k4 keeps the margin (a long delay for a fast lambda) the target is refused
(:class:`DesignError`), and so is L > 0 when the margin rule wants no finite-time term (k1 ->
0), since eq 38-39 then ask for an unbounded k2; with L = 0, k1 is floored at ``K1_MIN``.

**k2: eq 38-39 for L**, in the exact form of :mod:`qst_mav.control.gains`, with a margin:
``k2 = K2_MARGIN (3 L + 2 L^2 / k1^2)``. With the decoupled sliding variable the output sets
(:mod:`qst_mav.control.supertwisting`), the perturbation the step sees is ``M J^-1 d``: L holds
for it near the goal (M -> I) and is up to (1 + |a|^2)^(1/2) times larger far from it (sqrt 2
at 90 deg), where the loop is still reaching.

**T_p: the perturbation estimate's low-pass** (eq P3f of :mod:`qst_mav.control.sta`),
``T_p = T_m + h / 2``: the estimate need not be faster than what the actuator can deliver
(the motor lag and the hold), and a first difference of s at 1 / h passes the rate noise three
times (gain 3 at the Nyquist frequency, 1 at DC) into the step; measured on the rig
(docs/STA_NOISE.md): roll and pitch torque variation 22 -> 13 N m over the 20 s, the same
settling, pulses and constant-disturbance error.

The design is per axis on the decoupled double integrator (the feed-forward of eq 23 cancels
the gyroscopic coupling); ``tests/test_gains_design.py`` flies the output in the closed loop
(encoders, estimator, motor lag) and checks the settling it promised.
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from qst_mav.errors import QstMavError
from qst_mav.types import Vec3

RATE_NOISE_RAD_S = 0.009  # rate estimate RMS on the rig's encoders (docs/EXPERIMENTS.md)
# describing function of |s|^(1/2) sgn(s): (4 / pi) int_0^(pi/2) sin^(3/2) t dt
DF_SQRT = 4.0 / math.pi * (math.sqrt(math.pi) / 2.0) * math.gamma(1.25) / math.gamma(1.75)
BETA = 0.9  # fraction of the authority the surface may ask for right after reaching
ZETA_MIN = 0.25  # the s-loop's least damping: k4 <= (k3 / (2 ZETA_MIN))^2
PM_MIN_DEG = 10.0  # phase margin of the linear loop kept with the design delay (15: pulses 2.1 deg)
LINK_DELAY_S = 0.030  # design round trip: 15 ms each way (the comparison's delay scenario)
K2_MARGIN = 1.25  # k2 over the eq 38-39 edge
K1_MIN = 1e-3  # k1's floor (with L = 0) where the margin rule wants no finite-time term
BAND = 0.02  # settling band, fraction of the initial error angle
LAMBDA_MAX = 1000.0  # the config's upper bound on lambda


class DesignError(QstMavError, ValueError):
    """A target the rig cannot meet (the message is one line)."""


@dataclass(frozen=True)
class Design:
    """The designed gains (per axis) and what the design predicts."""

    lambda_: Vec3
    k1: Vec3
    k2: Vec3
    k3: Vec3
    k4: Vec3
    predicted_settling_s: Vec3  # T(lambda) per axis
    lambda_auth: Vec3  # the largest lambda the authority allows per axis
    perturbation_filter_s: float = 0.0  # T_p of eq P3f: T_m + h / 2


def reaching(lam: float, a: float, theta0: float) -> tuple[float, float]:
    """(t_r, theta_r): time to reach s = 0 at full authority from rest, and the error then."""
    if theta0 <= 0.0:
        return 0.0, 0.0
    t_r = (math.sqrt(a * a + lam * lam * a * theta0 / 2.0) - a) / (lam * a / 2.0)
    return t_r, max(theta0 - a * t_r * t_r / 2.0, 0.0)


def settling(lam: float, a: float, theta0: float, eps: float) -> float:
    """T(lambda) of the module docstring: reaching, then the sliding decay into eps."""
    t_r, theta_r = reaching(lam, a, theta0)
    if theta_r <= eps:  # inside the band while still reaching
        return math.sqrt(2.0 * max(theta0 - eps, 0.0) / a)
    return t_r + (2.0 / lam) * math.log(theta_r / eps)


def settling_limited(lam: float, a: float, d: float, theta0: float, eps: float) -> float:
    """T(lambda) on the limited surface (:mod:`qst_mav.control.supertwisting`, "Surface"):
    in theta = 2 e_q, slope lambda / 2 up to theta_lin = 4 D / lambda^2, beyond it the braking
    curve omega^2 = 2 D (theta - theta_lin / 2). From rest at the authority a until the curve,
    along it at D down to theta_lin, then exp(-lambda t / 2); :func:`settling` when the loop
    reaches the surface inside the linear part."""
    th_lin = 4.0 * d / (lam * lam)
    if reaching(lam, a, theta0)[1] <= th_lin:
        return settling(lam, a, theta0, eps)
    t_r = math.sqrt(d * (2.0 * theta0 - th_lin) / (a * (a + d)))
    w_r = a * t_r
    if eps >= th_lin:  # inside the band while still on the curve
        return t_r + (w_r - math.sqrt(2.0 * d * (eps - 0.5 * th_lin))) / d
    return t_r + (w_r - 0.5 * lam * th_lin) / d + (2.0 / lam) * math.log(th_lin / eps)


def lambda_auth(a: float, theta0: float) -> float:
    """Largest lambda with lambda^2 theta_r / 4 <= BETA a (bisection; the demand grows with
    lambda)."""
    lo, hi = 1e-3, LAMBDA_MAX
    if theta0 <= 0.0 or hi * hi * reaching(hi, a, theta0)[1] / 4.0 <= BETA * a:
        return hi
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        if mid * mid * reaching(mid, a, theta0)[1] / 4.0 <= BETA * a:
            lo = mid
        else:
            hi = mid
    return lo


def _smallest_lambda(s_target: float, time: Callable[[float], float], top: float) -> float:
    """Smallest lambda in (0, top] with time(lambda) <= s_target (it decreases with lambda)."""
    lo, hi = 1e-3, top
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        if time(mid) <= s_target:
            hi = mid
        else:
            lo = mid
    return hi


def phase_margin_deg(lam: float, k3: float, k4: float, lag_s: float, delay_s: float) -> float:
    """Phase margin of L(p) (module docstring) at its gain crossover, deg (bisection on
    log omega: |L| decreases with omega here)."""

    def loop(w: float) -> complex:
        p = 1j * w
        num = (lam / 2.0 + k3) * p + k3 * lam / 2.0 + k4 + k4 * lam / (2.0 * p)
        return num / (p * p) * cmath.exp(-p * delay_s) / (1.0 + p * lag_s)

    lo, hi = 1e-3, 1e5
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        if abs(loop(mid)) > 1.0:
            lo = mid
        else:
            hi = mid
    # unwrapped: the numerator's real part is > 0, so its phase is in (-90, 90) deg
    w = hi
    num = complex(k3 * lam / 2.0 + k4, (lam / 2.0 + k3) * w - k4 * lam / (2.0 * w))
    return math.degrees(cmath.phase(num) - w * delay_s - math.atan(w * lag_s))


def largest_k4(lam: float, k3: float, lag_s: float, delay_s: float) -> float:
    """The largest k4 <= (k3 / (2 ZETA_MIN))^2 with phase margin >= PM_MIN_DEG; 0 when even
    k4 = 0 has less (the margin falls as k4 grows)."""
    top = (k3 / (2.0 * ZETA_MIN)) ** 2

    def ok(k4: float) -> bool:
        return phase_margin_deg(lam, k3, k4, lag_s, delay_s) >= PM_MIN_DEG

    if ok(top):
        return top
    if not ok(0.0):
        return 0.0
    lo, hi = 0.0, top
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def k1_for_margin(
    lam: float, k3: float, k4: float, lag_s: float, delay_s: float, top: float
) -> float:
    """The k1 in [0, top] whose describing-function gain at the noise floor,
    ``DF_SQRT k1 / RATE_NOISE_RAD_S^(1/2)``, added to k3 gives L(p) its largest phase margin
    (module docstring); ``top`` when the margin still grows there. A grid, then a golden
    section on the grid's best cell (the margin is unimodal in k1 here)."""
    per_k1 = DF_SQRT / math.sqrt(RATE_NOISE_RAD_S)

    def margin(k1: float) -> float:
        return phase_margin_deg(lam, k3 + per_k1 * k1, k4, lag_s, delay_s)

    n = 40
    grid = [top * i / n for i in range(n + 1)]
    best = max(range(n + 1), key=lambda i: margin(grid[i]))
    if best == n:
        return top
    lo, hi = grid[max(best - 1, 0)], grid[best + 1]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(40):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        lo, hi = (lo, b) if margin(a) >= margin(b) else (a, hi)
    return 0.5 * (lo + hi)


def axis_errors(q0: Sequence[float]) -> tuple[Vec3, float]:
    """Per-axis initial errors 2 asin |vec(q0)_i| (level goal, shortest path) and the total
    error angle, rad."""
    n = math.sqrt(sum(x * x for x in q0))
    w, x, y, z = (v / n for v in q0)
    th = tuple(2.0 * math.asin(min(abs(v), 1.0)) for v in (x, y, z))
    return (th[0], th[1], th[2]), 2.0 * math.acos(min(abs(w), 1.0))


def design(
    inertia: Sequence[float],
    torque_limit: Sequence[float],
    q0: Sequence[float],
    settling_s: float,
    disturbance_bound: float,
    *,
    period_s: float = 0.004,
    lag_s: float = 0.0,
    link_delay_s: float = LINK_DELAY_S,
    surface_accel_fraction: float | None = None,
) -> Design:
    """The gains of the module docstring's rules; DesignError for a target beyond reach.
    ``period_s`` the control period h, ``lag_s`` the motor time constant, ``link_delay_s``
    the round-trip delay the linear loop keeps its margin with. ``surface_accel_fraction``
    (beta) designs for the limited surface: the braking curve at D = beta a carries the
    authority, so lambda is no longer capped by lambda_auth (reported as LAMBDA_MAX), and
    T(lambda) is :func:`settling_limited`."""
    if not (math.isfinite(settling_s) and settling_s > 0.0):
        raise DesignError(f"settling time must be a positive number of seconds, {settling_s}")
    if not (math.isfinite(disturbance_bound) and disturbance_bound >= 0.0):
        raise DesignError(f"disturbance bound must be >= 0 rad/s^3, got {disturbance_bound}")
    if not (math.isfinite(link_delay_s) and 0.0 <= link_delay_s <= 1.0):
        raise DesignError(f"link delay must be within 0-1 s, got {link_delay_s}")
    theta, total = axis_errors(q0)
    if total < 1e-6:
        raise DesignError("the start attitude is the goal: nothing to settle from")
    eps = BAND * total / math.sqrt(3.0)
    acc = [t / j for t, j in zip(torque_limit, inertia, strict=True)]
    beta = surface_accel_fraction
    if beta is not None and not 0.0 < beta <= 1.0:
        raise DesignError(f"surface acceleration fraction must be within (0, 1], got {beta}")
    times = [_settle_fn(a, th, eps, beta) for a, th in zip(acc, theta, strict=True)]
    if beta is None:
        auth = [lambda_auth(a, th) for a, th in zip(acc, theta, strict=True)]
    else:
        auth = [LAMBDA_MAX] * 3
    lam = 1e-3
    for i, name in enumerate(("roll", "pitch", "yaw")):
        need = times[i](auth[i])
        if need > settling_s:
            raise DesignError(
                f"settling in {settling_s:g} s is beyond the torque authority: {name} "
                f"({torque_limit[i]:.3g} N m, {math.degrees(theta[i]):.1f} deg to go) needs at "
                f"least {need:.2f} s"
            )
        lam = max(lam, _smallest_lambda(settling_s, times[i], auth[i]))
    pred = [t(lam) for t in times]
    g = _gains(lam, inertia, disturbance_bound, lag_s, link_delay_s + period_s / 2.0)
    return g._replace(pred, auth, lag_s + period_s / 2.0)


def _settle_fn(a: float, theta0: float, eps: float, beta: float | None) -> Callable[[float], float]:
    """T(lambda) of one axis: linear surface (beta None) or limited at D = beta a."""
    if beta is None:
        return lambda lam: settling(lam, a, theta0, eps)
    return lambda lam: settling_limited(lam, a, beta * a, theta0, eps)


def _gains(
    lam: float, inertia: Sequence[float], bound: float, lag_s: float, delay_s: float
) -> _Gains:
    j_min = min(inertia)
    k3 = [lam, lam, lam]
    k4_light = largest_k4(lam, lam, lag_s, delay_s)  # the same loop on every axis (u = theta'')
    if k4_light <= 0.0:
        raise DesignError(
            f"no integral gain keeps a {PM_MIN_DEG:g} deg phase margin with "
            f"{delay_s * 1e3:.3g} ms of delay at lambda {lam:.3g}: shorten --link-delay-s or "
            "ask for a slower --settling-s"
        )
    k4 = [k4_light * j_min / j for j in inertia]
    cap = 2.0 * lam * math.sqrt(RATE_NOISE_RAD_S)
    k1 = [k1_for_margin(lam, a, b, lag_s, delay_s, cap) for a, b in zip(k3, k4, strict=True)]
    if bound > 0.0 and min(k1) < K1_MIN:
        raise DesignError(
            f"the delay margin leaves no room for the finite-time term (k1 -> 0) at lambda "
            f"{lam:.3g} with {delay_s * 1e3:.3g} ms of delay, and eq 38-39 need k1 > 0 for "
            f"L = {bound:g}: use --disturbance-bound 0 or a shorter --link-delay-s"
        )
    k1 = [max(k, K1_MIN) for k in k1]  # the config needs k1 > 0; K1_MIN is nothing beside k3
    k2 = [max(K2_MARGIN * (3.0 * bound + 2.0 * bound * bound / (k * k)), 1e-3) for k in k1]
    return _Gains(lam, _v(k1), _v(k2), _v(k3), _v(k4))


def _v(x: Sequence[float]) -> Vec3:
    return (x[0], x[1], x[2])


@dataclass(frozen=True)
class _Gains:
    lam: float
    k1: Vec3
    k2: Vec3
    k3: Vec3
    k4: Vec3

    def _replace(self, pred: Sequence[float], auth: Sequence[float], t_p: float) -> Design:
        lam = (self.lam, self.lam, self.lam)
        return Design(lam, self.k1, self.k2, self.k3, self.k4, _v(pred), _v(auth), t_p)
