"""The quaternion super-twisting controller in closed loop with a rigid body (eq 3, 6-7).

The plant here is the test's own: ``J omegadot = tau + d - omega x J omega`` by semi-implicit
Euler and ``q <- q exp(omega h / 2)`` (quat.integrate) at 1 ms, torques held between control
updates (zero-order hold), ideal sensors.
"""

import itertools
import math

import numpy as np
import pytest
from support import CONFIGS

from qst_mav import config, configfile, quat
from qst_mav.control import ControlStatus, SuperTwistingController
from qst_mav.control.factory import controller_from_config
from qst_mav.control.reference import Hold, Sine

FREE = config.load(str(CONFIGS / "free_body.toml"))
RIG = config.load(str(CONFIGS / "quanser_3dof.toml"))
PAPER_GAINS = dict(lambda_=(2.0, 2.0, 1.5), k1=(200.0, 200.0, 150.0), k2=(40.0, 50.0, 20.0))
J_RIG = RIG.plant.inertia_kg_m2
RIG_LIMITS = RIG.torque_limits_nm()
PAPER_Q0 = quat.normalize((0.96, 0.2, 0.2, -0.1))  # the paper's stabilisation start


def simulate(
    ctrl,
    q0,
    ref,
    t_end,
    *,
    h=1e-3,
    every=1,
    omega0=(0.0, 0.0, 0.0),
    rng=None,
    blocked_until=-1.0,
    disturbance=(0.0, 0.0, 0.0),
):
    """Closed loop; returns (t, q, tau, status) per control update. ``rng`` flips the sign
    of the measured quaternion at random; before ``blocked_until`` the body is held still."""
    J = ctrl.inertia
    q, w = q0, omega0
    tau = (0.0, 0.0, 0.0)
    out_t, out_q, out_tau, out_st = [], [], [], []
    n = round(t_end / h)
    for k in range(n):
        t = k * h
        if k % every == 0:
            qm = q if rng is None or rng.random() < 0.5 else (-q[0], -q[1], -q[2], -q[3])
            tau, st = ctrl.update(qm, w, ref.sample(t), every * h)
            out_t.append(t)
            out_q.append(q)
            out_tau.append(tau)
            out_st.append(st)
        if t < blocked_until:
            continue
        g = quat.cross(w, (J[0] * w[0], J[1] * w[1], J[2] * w[2]))
        w = tuple(w[i] + h * (tau[i] + disturbance[i] - g[i]) / J[i] for i in range(3))
        q = quat.normalize(quat.integrate(q, w, h))
    return np.array(out_t), np.array(out_q), np.array(out_tau), out_st


def make(cfg=FREE, **kw):
    c = cfg.controller
    args = dict(
        inertia_kg_m2=cfg.plant.inertia_kg_m2,
        lambda_=c.lambda_,
        k1=c.k1,
        k2=c.k2,
        torque_limit_nm=cfg.torque_limits_nm(),
        error=c.error,
        discretization=c.discretization,
        anti_windup=c.anti_windup,
    )
    args.update(kw)
    return SuperTwistingController(**args)


every_disc = pytest.mark.parametrize("disc", ["implicit", "explicit", "proper"])
both_err = pytest.mark.parametrize("err", ["multiplicative", "paper"])


@every_disc
@both_err
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_positive_error_gives_negative_torque(disc, err, axis):
    ctrl = make(error=err, discretization=disc)
    angles = [0.0, 0.0, 0.0]
    angles[axis] = math.radians(5.0)
    tau, st = ctrl.update(quat.from_euler(*angles), (0.0, 0.0, 0.0), Hold().sample(0.0), 1e-3)
    assert tau[axis] < 0.0
    assert st.s[axis] > 0.0
    others = [i for i in range(3) if i != axis]
    assert all(abs(tau[i]) < 1e-9 for i in others)
    assert st.error_deg == pytest.approx(5.0)
    # Likewise a positive rate error alone.
    ctrl.reset()
    w = [0.0, 0.0, 0.0]
    w[axis] = 0.1
    tau, _ = ctrl.update(quat.IDENTITY, tuple(w), Hold().sample(0.0), 1e-3)
    assert tau[axis] < 0.0


