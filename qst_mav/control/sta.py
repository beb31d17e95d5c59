"""One axis of the discrete super-twisting algorithm (eq 24): explicit, implicit and proper.

Continuous law (eq 24, with the closed loop eq 25-26 ``s' = z + p``, p the perturbation)::

    z  = -k1 |s|^(1/2) sign(s) + nu,       nu' = -k2 sign(s)

``nu`` is the integral term ``-k2 int sign(s) dt`` (rad/s^2, an angular acceleration, like z).
A step holds z for one sampling interval h (zero-order hold), so the next sliding variable is
``s+ = s + h z + h p`` (p averaged over the interval). In the states of the usual closed-loop
analysis, ``x1 = s`` and ``x2 = nu + p``::

    x1' = -k1 |x1|^(1/2) sign(x1) + x2,    x2' = -k2 sign(x1) + p'

Explicit (forward Euler, the paper's law sampled)::

    z = -k1 |s_k|^(1/2) sign(s_k) + nu_k,   nu_{k+1} = nu_k - h k2 sign(s_k)

Near s = 0 the k1 term alone maps s to ``s - h k1 |s|^(1/2) sign(s)``, which has a 2-cycle at
``|s| = (k1 h / 2)^2`` (0.01 at 1 kHz for k1 = 200): discretization chattering, with z
switching by about ``k1^2 h`` every step.

Implicit (backward Euler of the *controller*, after Acary & Brogliato 2010 and Brogliato &
Polyakov CDC 2015): evaluate the law at the predicted s+ instead of s_k, with the set-valued
sign(0) = [-1, 1], predicting ``s+ = s_k + h z`` *without* p::

    s+ = s_k + h z,  z = -k1 |s+|^(1/2) sign(s+) + nu_{k+1},  nu_{k+1} = nu_k - h k2 sign(s+)

Substituting, with ``w = s_k + h nu_k`` (where s would go with the integral term alone)::

    s+ + h k1 |s+|^(1/2) sign(s+) + h^2 k2 sign(s+) = w                        (I)

The left side is strictly increasing in s+ with a jump of 2 h^2 k2 at 0, so exactly one
solution exists, in closed form, three cases:

1. ``|w| <= h^2 k2``: s+ = 0 with sign(s+) = w / (h^2 k2) in [-1, 1]; then
   ``nu_{k+1} = nu_k - w / h = -s_k / h`` and ``z = -s_k / h`` (one-step deadbeat of the
   *predicted* s, no switching, which is why the implicit law does not chatter).
2. ``w > h^2 k2``: s+ > 0. With r = sqrt(s+): ``r^2 + h k1 r - (w - h^2 k2) = 0``, so
   ``r = 2 c / (h k1 + sqrt(h^2 k1^2 + 4 c))`` with ``c = w - h^2 k2 > 0`` (the root written
   without cancellation), ``nu_{k+1} = nu_k - h k2``, ``z = -k1 r + nu_{k+1}``.
3. ``w < -h^2 k2``: the mirror image of case 2.

As h -> 0 it gives the continuous law. It does *not* keep the continuous law's exact rejection
of a constant p: case 1 sets ``nu_{k+1} = -s_k / h`` whatever nu_k was, so the integral term
keeps no memory of the perturbation, and under a constant p the fixed point is ``nu = -p``,
``s = h p`` for any k1, k2 (measured on the rig: 0.65-0.71 deg for 0.1 N m at 250 Hz). The
``h^2 L`` accuracy of the literature belongs to the proper discretization below, not to this
step (an earlier version of this docstring claimed it here).

Proper (``proper_step``; the idea from Seeber & Andritsch, "Proper implicit discretization of
the super-twisting controller - without and with actuator saturation", Automatica 173 (2025)
112027, arXiv:2406.16094, and Andritsch et al., "Modified implicit discretization of the
super-twisting controller", arXiv:2303.15273; the equations below are *derived here*, see
"What is whose"). Backward Euler of the *closed loop* in (x1, x2), not of the controller::

    x1_{k+1} = x1_k + h (-k1 |x1_{k+1}|^(1/2) sign(x1_{k+1}) - k3 x1_{k+1} + x2_{k+1})   (P1)
    x2_{k+1} = x2_k - h k2 sign(x1_{k+1}) - h k4 x1_{k+1}                               (P2)

(k3, k4 the optional linear terms of the generalized super-twisting algorithm, Moreno &
Osorio, IEEE TAC 57(4) 2012: ``z = -k1 |s|^(1/2) sign(s) - k3 s + nu``, ``nu' = -k2 sign(s) -
k4 s``; 0 gives eq 24). (P1)-(P2) need ``x2_k = nu_k + p``, which the controller does not know;
today's step takes p = 0 there, which is its defect. The proper step reconstructs it from the
last measured increment (the modified sliding variable): z_{k-1} was held over the last
interval h, so ``s_k - s_{k-1} = h (z_{k-1} + p_{k-1})`` and::

    p^_k = (s_k - s_{k-1}) / h - z_{k-1},    w = s_k + h (nu_k + p^_k)                 (P3)

(p^ = 0 on the first step). Behind an actuator with a first-order lag T_m (the rig's motors,
4.8 ms against h = 4 ms) z_{k-1} is not what was delivered: (P3) would read the undelivered
part as a perturbation and the step would cancel it at once, a loop that with the paper's k1
bangs between the torque limits (docs/EXPERIMENTS.md). So z_{k-1} in (P3) is replaced by the
lag's mean output over the interval, ``a_bar = z_{k-1} + (a_{k-1} - z_{k-1}) (T_m / h)
(1 - exp(-h / T_m))``, a the lag's state (``lag``; in z units, the feed-forward's own lag
neglected)                                                                            (P3')

The first difference in (P3) passes the noise of s with gain 1 / h per sample (3 at the
Nyquist frequency against 1 at DC), and p^ must not be faster than the actuator can cancel
anyway; so the controller may low-pass it (``perturbation_filter_s`` = T_p, the designer's
T_p = T_m + h / 2), with DC gain 1 so a constant p is still reconstructed exactly::

    p~_k = p~_{k-1} + alpha (p^_k - p~_{k-1}),   alpha = 1 - exp(-h / T_p)            (P3f)

and p~ takes the place of p^ below (:func:`proper_step_p`; T_p = 0 is (P3) itself).

Substituting (P2) into (P1) with x1_{k+1} = sigma::

    (1 + h k3 + h^2 k4) sigma + h k1 |sigma|^(1/2) sign(sigma) + h^2 k2 sign(sigma) = w   (P4)

again strictly increasing with a jump 2 h^2 k2 at 0, solved in closed form by the three cases
of (I) (``_solve``, with b = 1/h + k3 + h k4, m = w / h). Then::

    nu_{k+1} = nu_k - h k2 sign(sigma) - h k4 sigma,
    z_k = -k1 |sigma|^(1/2) sign(sigma) - k3 sigma + nu_{k+1}                           (P5)

which makes the predicted ``s_k + h (z_k + p^_k)`` equal sigma: the law applied is the
super-twisting law (P5) evaluated at the prediction that includes the perturbation estimate.
Properties (each checked in tests/test_sta_proper.py):

- p = 0: p^ = 0 every step, so the step is today's implicit one and reaches s = 0 exactly in
  finitely many steps.
- constant p: in case 1 ``nu_{k+1} = -s_k / h - p^_k`` and z = nu_{k+1}; one step later p^ = p
  exactly and s = 0 from then on (the fixed point is s = 0, nu = -p, independent of k1, k2).
- |p'| <= L and k2 > L (so that case 1, once reached, persists): the prediction misses by
  ``h (p_k - p_{k-1})``, so ``|s| <= L h^2`` (the papers' worst-case bound; a causal sampled
  controller cannot do better in the worst case, since p over the next interval is known only
  to within L h from the last one).
- No discretization chattering: the same monotone closed form as (I).

Where the noise goes (measured: docs/STA_NOISE.md). The step makes the predicted s equal
sigma, so ``z = (sigma - s) / h - p^`` exactly: where sigma is pressed to 0 (case 1, and where
k1 |sigma|^(1/2) dominates b sigma) it is deadbeat, gain 1 / h on s and on its first
difference; on the rig the sign integral's switching (h k2 a step) with the motor lag and the
hold is the larger part of the torque activity at rest, even with ideal sensors. The price is
in (P3): p^ is a first difference of the measured s, so noise in s also reaches z through p^
(hence P3f). Measured on the rig model (docs/EXPERIMENTS.md, "Discretizations compared";
``qst-mav bench discretizations``), tuned gains, 0.1 N m on every axis: implicit 0.71 deg,
proper 0.07 deg (the offset gone, the rest encoder noise), torque total variation over 20 s
71-96 against 84-110 N m. Most of the noise enters through k1 |s|^(1/2) (local gain k1 / (2
|s|^(1/2)) at the noise level) and the sign integral (nu steps by h k2 whenever the noise flips
sign(s)). Since the proper step rejects a constant p whatever k1, k2 are, both can be cut and
the linear terms k3, k4 take over near s = 0; with lambda = 9, k1 = 2, k2 = 5, k3 = 10, k4 =
400 (configs/quanser_3dof_proper.toml): settling 0.95 s, 0.02 deg with or without the
disturbance, total variation 20-29 N m; without k3, k4 the same k1, k2 let a 0.3 N m pulse
push the rig 12-17 deg off (with them: under 1 deg).

Saturation. z is clipped to ``[z_lo, z_hi]``, the acceleration the torque limits leave after
the feed-forward. ``explicit_step`` and ``implicit_step``: with anti-windup the integral term is
(a) not moved further in the direction of a saturation that is active (conditional
integration), and (b) kept within ``|nu| <= nu_max``, the acceleration authority ``tau_max / J``
of the axis. Without anti-windup, nu integrates ``-k2 sign(s)`` for as long as the saturation
lasts and has to be unwound afterwards by an overshoot of the same area. In the implicit law
clipping z is the exact implicit solution of the saturated law (the unsaturated right side is
decreasing in s+, so at the clipped s+ it stays beyond the limit).

``proper_step`` with anti-windup is *conditioned* (Hanus's conditioning technique, which
Seeber & Andritsch's conditioned variant is named for; the formulas here are derived): when
(P5) exceeds a limit z_lim, the limit is applied
and the controller state is updated as if the law had been fed the realizable sliding variable
sigma_c, the one for which (P5) gives exactly z_lim::

    -k1 |sigma_c|^(1/2) sign(sigma_c) - k3 sigma_c + nu_k - h k2 sign(sigma_c) - h k4 sigma_c
        = z_lim                                                                         (C)

i.e. ``(k3 + h k4) sigma_c + k1 |sigma_c|^(1/2) sign(sigma_c) + h k2 sign(sigma_c) = nu_k -
z_lim``, the same three cases (b = k3 + h k4, m = nu_k - z_lim). So nu moves towards z_lim by
at least h k2 per step and stops on it: it does not leave the range the actuator can realize
(no windup; tests/test_sta_proper.py bounds the overshoot after a long saturation by
``(U + |p|)^2 / (2 k2) + h (U + |p|)``). (b) above applies too. p^ always uses the z actually
applied (through the lag model), so saturation does not corrupt the perturbation estimate.

What is whose. Taken from the papers (their abstracts and summaries; the full texts were not
retrievable here): that an implicit discretization "based on a modified sliding variable" with
explicit update formulas exists, that it rejects perturbations of slope L to ``|x| <= L T^2``
(Seeber & Andritsch) and ``limsup |x1| <= h^2 L`` independent of the gains (Andritsch et al.),
and that its saturated variant uses the conditioning technique. Derived here: (P1)-(P5), the
reconstruction (P3) and its motor-lag form (P3'), the closed forms, (C), and the linear
terms' place in them; the papers' own formulas may differ in form. The equation
numbers of the papers could not be checked, so none are cited for them; (P1)-(P5), (P3') and
(C) are this module's own labels.
"""

