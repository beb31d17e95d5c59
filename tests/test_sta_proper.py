"""The proper implicit super-twisting step (qst_mav.control.sta.proper_step, eq P1-P5, C).

Scalar plant ``s' = u + p`` under zero-order hold at h = 4 ms, simulated exactly: the next
sample is ``s + h z + int p`` over the interval. Then the rig model through the daemon's
pipeline (in process, encoders only, the project's estimator).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, configfile, quat
from qst_mav.bench.discretizations import fly_hold
from qst_mav.control import SuperTwistingController, sta
from qst_mav.control.factory import controller_from_config
from qst_mav.control.gains import conditions_hold
from qst_mav.experiments import metrics

H = 0.004
INF = math.inf
# (k1, k2, k3, k4): the tuned rig file, the paper's, small, the grid test's, and the proper
# config's with its linear terms
GAINS = [
    (9.05, 40.0, 0.0, 0.0),
    (200.0, 40.0, 0.0, 0.0),
    (2.0, 5.0, 0.0, 0.0),
    (30.0, 20.0, 0.0, 0.0),
    (2.0, 5.0, 10.0, 400.0),
]


def fly(
    step: str,
    s0: float,
    p_int: Callable[[int], float],
    n: int,
    gains: tuple[float, float, float, float],
    *,
    u_max: float = INF,
    anti_windup: bool = True,
    nu0: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n steps of ``step`` on s' = u + p; ``p_int(k)`` is the integral of p over step k.
    Returns s (n + 1 samples), z and the saturation flags (n each)."""
    k1, k2, k3, k4 = gains
    s, nu, s_prev, z_prev = s0, nu0, s0, 0.0
    ss, zs, sats = [s0], [], []
    for k in range(n):
        if step == "proper":
            z, nu, sat = sta.proper_step(
                s, nu, s_prev, z_prev, k1, k2, H, -u_max, u_max, anti_windup, INF, k3, k4
            )
        else:
            z, nu, sat = sta.implicit_step(s, nu, k1, k2, H, -u_max, u_max, anti_windup)
        s_prev, z_prev = s, z
        s = s + H * z + p_int(k)
        ss.append(s)
        zs.append(z)
        sats.append(sat)
    return np.array(ss), np.array(zs), np.array(sats)


def _settled_from(ok: np.ndarray) -> int:
    """The first index from which ``ok`` holds to the end (len(ok) when the last fails)."""
    bad = np.nonzero(~ok)[0]
    return 0 if len(bad) == 0 else int(bad[-1]) + 1


def const(p: float) -> Callable[[int], float]:
    return lambda k: H * p


val = st.floats(-10.0, 10.0, allow_nan=False)


@given(
    val,
    val,
    st.floats(-1.0, 1.0),
    val,
    st.floats(0.1, 300.0),
    st.floats(0.1, 300.0),
    st.floats(0.0, 50.0),
    st.floats(0.0, 500.0),
    st.floats(1e-4, 0.02),
)
def test_proper_solves_its_implicit_equation(s, nu, ds, a_prev, k1, k2, k3, k4, h):
    """(P4)-(P5): sigma, the predicted next s with the perturbation estimate of (P3), satisfies
    z = -k1 |sigma|^1/2 sign(sigma) - k3 sigma + nu+ with nu+ = nu - h k2 Sgn(sigma) - h k4
    sigma, Sgn set-valued at 0."""
    s_prev = s - ds
    z, nu1, sat = sta.proper_step(s, nu, s_prev, a_prev, k1, k2, h, k3=k3, k4=k4)
    assert not sat
    p_hat = ds / h - a_prev
    sigma = s + h * (z + p_hat)
    scale = abs(s) + h * (abs(z) + abs(p_hat) + abs(nu)) + 1e-12
    tol = 1e-9 * scale
    sel = (nu - nu1 - h * k4 * sigma) / (h * k2)
    if abs(sigma) > tol:
        assert sel == pytest.approx(math.copysign(1.0, sigma), abs=1e-6 * (1 + scale / (h * h)))
    else:
        assert -1 - 1e-6 <= sel <= 1 + 1e-6
    zz = -k1 * math.sqrt(abs(sigma)) * math.copysign(1.0, sigma) - k3 * sigma + nu1
    assert z == pytest.approx(zz, abs=1e-6 * (1 + abs(z)) + k1 * math.sqrt(tol))


