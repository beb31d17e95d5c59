"""The limited sliding surface (``controller.surface = "limited"``, qst_mav/control/supertwisting.py
"Surface") and the gain designer's rule for it."""

import itertools
import math
import tomllib

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, configfile, quat
from qst_mav.control import design, design_cli
from qst_mav.control.reference import RefSample
from qst_mav.control.supertwisting import (
    SuperTwistingController,
    limited_terms,
    multiplicative_terms,
    surface_limited,
)
from qst_mav.experiments import inprocess, metrics

RIG = config.load(str(CONFIGS / "quanser_3dof_tuned.toml"))
HOLD = RefSample((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
lam_s = st.floats(0.5, 100.0)
dec_s = st.floats(0.1, 100.0)


@given(lam_s, dec_s, st.floats(-1.0, 1.0))
def test_surface_is_odd_increasing_and_never_asks_for_more_than_d(lam, d, e):
    phi, slope = surface_limited(e, lam, d)
    assert surface_limited(-e, lam, d)[0] == -phi
    assert 0.0 < slope <= lam
    assert phi * e >= 0.0 and abs(phi) <= lam * abs(e) + 1e-12
    # on s = 0 with e' = omega / 2 = -phi / 2: omega' = phi' phi / 2, at most D
    assert slope * abs(phi) / 2.0 <= d * (1.0 + 1e-12)


@given(lam_s, dec_s)
def test_surface_is_c1_where_the_braking_curve_takes_over(lam, d):
    e_lin = 2.0 * d / (lam * lam)
    h = 1e-9 * max(e_lin, 1e-6)
    lo, hi = surface_limited(e_lin - h, lam, d), surface_limited(e_lin + h, lam, d)
    assert hi[0] - lo[0] == pytest.approx(2 * h * lam, rel=1e-3, abs=1e-12)
    assert hi[1] == pytest.approx(lam, rel=1e-6) and lo[1] == lam


@given(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05),
       st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))  # fmt: skip
def test_inside_the_linear_part_it_is_eq_17_to_the_bit(x, y, z, wx, wy, wz):
    q = quat.normalize((1.0, x, y, z))
    lam = (9.0, 9.0, 9.0)
    # D so large that every |e| here is in the linear part
    assert limited_terms(q, (wx, wy, wz), HOLD, lam, (1e6, 1e6, 1e6)) == multiplicative_terms(
        q, (wx, wy, wz), HOLD, lam
    )


@pytest.mark.parametrize("angle_deg", [2.0, 30.0, 120.0])
def test_feed_forward_is_minus_the_surface_rate_on_a_free_rotation(angle_deg):
    """Hold reference, constant body rate: s' = phi'(e) e' must equal -a_ff (eq 23 with the
    limited surface), in the linear part and on the braking curve."""
    lam, dlim = (12.0, 12.0, 12.0), (3.0, 3.0, 1.5)
    w = (0.7, -0.4, 0.9)
    axis = (0.3, 0.8, -0.5)
    n = math.sqrt(sum(a * a for a in axis))
    half = math.radians(angle_deg) / 2.0
    q0 = (math.cos(half), *(math.sin(half) * a / n for a in axis))

    def at(t: float):  # q(t) = q0 * exp(w t / 2), body rate w
        return limited_terms(quat.integrate(q0, w, t), w, HOLD, lam, dlim)

    dt = 1e-6
    s_plus, s_minus, now = at(dt), at(-dt), at(0.0)
    for i in range(3):
        assert (s_plus[i] - s_minus[i]) / (2 * dt) == pytest.approx(-now[3 + i], rel=1e-5, abs=1e-7)


def test_the_controller_checks_its_surface():
    args = ((0.05, 0.05, 0.1), (9.0,) * 3, (1.0,) * 3, (1.0,) * 3)
    with pytest.raises(ValueError, match="surface"):
        SuperTwistingController(*args, (1.0,) * 3, surface="curved")
    with pytest.raises(ValueError, match="multiplicative"):
        SuperTwistingController(*args, (1.0,) * 3, error="paper", surface="limited")
    with pytest.raises(ValueError, match="torque limits"):
        SuperTwistingController(*args, None, surface="limited")
    c = SuperTwistingController(*args, (1.0, 1.0, 0.5), surface="limited")
    assert c.surface_decel_rad_s2 == (0.5 / 0.05, 0.5 / 0.05, 0.25 / 0.1)


def test_config_rejects_the_limited_surface_with_the_papers_error(tmp_path):
    raw = configfile.read_raw(CONFIGS / "quanser_3dof_tuned.toml")
    bad = configfile.edit(raw, {"controller.surface": "limited", "controller.error": "paper"})
    with pytest.raises(config.ConfigError, match=r"controller\.surface"):
        config.load_dict(bad, "x.toml")
    bad = configfile.edit(raw, {"controller.surface_accel_fraction": 1.5})
    with pytest.raises(config.ConfigError, match="surface_accel_fraction"):
        config.load_dict(bad, "x.toml")


def test_designer_meets_with_the_limited_surface_what_the_linear_one_refuses():
    lim, q0, j = RIG.torque_limits_nm(), RIG.experiment.initial_attitude, RIG.plant.inertia_kg_m2
    with pytest.raises(design.DesignError, match="beyond the torque authority"):
        design.design(j, lim, q0, 0.7, 0.0, lag_s=0.0048)
    d = design.design(j, lim, q0, 0.7, 0.0, lag_s=0.0048, surface_accel_fraction=0.5)
    assert max(d.predicted_settling_s) <= 0.7 + 1e-9
    with pytest.raises(design.DesignError, match="yaw"):
        design.design(j, lim, q0, 0.5, 0.0, surface_accel_fraction=0.5)
    with pytest.raises(design.DesignError, match="fraction"):
        design.design(j, lim, q0, 0.7, 0.0, surface_accel_fraction=0.0)


def test_settling_model_on_the_limited_surface_is_the_linear_one_near_the_goal():
    a, th, eps = 20.0, 0.05, 0.001  # the start inside the linear part: the same formula
    assert design.settling_limited(9.0, a, 0.5 * a, th, eps) == design.settling(9.0, a, th, eps)
    far = [design.settling_limited(lam, a, 0.5 * a, 0.6, eps) for lam in (5.0, 10.0, 20.0, 40.0)]
    assert all(x > y for x, y in itertools.pairwise(far))


@pytest.mark.slow
def test_limited_designed_config_settles_in_the_time_asked_for_in_the_closed_loop():
    text = design_cli.render(RIG, 0.7, 0.0, beta=0.5)
    cfg = config.load_dict(
        configfile.edit(tomllib.loads(text), {"disturbance.pulses": []}), "limited 0.7 s"
    )
    assert cfg.controller.surface == "limited"
    run = inprocess.run(
        cfg,
        reference_spec="hold",
        initial_q=cfg.experiment.initial_attitude,
        duration_s=4.0,
        seed=0,
    )
    m = metrics.compute(run.trace)
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 0.7
    assert m["final_error_deg"] < 0.05


def test_shipped_limited_config_is_the_designers_output():
    shipped = (CONFIGS / "quanser_3dof_limited.toml").read_text()
    assert shipped == design_cli.render(RIG, 0.7, 0.0, beta=0.5)