from __future__ import annotations

import math

INF = math.inf


def explicit_step(
    s: float,
    nu: float,
    k1: float,
    k2: float,
    h: float,
    z_lo: float = -INF,
    z_hi: float = INF,
    anti_windup: bool = True,
    nu_max: float = INF,
) -> tuple[float, float, bool]:
    """Forward-Euler STA step: returns (z applied, nu_{k+1}, saturated)."""
    sg = 1.0 if s > 0.0 else -1.0 if s < 0.0 else 0.0
    z = -k1 * math.sqrt(abs(s)) * sg + nu
    dnu = -h * k2 * sg
    sat = False
    if z > z_hi:
        z, sat = z_hi, True
        if anti_windup and dnu > 0.0:
            dnu = 0.0
    elif z < z_lo:
        z, sat = z_lo, True
        if anti_windup and dnu < 0.0:
            dnu = 0.0
    nu_next = nu + dnu
    if anti_windup:
        nu_next = nu_max if nu_next > nu_max else -nu_max if nu_next < -nu_max else nu_next
    return z, nu_next, sat


def implicit_step(
    s: float,
    nu: float,
    k1: float,
    k2: float,
    h: float,
    z_lo: float = -INF,
    z_hi: float = INF,
    anti_windup: bool = True,
    nu_max: float = INF,
) -> tuple[float, float, bool]:
    """Closed-form implicit STA step (three cases above): (z applied, nu_{k+1}, saturated).

    Unsaturated, (I) is (P4) with p^ = 0 and k3 = k4 = 0, so the same :func:`_solve` gives it."""
    g = h * k2
    _, root, sg = _solve(s / h + nu, 1.0 / h, k1, g)
    nu_next = nu - g * sg  # case 1: nu - (s / h + nu) = -s / h
    z = -root + nu_next
    sat = False
    if z > z_hi or z < z_lo:
        sat = True
        high = z > z_hi
        z = z_hi if high else z_lo
        # The saturated implicit solution: s+ = s + h z with z clipped; its sign decides the
        # integral's direction (sign(0) = 0 in the measure-zero case s+ = 0 exactly).
        sp = s + h * z
        if sp > 0.0:
            nu_next = nu - g
        elif sp < 0.0:
            nu_next = nu + g
        else:
            nu_next = nu
        if anti_windup and ((high and nu_next > nu) or (not high and nu_next < nu)):
            nu_next = nu
    if anti_windup:
        nu_next = nu_max if nu_next > nu_max else -nu_max if nu_next < -nu_max else nu_next
    return z, nu_next, sat