@pytest.mark.parametrize("gains", GAINS)
@settings(max_examples=30)
@given(p=st.floats(-5.0, 5.0), s0=st.floats(-1.0, 1.0))
def test_constant_perturbation_is_rejected_exactly(gains, p, s0):
    """Constant p: |s| < 1e-9 within 1500 steps (6 s) and from then on; nu ends at -p."""
    s, z, _ = fly("proper", s0, const(p), 2000, gains)
    assert _settled_from(np.abs(s) < 1e-9) <= 1500, s[-1]
    assert z[-1] == pytest.approx(-p, abs=1e-6)


def test_todays_implicit_step_holds_s_at_h_p():
    """The defect the proper step removes: the same plant under the implicit step settles at
    s = h p (0.02 rad/s for p = 5), for any gains."""
    for gains in GAINS[:4]:
        s, _, _ = fly("implicit", 0.3, const(5.0), 2000, gains)
        assert s[-1] == pytest.approx(H * 5.0, rel=1e-6)


def _piecewise_linear(slopes: list[float], p0: float, seg: int) -> Callable[[int], float]:
    """Integral over step k of a continuous p whose slope is slopes[i] on steps i*seg.."""
    knots = [p0]
    for m in slopes:
        knots.append(knots[-1] + m * seg * H)

    def p_int(k: int) -> float:
        i = min(k // seg, len(slopes) - 1)
        m = slopes[i]
        p_start = knots[i] + m * (k - i * seg) * H
        return H * p_start + 0.5 * m * H * H

    return p_int


@settings(max_examples=40)
@given(
    lip=st.floats(0.5, 20.0),
    k1=st.sampled_from([2.0, 9.05, 50.0, 200.0]),
    ratio=st.floats(1.05, 3.0),
    frac=st.floats(-1.0, 1.0),
    u=st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8),
    seg=st.integers(1, 300),
)
@example(lip=13.0, k1=2.0, ratio=1.05, frac=-1.0, u=[-1.0, 0, 0, 1.0, 0, -1.0, 0, 0], seg=201)
def test_slope_bounded_perturbation_keeps_s_within_2_l_h2(lip, k1, ratio, frac, u, seg):
    """|p'| <= L (slopes drawn in [-L, L], changing every ``seg`` steps), gains within eq
    38-39 for L (k2 = ratio (3 L + 2 L^2 / k1^2), :func:`conditions_hold`), p(0) =
    frac * k2: after 30 s, |s| <= 2 L h^2 (the papers' worst case is L h^2). The transient
    from s = 0.2, nu = 0 is long for k1 = 2 against a large k2: up to 20 s in 300 random draws
    (eq 43's bound is no help: 1e3-1e8 s); with k2 = 1.5 L, outside eq 38-39, it had not ended
    after 30 s."""
    k2 = ratio * (3.0 * lip + 2.0 * lip * lip / (k1 * k1))
    assert conditions_hold(k1, k2, lip)
    slopes = [lip * x for x in u] * 10
    p_int = _piecewise_linear(slopes, frac * k2, seg)
    s, _, _ = fly("proper", 0.2, p_int, 12500, (k1, k2, 0.0, 0.0))
    assert np.abs(s[7500:]).max() <= 2.0 * lip * H * H


