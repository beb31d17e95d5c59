"""Decoupled sliding (``controller.decoupled``): sigma = (I + [e_q x] / eta) s."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, configfile, quat
from qst_mav.compare.metrics import error_rotvec
from qst_mav.control import SuperTwistingController
from qst_mav.control import supertwisting as sup
from qst_mav.control.reference import Hold, RefSample, Sine
from qst_mav.errors import QstMavError
from qst_mav.experiments import inprocess

unit = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: sum(x * x for x in v) > 1e-2
)
rate = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)
J = (0.0552, 0.0552, 0.110)


def _hold(q_d) -> RefSample:
    return Hold(tuple(q_d)).sample(0.0)


SINE = Sine((0.4, 0.3, 0.6), (0.3, 0.2, 0.1), base=quat.from_euler(0.2, -0.1, 1.0))
DT = 1e-6


def _moving(q, w, t):
    """q after +/- DT at body rate w, and the (moving) reference then."""
    return [(quat.integrate(q, w, d), SINE.sample(t + d)) for d in (DT, -DT)]


def _sigma(s, a):
    return np.array(s) + np.cross(a, s)


@settings(max_examples=200, deadline=None)
@given(unit, rate, st.floats(0.0, 10.0), st.floats(0.5, 20.0))
def test_each_axis_of_sigma_drives_only_its_own_error(q, w, t, lam):
    """e_q' = 1/2 eta sigma - 1/2 lambda eta e_q (one lambda, linear surface, eta >= ETA_MIN),
    the identity the decoupling rests on (module docstring), checked against a central
    difference of the error quaternion, the reference moving."""
    q, w, ref = quat.normalize(tuple(q)), tuple(w), SINE.sample(t)
    e = quat.error(q, ref.q_d)
    if e[0] < sup.ETA_MIN:
        return
    s = sup.multiplicative_terms(q, w, ref, (lam, lam, lam))[:3]
    a, _ = sup.decoupling(q, w, ref, s)
    (qa, ra), (qb, rb) = _moving(q, w, t)
    edot = (np.array(quat.error(qa, ra.q_d)[1:]) - np.array(quat.error(qb, rb.q_d)[1:])) / (2 * DT)
    want = 0.5 * e[0] * _sigma(s, a) - 0.5 * lam * e[0] * np.array(e[1:])
    assert edot == pytest.approx(want, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(unit, rate, rate, st.floats(0.0, 10.0))
def test_the_sigma_rate_term_is_the_derivative_of_a(q, w, s, t):
    """``a' x s`` of :func:`decoupling` against a central difference of a = e_q / eta (eta
    floored at ETA_MIN) along the motion, the reference moving."""
    q, w, ref = quat.normalize(tuple(q)), tuple(w), SINE.sample(t)

    def a_of(qq, rr):
        e = quat.error(qq, rr.q_d)
        return np.array(e[1:]) / max(e[0], sup.ETA_MIN)

    e = quat.error(q, ref.q_d)
    if abs(e[0] - sup.ETA_MIN) < 1e-3 or e[0] < 1e-2:  # the floor's kink; the 180 deg switch
        return
    (qa, ra), (qb, rb) = _moving(q, w, t)
    adot = (a_of(qa, ra) - a_of(qb, rb)) / (2 * DT)
    _, m = sup.decoupling(q, w, ref, tuple(s))
    assert np.array(m) == pytest.approx(np.cross(adot, s), abs=2e-6)


small = st.floats(-2.0, 2.0)
big = st.floats(-50.0, 50.0)


halves = st.tuples(*[st.floats(0.1, 30.0)] * 3)
mids = st.tuples(*[st.floats(-10.0, 10.0)] * 3)


@settings(max_examples=500, deadline=None)
@given(st.tuples(small, small, small), st.tuples(big, big, big), st.tuples(big, big, big),
       halves, mids)  # fmt: skip
@example((1.1459016459606026, 0.0, 0.0), (0.0, 0.0, 0.0), (1.5, 0.0, 0.0), (1.5, 1.0, 1.0),
         (0.0, 0.0, 0.0))  # a solution exactly on a bound  # fmt: skip
def test_the_axes_inside_their_limits_get_exactly_their_sigma_rates(a, z, m, half, mid):
    """``_to_axes``: u within the bounds; ``(M u + m)_i = z_i`` on every axis not held; a held
    axis sits on a bound; nothing held when the unlimited solution fits."""
    b = tuple(x for c, h in zip(mid, half, strict=True) for x in (c - h, c + h))
    u, held = sup._to_axes(z, a, m, b)
    got = np.array(u) + np.cross(a, u) + np.array(m)
    free = np.linalg.solve(np.eye(3) + np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]],
                                                 [-a[1], a[0], 0]]), np.array(z) - m)  # fmt: skip
    for i in range(3):
        lo, hi = b[2 * i], b[2 * i + 1]
        assert lo <= u[i] <= hi
        if held[i]:
            assert u[i] in (lo, hi)
        else:
            assert got[i] == pytest.approx(z[i], abs=1e-9 * (1 + abs(z[i]) + np.abs(m).max()))
    eps = 1e-9 * (1.0 + np.abs(free).max())  # a solution on a bound may round either way
    if all(b[2 * i] + eps <= free[i] <= b[2 * i + 1] - eps for i in range(3)):
        assert not any(held)


def _fly_free_body(ctrl, q0, d, t_end, h=0.004, sub=4):
    """A rigid body (ctrl.inertia) under torque + d, the command held over h, sub Euler steps
    per h; yields (tau, status, q, omega) per update."""
    j = ctrl.inertia
    q, w = q0, (0.0, 0.0, 0.0)
    ref = _hold(quat.IDENTITY)
    for _ in range(round(t_end / h)):
        tau, status = ctrl.update(q, w, ref, h)
        yield tau, status, q, w
        for _ in range(sub):
            g = quat.cross(w, (j[0] * w[0], j[1] * w[1], j[2] * w[2]))
            w = tuple(w[i] + h / sub * (tau[i] + d[i] - g[i]) / j[i] for i in range(3))
            q = quat.normalize(quat.integrate(q, w, h / sub))


LIM = (1.12, 1.12, 0.35)
GAINS = dict(k3=(9.9,) * 3, k4=(150.0,) * 3)


@pytest.mark.parametrize("disc", ["implicit", "proper"])
def test_an_axis_reported_saturated_is_at_its_limit_and_only_then(disc):
    """From 100 deg off, the rig's limits: saturated flag <=> torque at the limit, and never
    beyond it."""
    k1, k2, kw = (
        ((0.5,) * 3, (1.0,) * 3, GAINS) if disc == "proper" else ((9.0,) * 3, (40.0,) * 3, {})
    )
    ctrl = SuperTwistingController(J, (9.9,) * 3, k1, k2, LIM, discretization=disc,
                                   decoupled=True, **kw)  # fmt: skip
    n_sat = 0
    q0 = quat.from_euler(math.radians(40), math.radians(-30), math.radians(100))
    for tau, status, _, _ in _fly_free_body(ctrl, q0, (0.0, 0.0, 0.0), 3.0):
        for i in range(3):
            at = abs(tau[i]) >= LIM[i] * (1 - 1e-9)
            assert abs(tau[i]) <= LIM[i] * (1 + 1e-12)
            assert status.saturated[i] == at, (i, tau, status)
            n_sat += at
    assert n_sat > 50


def test_the_perturbation_estimate_reads_what_was_applied_while_saturated():
    """Proper step, a constant disturbance, yaw at its limit for the first half second: p^
    (P3) tracks the sigma-perturbation M J^-1 d, not the unconstrained step's z."""
    d = (0.05, -0.04, 0.03)
    ctrl = SuperTwistingController(J, (9.9,) * 3, (0.5,) * 3, (1.0,) * 3, LIM,
                                   discretization="proper", decoupled=True, **GAINS)  # fmt: skip
    q0 = quat.from_euler(math.radians(10), math.radians(-10), math.radians(60))
    checked = 0
    for k, (_, status, q, _) in enumerate(_fly_free_body(ctrl, q0, d, 0.6)):
        e = quat.error(q, quat.IDENTITY)
        a = np.array(e[1:]) / max(e[0], sup.ETA_MIN)
        want = np.array(d) / np.array(J)
        want = want + np.cross(a, want)
        if k > 10 and status.saturated[2]:
            assert np.array(ctrl._p) == pytest.approx(want, abs=0.15 * np.abs(want).max())
            checked += 1
    assert checked > 20