@every_disc
def test_multiplicative_is_invariant_to_the_quaternion_sign(disc):
    a, b = make(discretization=disc), make(discretization=disc)
    ref = Sine((0.3, 0.2, 0.5), (0.2, 0.3, 0.1), base=quat.from_euler(0.1, -0.2, 2.0))
    q = quat.from_euler(1.0, -0.5, 3.0)
    for k in range(20):
        r = ref.sample(0.01 * k)
        ta, sa = a.update(q, (0.1, 0.2, -0.3), r, 0.01)
        tb, sb = b.update(tuple(-x for x in q), (0.1, 0.2, -0.3), r, 0.01)
        assert ta == pytest.approx(tb, abs=1e-12) and sa.s == pytest.approx(sb.s, abs=1e-12)


def test_paper_form_is_sign_sensitive():
    # As printed (eq 18) the additive error sees -q as a different attitude.
    ctrl = make(error="paper")
    q = quat.from_euler(0.1, 0.0, 0.0)
    _, s1 = ctrl.update(q, (0, 0, 0), Hold().sample(0), 1e-3)
    ctrl.reset()
    _, s2 = ctrl.update(tuple(-x for x in q), (0, 0, 0), Hold().sample(0), 1e-3)
    assert s1.s[0] > 0 > s2.s[0]


@every_disc
@both_err
def test_paper_experiment_a_converges(disc, err):
    # The paper's stabilisation test, Table II gains, free-body limits, 1 kHz.
    ctrl = make(error=err, discretization=disc)
    _, _, tau, sts = simulate(ctrl, PAPER_Q0, Hold(), 8.0)
    err_deg = [s.error_deg for s in sts]
    assert err_deg[-1] < 0.1
    assert np.all(np.isfinite(tau))


def _grid():
    """8 starts x 8 goals, seeded; goal j is start j turned by 179 deg about a random axis, so
    the diagonal pairs are 179 deg errors and the rest random."""
    rng = np.random.default_rng(20260313)
    starts = [quat.IDENTITY, PAPER_Q0, quat.normalize((0.5, -0.5, 0.5, 0.5))]
    while len(starts) < 8:
        starts.append(quat.normalize(tuple(rng.normal(size=4))))
    goals = []
    for s in starts:
        ax = rng.normal(size=3)
        ax *= math.radians(179.0) / np.linalg.norm(ax)
        goals.append(quat.mul(s, quat.from_rotvec(tuple(ax))))
    return starts, goals


# Gains for the grid (the paper's lambda takes 10.3 s from 179 deg to 0.1 deg on yaw alone:
# on s = 0, angle' = -lambda sin(angle/2), t = 2 ln(tan(179/4 deg) / tan(0.1/4 deg)) / lambda).
# lambda = 3 makes that 5.2 s; k1 = 30 keeps the explicit law's 2-cycle (k1 h / 2)^2 = 9e-4 at
# 500 Hz, a torque ripple of about J k1 |s|^(1/2) = 0.05 N m, far inside the 2 N m limits (the
# paper's k1 = 200 ripples 2.2 N m at 500 Hz, i.e. saturates); k2 = 20 > 3 h_max + 2 h_max^2 /
# k1^2 for h_max up to 6.6 rad/s^3 (qst-mav gains).
GRID_GAINS = dict(lambda_=(3.0, 3.0, 3.0), k1=(30.0, 30.0, 30.0), k2=(20.0, 20.0, 20.0))


@pytest.mark.slow
@every_disc
def test_grid_converges_with_random_sign_flips(disc):
    """64 start/goal pairs incl. 179 deg errors; measured q's sign flipped at random each step;
    control at 500 Hz (plant 1 kHz) to keep the test within its time budget."""
    _fly_grid(disc)