def test_slope_bound_is_not_met_by_todays_implicit_step():
    p_int = _piecewise_linear([2.0] * 10, 1.0, 100)
    s, _, _ = fly("implicit", 0.2, p_int, 1000, GAINS[0])
    assert np.abs(s[500:]).min() > 100 * 2.0 * 2.0 * H * H  # s = h p, p >= 1


@pytest.mark.parametrize("gains", GAINS)
@settings(max_examples=30)
@given(s0=st.floats(-5.0, 5.0), nu0=st.floats(-5.0, 5.0))
def test_unperturbed_reaches_zero_in_finitely_many_steps(gains, s0, nu0):
    """p = 0: the proper step is today's implicit step (p^ = 0), which puts s on 0 in finitely
    many steps; here within 1000 (4 s) to the rounding of the arithmetic, and it stays."""
    k3, k4 = gains[2:]
    s, _, _ = fly("proper", s0, const(0.0), 1200, gains, nu0=nu0)
    assert _settled_from(np.abs(s) <= 1e-15 * (1 + abs(s0))) <= 1000, s[-1]
    if k3 == 0.0 and k4 == 0.0:
        si, _, _ = fly("implicit", s0, const(0.0), 1200, gains, nu0=nu0)
        assert s == pytest.approx(si, abs=1e-12 * (1 + abs(s0)))


def _tv(z: np.ndarray) -> float:
    return float(np.abs(np.diff(z)).sum())


@pytest.mark.parametrize("gains", GAINS[:4])
@pytest.mark.parametrize("p", [0.0, 2.0, -5.0])
def test_total_variation_within_2x_of_implicit(gains, p):
    """Ideal measurements, the scalar plant from s0 = 0.5 for 4 s: sum |delta z| of the proper
    step at most twice today's implicit step's."""
    _, zp, _ = fly("proper", 0.5, const(p), 1000, gains)
    _, zi, _ = fly("implicit", 0.5, const(p), 1000, gains)
    assert _tv(zp) <= 2.0 * _tv(zi) + 1e-9, (_tv(zp), _tv(zi))


def test_rig_total_variation_within_2x_of_implicit_with_ideal_sensors():
    """The quaternion controller on test_control's rigid body (rig inertia and limits, ideal
    sensors, 250 Hz control), from the paper's start for 8 s, tuned and paper gains."""
    from test_control import J_RIG, PAPER_Q0, RIG_LIMITS, simulate

    from qst_mav.control.reference import Hold

    for k1 in ((9.05, 10.11, 6.40), (200.0, 200.0, 150.0)):
        tv = {}
        for disc in ("implicit", "proper"):
            ctrl = SuperTwistingController(
                J_RIG, (2.0, 2.0, 1.5), k1, (40.0, 50.0, 20.0), RIG_LIMITS, discretization=disc
            )
            _, _, tau, sts = simulate(ctrl, PAPER_Q0, Hold(), 8.0, every=4)
            assert sts[-1].error_deg < 0.05
            tv[disc] = np.abs(np.diff(tau, axis=0)).sum(axis=0)
        assert np.all(tv["proper"] <= 2.0 * tv["implicit"]), tv


@settings(max_examples=40)
@given(
    s0=st.floats(2.0, 9.0),
    u_max=st.floats(1.0, 5.0),
    frac=st.floats(-0.5, 0.5),
    k1=st.floats(5.0, 50.0),
    k2=st.floats(2.0, 50.0),
)
def test_leaves_saturation_without_windup_overshoot(s0, u_max, frac, k1, k2):
    """From s0 >= (3 U / k1)^2 the law asks for over 3 U, and s0 >= (U + |p|) / 2 makes the
    reaching take 0.5 s or more: saturated for at least 100 steps (0.4 s), up to 18 s.
    Afterwards the overshoot past s = 0 is at most (U + |p|)^2 / (2 k2) + h (U + |p|): the
    conditioned nu stays within [-U, U], so x2 = nu + p starts no larger,
    and sign(s) moves it back by k2 per second while s has the other sign (the k1 term only
    shortens that). Without the conditioning nu winds up by k2 x the saturated time and the
    overshoot exceeds the bound (checked on one case below)."""
    p = frac * u_max
    s0 = max(s0, (3.0 * u_max / k1) ** 2, 0.5 * (u_max + abs(p)))
    s, _, sat = fly("proper", s0, const(p), 8000, (k1, k2, 0.0, 0.0), u_max=u_max)
    assert sat[:100].all()
    last_sat = int(np.nonzero(sat)[0][-1])
    x2 = u_max + abs(p)
    bound = x2 * x2 / (2.0 * k2) + H * x2
    assert -s[last_sat:].min() <= bound
    assert abs(s[-1]) < 1e-9 and not sat[-100:].any()