def test_decoupled_needs_the_multiplicative_error_and_no_explicit_step():
    with pytest.raises(ValueError, match="multiplicative"):
        SuperTwistingController(J, (1.0,) * 3, (1.0,) * 3, (1.0,) * 3, error="paper",
                                decoupled=True)  # fmt: skip
    raw = configfile.read_raw(CONFIGS / "quanser_3dof_tuned.toml")
    bad = configfile.edit(raw, {"controller.error": "paper", "controller.decoupled": True})
    with pytest.raises(QstMavError, match=r"controller\.decoupled"):
        config.load_dict(bad, "test")
    with pytest.raises(ValueError, match="implicit or proper"):
        SuperTwistingController(J, (1.0,) * 3, (1.0,) * 3, (1.0,) * 3,
                                discretization="explicit", decoupled=True)  # fmt: skip
    bad = configfile.edit(raw, {"controller.discretization": "explicit",
                                "controller.decoupled": True})  # fmt: skip
    with pytest.raises(QstMavError, match=r"controller\.decoupled.*implicit"):
        config.load_dict(bad, "test")


def _roll_past_zero_deg(decoupled: bool, lag_s: float) -> float:
    """The rig (designed gains), roll started 8.8 deg off, pitch 16 and yaw 18 deg, 2 s: how
    far roll runs past zero while yaw reaches at its limit."""
    raw = configfile.read_raw(CONFIGS / "quanser_3dof_designed.toml")
    both = {"controller.decoupled": decoupled, "disturbance.pulses": []}
    cfg = config.load_dict(configfile.edit(raw, both), "companion")
    veh = config.load_dict(configfile.edit(raw, {**both, "actuators.time_constant_s": lag_s}), "v")
    q0 = quat.from_euler(math.radians(-6.2), math.radians(-17.4), math.radians(-17.6))
    res = inprocess.run(
        cfg, reference_spec="hold", initial_q=q0, duration_s=2.0, seed=0, plant_cfg=veh
    )
    e = error_rotvec(res.trace)
    assert abs(math.degrees(e[0, 0])) > 8.0
    return math.degrees(float(np.max(-np.sign(e[0, 0]) * e[:, 0])))


@pytest.mark.parametrize("lag_s", [0.0048, 0.0192])
def test_the_roll_no_longer_runs_past_zero_while_yaw_reaches(lag_s):
    """Measured: 0.042 / 0.179 deg coupled, 0.002 / 0.012 deg decoupled (the rig's motor lag,
    and 4x it, as the comparison's motor-lag-4x)."""
    coupled, decoupled = _roll_past_zero_deg(False, lag_s), _roll_past_zero_deg(True, lag_s)
    assert coupled > 0.03
    assert decoupled < 0.25 * coupled