@pytest.mark.slow
@pytest.mark.parametrize("disc", ["implicit", "proper"])
def test_grid_converges_decoupled(disc):
    """The same grid with decoupled sliding (sigma = M s; eta floored near 180 deg)."""
    _fly_grid(disc, decoupled=True)


@pytest.mark.slow
def test_grid_converges_with_the_default_law():
    """The same grid flown by the default law: the rig's recommended config's [controller]
    (configs/quanser_3dof_designed.toml: proper, decoupled, k3, k4, the perturbation filter)
    on the free body (the rig's inertia, 2 N m on every axis)."""
    raw = configfile.read_raw(CONFIGS / "free_body.toml")
    raw["controller"] = configfile.read_raw(CONFIGS / "quanser_3dof_designed.toml")["controller"]
    cfg = config.load_dict(raw, "free body, the default law")
    assert cfg.controller.discretization == config.ControllerConfig.discretization == "proper"
    assert cfg.controller.decoupled and any(cfg.controller.k4)
    _fly_grid(None, factory=lambda: controller_from_config(cfg))


def _fly_grid(disc, factory=None, **kw):
    starts, goals = _grid()
    rng = np.random.default_rng(7)
    worst = 0.0
    n_179 = 0
    for q0 in starts:
        for qd in goals:
            e0 = math.degrees(quat.angle_between(q0, qd))
            n_179 += e0 > 178.9
            ctrl = factory() if factory else make(discretization=disc, **GRID_GAINS, **kw)
            t, _, tau, sts = simulate(ctrl, q0, Hold(qd), 10.0, every=2, rng=rng)
            err = np.array([s.error_deg for s in sts])
            assert np.all(np.isfinite(tau)) and np.all(np.isfinite(err))
            assert np.all(np.abs(tau) <= 2.0 + 1e-12)
            # converged by 10 s and stays: the whole last second below 0.1 deg
            tail = err[t >= 9.0]
            assert tail.max() < 0.1, (e0, tail.max())
            worst = max(worst, tail.max())
    assert n_179 >= 8


def _rig_ctrl(disc="implicit", anti_windup=True, decoupled=False):
    return SuperTwistingController(
        J_RIG,
        **PAPER_GAINS,
        torque_limit_nm=RIG_LIMITS,
        discretization=disc,
        anti_windup=anti_windup,
        decoupled=decoupled,
    )


@every_disc
@pytest.mark.parametrize("decoupled", [False, True])
def test_saturation_limits_and_anti_windup(disc, decoupled):
    """Held at 30 deg roll and 20 deg pitch for 5 s (as against the rig's stops), then let go.

    Bound: with anti-windup the overshoot past the goal stays below 1 deg on each axis and the
    integral term within tau_max / J; without it the wound-up integral (k2 x 5 s = 200 rad/s^2)
    overshoots by more than 10 deg. The same with decoupled sliding (a held axis's step is given
    the sigma-rate it gets as its limit)."""
    if decoupled and disc == "explicit":
        with pytest.raises(ValueError, match="implicit or proper"):
            _rig_ctrl(disc, True, decoupled)
        return
    q0 = quat.from_euler(math.radians(30), math.radians(20), 0.0)
    over = {}
    for aw in (True, False):
        ctrl = _rig_ctrl(disc, aw, decoupled)
        t, q, tau, sts = simulate(ctrl, q0, Hold(), 12.0, blocked_until=5.0)
        lim = np.array(RIG_LIMITS)
        assert np.all(np.abs(tau) <= lim + 1e-12)
        assert any(s.saturated[0] for s in sts)
        eul = np.array([quat.to_euler(x) for x in q])
        after = t > 5.0
        # the start is positive, so overshoot is the most negative angle after release
        over[aw] = np.degrees(-eul[after, :2].min(axis=0))
        if aw:
            nu = np.array([s.integral for s in sts])
            assert np.all(np.abs(nu) <= lim / np.array(J_RIG) + 1e-9)
            assert eul[-1, :2] == pytest.approx((0, 0), abs=math.radians(0.1))
    assert np.all(over[True] < 1.0), over
    assert np.all(over[False] > 10.0), over