def test_windup_without_conditioning_overshoots_beyond_the_bound():
    gains = (5.0, 10.0, 0.0, 0.0)
    u_max, p = 2.0, 0.5
    bound = (u_max + p) ** 2 / (2 * gains[1]) + H * (u_max + p)
    s_c, _, _ = fly("proper", 5.0, const(p), 3000, gains, u_max=u_max)
    s_w, _, _ = fly("proper", 5.0, const(p), 3000, gains, u_max=u_max, anti_windup=False)
    assert -s_c.min() < 0.2 * bound
    assert -s_w.min() > 5.0 * bound


def test_lag_is_a_first_order_lag():
    mean, end = sta.lag(0.3, 2.0, 0.004, 0.0)
    assert (mean, end) == (2.0, 2.0)
    a, acc, n = 0.3, 0.0, 4000  # fine Euler over one interval of 4 ms, T = 4.8 ms
    for _ in range(n):
        acc += a / n
        a += (2.0 - a) * (0.004 / n) / 0.0048
    mean, end = sta.lag(0.3, 2.0, 0.004, 0.0048)
    assert mean == pytest.approx(acc, rel=1e-3) and end == pytest.approx(a, rel=1e-3)


def _lagged_plant(aware: bool, k1: float) -> tuple[float, int]:
    """Scalar plant behind a 4.8 ms first-order actuator lag, p = 1, |u| <= 20: returns
    (max |s| and cycles at the limit) over the last 2 s of 10 s."""
    t_m, u_max = 0.0048, 20.0
    s, nu, s_prev, z_prev, a_c, a_p = 0.5, 0.0, 0.5, 0.0, 0.0, 0.0
    tail_s, at_limit = 0.0, 0
    for k in range(2500):
        m, a_c = sta.lag(a_c, z_prev, H, t_m) if aware else (z_prev, z_prev)
        z, nu, _ = sta.proper_step(s, nu, s_prev, m, k1, 40.0, H, -u_max, u_max)
        mean, a_p = sta.lag(a_p, z, H, t_m)
        s_prev, z_prev = s, z
        s = s + H * (mean + 1.0)
        if k >= 2000:
            tail_s = max(tail_s, abs(s))
            at_limit += abs(z) >= u_max
    return tail_s, at_limit


@pytest.mark.parametrize("k1", [2.0, 9.05, 200.0])
def test_actuator_lag_in_the_estimate_keeps_the_step_quiet(k1):
    """(P3'): with the lag's mean in the estimate, s -> 0 behind the lag; with the command
    instead (P3), the paper's k1 bangs between the limits."""
    tail, at_limit = _lagged_plant(True, k1)
    assert tail < 1e-9 and at_limit == 0
    tail_raw, at_limit_raw = _lagged_plant(False, k1)
    assert tail_raw > 1e-4
    if k1 == 200.0:
        assert at_limit_raw > 100


# ---- the rig model through the daemon's pipeline -------------------------------------------


