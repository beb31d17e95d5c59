"""Decoupled sliding (``controller.decoupled``): sigma = (I + [e_q x] / eta) s."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, configfile, quat
from qst_mav.compare.metrics import error_rotvec
from qst_mav.control import SuperTwistingController
from qst_mav.control import supertwisting as sup
from qst_mav.control.reference import Hold, RefSample
from qst_mav.errors import QstMavError
from qst_mav.experiments import inprocess

unit = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: sum(x * x for x in v) > 1e-2
)
rate = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)
J = (0.0552, 0.0552, 0.110)


def _hold(q_d) -> RefSample:
    return Hold(tuple(q_d)).sample(0.0)


def _edot(q, w, ref):
    """e_q' from the kinematics, by a central difference of the error quaternion."""
    dt = 1e-6
    a = quat.error(quat.integrate(q, w, dt), ref.q_d)
    b = quat.error(quat.integrate(q, w, -dt), ref.q_d)
    return np.array(a[1:]) / (2 * dt) - np.array(b[1:]) / (2 * dt), quat.error(q, ref.q_d)


@settings(max_examples=200, deadline=None)
@given(unit, unit, rate, st.floats(0.5, 20.0))
def test_each_axis_of_sigma_drives_only_its_own_error(q, q_d, w, lam):
    """e_q' = 1/2 eta sigma - 1/2 lambda eta e_q (one lambda, linear surface, eta >= ETA_MIN):
    the identity the decoupling rests on (module docstring)."""
    q, ref = quat.normalize(tuple(q)), _hold(quat.normalize(tuple(q_d)))
    e = quat.error(q, ref.q_d)
    if e[0] < sup.ETA_MIN:
        return
    s0, s1, s2, *_ = sup.multiplicative_terms(q, tuple(w), ref, (lam, lam, lam))
    (ax, ay, az), _ = sup.decoupling(q, tuple(w), ref, (s0, s1, s2))
    sigma = np.array([s0 + ay * s2 - az * s1, s1 + az * s0 - ax * s2, s2 + ax * s1 - ay * s0])
    edot, e = _edot(q, tuple(w), ref)
    want = 0.5 * e[0] * sigma - 0.5 * lam * e[0] * np.array(e[1:])
    assert edot == pytest.approx(want, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(unit, unit, rate, rate)
def test_the_sigma_rate_term_is_the_derivative_of_a(q, q_d, w, s):
    """``a' x s`` of :func:`decoupling` against a central difference of a = e_q / eta (eta
    floored at ETA_MIN) along the motion."""
    q, ref = quat.normalize(tuple(q)), _hold(quat.normalize(tuple(q_d)))
    dt = 1e-6

    def a_of(qq):
        e = quat.error(qq, ref.q_d)
        return np.array(e[1:]) / max(e[0], sup.ETA_MIN)

    e = quat.error(q, ref.q_d)
    if abs(e[0] - sup.ETA_MIN) < 1e-3 or e[0] < 1e-2:  # the floor's kink; the 180 deg switch
        return
    adot = (a_of(quat.integrate(q, tuple(w), dt)) - a_of(quat.integrate(q, tuple(w), -dt))) / (
        2 * dt
    )
    _, m = sup.decoupling(q, tuple(w), ref, tuple(s))
    assert np.array(m) == pytest.approx(np.cross(adot, s), abs=2e-6)


@pytest.mark.parametrize("disc", ["implicit", "proper"])
def test_the_applied_z_is_the_sigma_step_mapped_back(disc):
    """Unsaturated, M z_s + a' x s equals the z the step computed for sigma."""
    kw = dict(k3=(9.9,) * 3, k4=(150.0,) * 3) if disc == "proper" else {}
    ctrl = SuperTwistingController(
        J, (9.9,) * 3, (0.5,) * 3, (1.0,) * 3, discretization=disc, decoupled=True, **kw
    )
    seen = []
    step = ctrl._corrective

    def spy(*args):
        out = step(*args)
        seen.append(out[:3])
        return out

    ctrl._corrective = spy
    q = quat.from_euler(0.3, -0.5, 0.8)
    ref = _hold(quat.IDENTITY)
    w = (0.2, -0.4, 0.7)
    _, status = ctrl.update(q, w, ref, 0.004)
    s = sup.multiplicative_terms(q, w, ref, ctrl.lam)[:3]
    (ax, ay, az), m = sup.decoupling(q, w, ref, s)
    u = np.array(status.z)
    mz = u + np.cross((ax, ay, az), u) + np.array(m)
    assert mz == pytest.approx(np.array(seen[-1]), rel=1e-12, abs=1e-12)
    assert status.s == pytest.approx(np.array(s) + np.cross((ax, ay, az), s), abs=1e-12)


def test_limits_hold_and_decoupled_needs_the_multiplicative_error():
    lim = (1.12, 1.12, 0.35)
    ctrl = SuperTwistingController(
        J, (9.9,) * 3, (0.5,) * 3, (1.0,) * 3, lim, discretization="proper", decoupled=True,
        k3=(9.9,) * 3, k4=(150.0,) * 3,
    )  # fmt: skip
    q = quat.from_euler(0.6, -0.6, 2.5)  # far: every axis asks for more than its limit
    for _ in range(50):
        tau, status = ctrl.update(q, (0.0, 0.0, 0.0), _hold(quat.IDENTITY), 0.004)
        assert all(abs(t) <= m + 1e-12 for t, m in zip(tau, lim, strict=True))
    assert any(status.saturated)
    with pytest.raises(ValueError, match="multiplicative"):
        SuperTwistingController(J, (1.0,) * 3, (1.0,) * 3, (1.0,) * 3, error="paper",
                                decoupled=True)  # fmt: skip
    raw = configfile.read_raw(CONFIGS / "quanser_3dof_tuned.toml")
    bad = configfile.edit(raw, {"controller.error": "paper", "controller.decoupled": True})
    with pytest.raises(QstMavError, match=r"controller\.decoupled"):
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
    """Measured: 0.042 / 0.179 deg coupled, 0.002 / 0.009 deg decoupled (the rig's motor lag,
    and 4x it, as the comparison's motor-lag-4x)."""
    coupled, decoupled = _roll_past_zero_deg(False, lag_s), _roll_past_zero_deg(True, lag_s)
    assert coupled > 0.03
    assert decoupled < 0.25 * coupled