def _solve(m: float, b: float, k1: float, g: float) -> tuple[float, float, float]:
    """The one sigma with ``b sigma + k1 |sigma|^(1/2) sign(sigma) + g Sgn(sigma) = m``
    (b >= 0, k1 > 0, g > 0; Sgn set-valued at 0): returns (sigma, k1 |sigma|^(1/2) sign(sigma),
    the selection of Sgn(sigma) in [-1, 1])."""
    if m > g:
        c = m - g
        r = 2.0 * c / (k1 + math.sqrt(k1 * k1 + 4.0 * b * c))
        return r * r, k1 * r, 1.0
    if m < -g:
        c = -m - g
        r = 2.0 * c / (k1 + math.sqrt(k1 * k1 + 4.0 * b * c))
        return -r * r, -k1 * r, -1.0
    return 0.0, 0.0, m / g


def proper_step(
    s: float,
    nu: float,
    s_prev: float,
    a_prev: float,
    k1: float,
    k2: float,
    h: float,
    z_lo: float = -INF,
    z_hi: float = INF,
    anti_windup: bool = True,
    nu_max: float = INF,
    k3: float = 0.0,
    k4: float = 0.0,
) -> tuple[float, float, bool]:
    """Proper implicit STA step (P3)-(P5), conditioned (C) when saturated with anti-windup.

    ``s_prev`` is the previous step's s, ``a_prev`` the corrective acceleration delivered on
    average over the interval since (the previous step's z, or :func:`lag`'s mean behind an
    actuator lag); pass ``s_prev = s``, ``a_prev = 0`` on the first step (no perturbation
    estimate yet). Returns (z applied, nu_{k+1}, saturated)."""
    p_hat = (s - s_prev) / h - a_prev  # (P3)
    return proper_step_p(s, nu, p_hat, k1, k2, h, z_lo, z_hi, anti_windup, nu_max, k3, k4)


