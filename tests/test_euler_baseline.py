"""The ZYX Euler-angle super-twisting baseline: fine away from pitch = 90 deg, genuinely lost
at the paper's singular attitude (theta = phi = 90 deg, psi = 180 deg) where the quaternion
controller converges. Same rigid-body loop as tests/test_control.py, 1 kHz."""

import math

import numpy as np
import pytest
from support import CONFIGS
from test_control import PAPER_GAINS, PAPER_Q0, simulate

from qst_mav import config, quat
from qst_mav.control import EulerSuperTwistingController, SuperTwistingController
from qst_mav.control.euler_baseline import body_to_euler_rates
from qst_mav.control.reference import Hold, Sine
from qst_mav.quat import euler_rates_to_body

FREE = config.load(str(CONFIGS / "free_body.toml"))
J = FREE.plant.inertia_kg_m2
LIM = FREE.torque_limits_nm()
SINGULAR = quat.normalize((0.5, -0.5, 0.5, 0.5))  # ZYX (90, 90, 180) deg


@pytest.mark.parametrize("disc", ["implicit", "explicit"])
def test_converges_away_from_the_singularity(disc):
    c = EulerSuperTwistingController(J, **PAPER_GAINS, torque_limit_nm=LIM, discretization=disc)
    _, _, tau, sts = simulate(c, PAPER_Q0, Hold(), 8.0)
    assert sts[-1].error_deg < 0.1
    assert np.all(np.abs(tau) <= np.array(LIM) + 1e-12)


def test_tracks_a_smooth_reference_away_from_the_singularity():
    ref = Sine((0.3, 0.3, 0.5), (0.2, 0.2, 0.1))
    r0 = ref.sample(0.0)
    c = EulerSuperTwistingController(J, **PAPER_GAINS, torque_limit_nm=LIM)
    _, _, _, sts = simulate(c, r0.q_d, ref, 6.0, omega0=r0.omega_d_rad_s)
    assert max(s.error_deg for s in sts) < 0.05


def test_signs_match_the_quaternion_controller():
    for axis in range(3):
        a = [0.0, 0.0, 0.0]
        a[axis] = math.radians(5.0)
        q = quat.from_euler(*a)
        te, _ = EulerSuperTwistingController(J, **PAPER_GAINS).update(
            q, (0, 0, 0), Hold().sample(0), 1e-3
        )
        tq, _ = SuperTwistingController(J, **PAPER_GAINS).update(
            q, (0, 0, 0), Hold().sample(0), 1e-3
        )
        assert te[axis] < 0 and tq[axis] < 0


def test_euler_rate_transform_is_the_inverse_and_singular():
    roll, pitch, w = 0.4, 0.3, (0.2, -0.5, 0.7)
    back = euler_rates_to_body(roll, pitch, *body_to_euler_rates(roll, pitch, w))
    assert back == pytest.approx(w, abs=1e-12)
    # The same small yaw-axis body rate is an ever larger Euler rate as pitch -> 90 deg.
    rates = [
        abs(body_to_euler_rates(0.3, math.radians(p), (0, 0, 0.01))[2]) for p in (80, 89, 89.9)
    ]
    assert rates[0] < rates[1] < rates[2] and rates[2] > 50 * rates[0]


def test_loses_control_at_the_paper_singular_attitude():
    """Section V.D: hold theta = phi = 90 deg, psi = 180 deg from about 12 deg away. The Euler
    law's Euler rates blow up through 1/cos(pitch) and its angles jump between the two
    representations near gimbal lock: it does not converge (error still > 10 deg after 15 s)
    and its sliding variable explodes, while the quaternion law converges below 0.1 deg."""
    q0 = quat.from_euler(0.2, math.radians(80), 0.3)
    assert quat.angle_between(q0, SINGULAR) > math.radians(10)
    e = EulerSuperTwistingController(J, **PAPER_GAINS, torque_limit_nm=LIM)
    _, _, tau, sts = simulate(e, q0, Hold(SINGULAR), 15.0)
    err = np.array([s.error_deg for s in sts])
    assert err[-1] > 10.0
    assert max(max(abs(x) for x in s.s) for s in sts) > 1e6
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= np.array(LIM) + 1e-12)
    qc = SuperTwistingController(J, **PAPER_GAINS, torque_limit_nm=LIM)
    _, _, _, sts_q = simulate(qc, q0, Hold(SINGULAR), 15.0)
    assert sts_q[-1].error_deg < 0.1


@pytest.mark.parametrize(
    ("key", "value"),
    [("k3", [1.0, 1.0, 1.0]), ("k4", [0.0, 0.0, 5.0]), ("perturbation_filter_s", 0.01),
     ("decoupled", True), ("surface", "limited")],
)  # fmt: skip
def test_a_quaternion_law_term_is_refused_for_the_euler_law(key, value):
    """The Euler law reads lambda, k1, k2 only: the file's other terms are refused by name
    instead of flown without (the default rig config has all of them)."""
    from qst_mav import configfile

    raw = configfile.read_raw(CONFIGS / "quanser_3dof_tuned.toml")
    raw["controller"].update({"kind": "euler-sta", "discretization": "implicit", key: value})
    with pytest.raises(config.ConfigError, match=rf"\[controller\.{key}\] kind = \"euler-sta\""):
        config.load_dict(raw, "mine.toml")
    raw = configfile.read_raw(CONFIGS / "quanser_3dof_designed.toml")
    raw["controller"]["kind"] = "euler-sta"
    with pytest.raises(config.ConfigError, match="k3, k4, perturbation_filter_s, decoupled"):
        config.load_dict(raw, "designed.toml")