def _rig_run(name: str, changes: dict[str, object]) -> tuple[np.ndarray, dict]:
    tr = fly_hold(configfile.read_raw(CONFIGS / name), changes, 20.0, 0)
    late = tr.t_s >= tr.t_s[-1] - 5.0
    e = []
    for q, qd in zip(tr.q[late], tr.q_d[late], strict=True):
        qe = quat.mul(quat.conj(tuple(qd)), tuple(q))
        sgn = 1.0 if qe[0] >= 0 else -1.0
        e.append([2.0 * math.degrees(sgn * x) for x in qe[1:]])
    return np.array(e).mean(axis=0), metrics.compute(tr)


DIST = {"disturbance.constant_nm": [0.1, 0.1, 0.1]}


@pytest.mark.slow
def test_rig_constant_disturbance_steady_error_with_the_proper_config():
    """configs/quanser_3dof_proper.toml, 0.1 N m on every axis from the paper's start: the
    mean error over the last 2 s under 0.05 deg (the implicit step: 0.71 deg)."""
    _, m = _rig_run("quanser_3dof_proper.toml", DIST)
    assert m["final_error_deg"] < 0.05, m["final_error_deg"]
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 1.0


@pytest.mark.slow
def test_rig_constant_disturbance_no_offset_with_the_tuned_gains():
    """The tuned file's gains with discretization = "proper": the per-axis offset (mean over
    the last 5 s) within about two encoder counts (0.044 deg each), where the same file's
    implicit step holds 0.2-0.5 deg. What is left is the encoders' noise through the tuned k1
    and k2 (error angle 0.07 deg), which the proper config's gains cut (docs/EXPERIMENTS.md,
    "Discretizations compared")."""
    off_p, _ = _rig_run("quanser_3dof_tuned.toml", {**DIST, "controller.discretization": "proper"})
    off_i, _ = _rig_run("quanser_3dof_tuned.toml", DIST)
    assert np.all(np.abs(off_p) < 0.1), off_p
    assert np.all(np.abs(off_i) > 0.15), off_i


def test_k3_k4_only_with_proper():
    raw = configfile.read_raw(CONFIGS / "quanser_3dof_proper.toml")
    cfg = config.load_dict(raw)
    assert cfg.controller.discretization == "proper" and cfg.controller.k4[0] == 400.0
    c = controller_from_config(cfg)
    assert c.actuator_time_constant_s == cfg.actuators.time_constant_s > 0.0
    with pytest.raises(config.ConfigError, match=r"controller\.k3"):
        config.load_dict(configfile.edit(raw, {"controller.discretization": "implicit"}))
    with pytest.raises(ValueError, match="proper"):
        SuperTwistingController((1, 1, 1), (1, 1, 1), (1, 1, 1), (1, 1, 1), k3=(1, 0, 0))
    with pytest.raises(ValueError, match="k3 and k4"):
        SuperTwistingController(
            (1, 1, 1), (1, 1, 1), (1, 1, 1), (1, 1, 1), discretization="proper", k4=(-1, 0, 0)
        )


def test_euler_baseline_flies_the_proper_step():
    """The Euler-angle baseline takes discretization = "proper" too (no lag model, no linear
    terms) and stabilises test_control's rigid body from the paper's start."""
    from test_control import J_RIG, PAPER_Q0, RIG_LIMITS, simulate

    from qst_mav.control import EulerSuperTwistingController
    from qst_mav.control.reference import Hold

    ctrl = EulerSuperTwistingController(
        J_RIG, (2.0, 2.0, 1.5), (9.05, 10.11, 6.4), (40.0, 50.0, 20.0), RIG_LIMITS,
        discretization="proper",
    )  # fmt: skip
    _, _, tau, sts = simulate(ctrl, PAPER_Q0, Hold(), 8.0, every=4)
    assert np.all(np.isfinite(tau)) and sts[-1].error_deg < 0.05
    with pytest.raises(ValueError, match="proper"):
        EulerSuperTwistingController(J_RIG, (1, 1, 1), (1, 1, 1), (1, 1, 1), discretization="x")