def proper_step_p(
    s: float,
    nu: float,
    p_hat: float,
    k1: float,
    k2: float,
    h: float,
    z_lo: float = -INF,
    z_hi: float = INF,
    anti_windup: bool = True,
    nu_max: float = INF,
    k3: float = 0.0,
    k4: float = 0.0,
) -> tuple[float, float, bool]:
    """:func:`proper_step` given the perturbation estimate ``p_hat`` itself ((P3), or its
    low-passed form (P3f)): (P4)-(P5) and (C). Returns (z applied, nu_{k+1}, saturated)."""
    g = h * k2
    sigma, root, sg = _solve(s / h + nu + p_hat, 1.0 / h + k3 + h * k4, k1, g)  # (P4)
    nu_next = nu - g * sg - h * k4 * sigma  # (P5)
    z = -root - k3 * sigma + nu_next
    sat = False
    if z > z_hi or z < z_lo:
        sat = True
        z = z_hi if z > z_hi else z_lo
        if anti_windup:  # (C): the realizable sliding variable gives exactly z
            sigma, root, sg = _solve(nu - z, k3 + h * k4, k1, g)
            nu_next = nu - g * sg - h * k4 * sigma
    if anti_windup:
        nu_next = nu_max if nu_next > nu_max else -nu_max if nu_next < -nu_max else nu_next
    return z, nu_next, sat


def lag(a: float, z: float, h: float, t_m: float) -> tuple[float, float]:
    """A first-order actuator lag (time constant ``t_m``) from ``a`` towards the held ``z`` over
    h: returns (its mean over the interval, its value at the end); (z, z) for t_m = 0. The
    a_prev of (P3') behind a lagging actuator."""
    if t_m <= 0.0:
        return z, z
    e = math.exp(-h / t_m)
    return z + (a - z) * (t_m / h) * (1.0 - e), z + (a - z) * e