def _track(disc, h, t_end=3.0):
    ref = Sine((0.3, 0.2, 0.4), (0.4, 0.3, 0.2), (0.0, 0.5, 1.0))
    r0 = ref.sample(0.0)
    ctrl = SuperTwistingController(J_RIG, **PAPER_GAINS, discretization=disc)
    t, q, tau, _ = simulate(ctrl, r0.q_d, ref, t_end, h=h, omega0=r0.omega_d_rad_s)
    return t, q, tau


def test_explicit_and_implicit_agree_as_dt_goes_to_zero():
    """Smooth tracking from on the reference: the two discretizations' attitudes and their
    torques averaged over 10 ms converge to each other as dt -> 0 (about linearly)."""
    gaps_q, gaps_tau = [], []
    for h in (2e-3, 1e-3, 5e-4, 2.5e-4):
        _, qe, te = _track("explicit", h)
        _, qi, ti = _track("implicit", h)
        ang = [quat.angle_between(tuple(a), tuple(b)) for a, b in zip(qe, qi, strict=True)]
        gaps_q.append(max(ang))
        n = round(0.01 / h)
        m = len(te) // n * n
        avg_e = te[:m].reshape(-1, n, 3).mean(axis=1)
        avg_i = ti[:m].reshape(-1, n, 3).mean(axis=1)
        gaps_tau.append(np.abs(avg_e - avg_i).max())
    assert all(b < a for a, b in itertools.pairwise(gaps_q)), gaps_q
    assert all(b < a for a, b in itertools.pairwise(gaps_tau)), gaps_tau
    assert gaps_q[-1] < gaps_q[0] / 4
    assert gaps_q[-1] < math.radians(0.01)


def total_variation(cfg_limits):
    """Steady-state sum |delta tau| (last 4 s of 12 s) of both laws at 1 kHz, Table II gains,
    rig inertia, multiplicative error, from the paper's initial attitude."""
    tv = {}
    for disc in ("explicit", "implicit"):
        ctrl = SuperTwistingController(
            J_RIG, **PAPER_GAINS, torque_limit_nm=cfg_limits, discretization=disc
        )
        t, _, tau, sts = simulate(ctrl, PAPER_Q0, Hold(), 12.0)
        tail = tau[t >= 8.0]
        tv[disc] = float(np.abs(np.diff(tail, axis=0)).sum())
        assert sts[-1].error_deg < 0.2
    return tv


@pytest.mark.parametrize("limits", [(2.0, 2.0, 2.0), RIG_LIMITS], ids=["free", "rig"])
def test_implicit_total_variation_is_10x_smaller(limits):
    tv = total_variation(limits)
    assert tv["implicit"] * 10.0 <= tv["explicit"], tv


def test_from_config_and_input_checks():
    c = controller_from_config(RIG)
    assert c.torque_limit_nm == pytest.approx((1.1225, 1.1225, 0.3456), abs=1e-3)
    assert c.discretization == "implicit" and c.error == "multiplicative"
    r = Hold().sample(0.0)
    with pytest.raises(ValueError, match="dt_s"):
        c.update(quat.IDENTITY, (0, 0, 0), r, 0.0)
    with pytest.raises(ValueError, match="omega"):
        c.update(quat.IDENTITY, (0, math.nan, 0), r, 1e-3)
    with pytest.raises(ValueError, match="quaternion"):
        c.update((0.0, 0.0, 0.0, 0.0), (0, 0, 0), r, 1e-3)
    with pytest.raises(ValueError, match="discretization"):
        SuperTwistingController(J_RIG, **PAPER_GAINS, discretization="rk4")
    _, st = c.update(quat.from_euler(0.2, 0, 0), (0, 0, 0), r, 1e-3)
    assert isinstance(st, ControlStatus) and c.integral == st.integral
    c.reset()
    assert c.integral == (0.0, 0.0, 0.0)
