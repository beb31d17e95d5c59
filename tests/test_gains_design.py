"""The gain designer (``qst-mav gains CONFIG --design``, qst_mav/control/design.py)."""

import itertools
import math
import tomllib
from pathlib import Path

import pytest
from support import CONFIGS

from qst_mav import cli, config, configfile
from qst_mav.control import design, design_cli, gains
from qst_mav.experiments import inprocess, metrics

RIG = config.load(str(CONFIGS / "quanser_3dof_tuned.toml"))


def _designed(settling_s: float, bound: float = 1.0) -> config.Config:
    text = design_cli.render(RIG, settling_s, bound)
    raw = configfile.edit(tomllib.loads(text), {"disturbance.pulses": []})
    return config.load_dict(raw, f"designed for {settling_s} s")


@pytest.mark.slow
@pytest.mark.parametrize("settling_s", [0.95, 1.5, 2.5])
def test_designed_config_settles_in_the_time_asked_for_in_the_closed_loop(
    settling_s: float,
) -> None:
    cfg = _designed(settling_s)
    assert cfg.controller.discretization == "proper"
    run = inprocess.run(
        cfg,
        reference_spec="hold",
        initial_q=cfg.experiment.initial_attitude,
        duration_s=settling_s + 3.0,
        seed=0,
    )
    m = metrics.compute(run.trace)
    assert m["settling_time_s"] is not None
    assert m["settling_time_s"] <= settling_s
    # not trivially fast either: the smallest lambda that meets the target is taken
    assert m["settling_time_s"] >= 0.6 * settling_s
    assert m["final_error_deg"] < 0.1


def test_slower_targets_get_smaller_gains() -> None:
    fast, slow = _designed(0.95).controller, _designed(2.5).controller
    assert slow.lambda_[0] < fast.lambda_[0]
    assert slow.k3[0] < fast.k3[0]
    for c in (fast, slow):  # k1 within the noise cap (the delay may take it lower)
        cap = 2.0 * c.lambda_[0] * math.sqrt(design.RATE_NOISE_RAD_S)
        assert all(0.0 < k <= cap * (1 + 1e-3) for k in c.k1)  # (rendered to 4 digits)


def test_k1_gives_the_loop_at_the_noise_floor_its_largest_margin() -> None:
    """k1's describing-function gain at the rate noise, added to k3, maximizes the phase
    margin with the design delay; without a delay the cap (2 lambda sigma^(1/2)) stays."""
    lag, rig = RIG.actuators.time_constant_s, RIG.plant.inertia_kg_m2
    lim, q0 = RIG.torque_limits_nm(), RIG.experiment.initial_attitude
    d = design.design(rig, lim, q0, 0.86, 0.0, period_s=0.004, lag_s=lag)
    delay = design.LINK_DELAY_S + 0.002
    per_k1 = design.DF_SQRT / math.sqrt(design.RATE_NOISE_RAD_S)
    cap = 2.0 * d.lambda_[0] * math.sqrt(design.RATE_NOISE_RAD_S)

    def margin(i: int, k1: float) -> float:
        return design.phase_margin_deg(d.lambda_[i], d.k3[i] + per_k1 * k1, d.k4[i], lag, delay)

    for i in range(3):
        k1 = d.k1[i]
        assert 0.0 < k1 < 0.5 * cap  # the rig's 30 ms takes most of the cap away
        best = margin(i, k1)
        assert all(margin(i, k1 * f) <= best + 1e-6 for f in (0.5, 0.9, 0.99, 1.01, 1.1, 2.0))
        # the cap's gain at the noise floor leaves (almost) no margin: what the rule avoids
        assert margin(i, cap) < best - 5.0
    assert abs(design.DF_SQRT - 1.1128) < 1e-4
    quick = design.design(rig, lim, q0, 0.86, 0.0, period_s=0.004, lag_s=lag, link_delay_s=0.0)
    assert quick.k1 == pytest.approx((cap, cap, cap))


@pytest.mark.parametrize("bound", [0.0, 1.0, 5.0, 40.0])
def test_designed_gains_satisfy_eq_38_39_for_the_bound(bound: float) -> None:
    c = _designed(1.0, bound).controller
    for k1, k2 in zip(c.k1, c.k2, strict=True):
        assert gains.conditions_hold(k1, k2, bound)
    assert c.perturbation_bound == (bound, bound, bound)


def test_the_surface_respects_the_authority_from_the_design_start() -> None:
    d = design.design(
        RIG.plant.inertia_kg_m2, RIG.torque_limits_nm(), RIG.experiment.initial_attitude, 1.0, 1.0
    )
    theta, _ = design.axis_errors(RIG.experiment.initial_attitude)
    for i in range(3):
        a = RIG.torque_limits_nm()[i] / RIG.plant.inertia_kg_m2[i]
        _, theta_r = design.reaching(d.lambda_[i], a, theta[i])
        assert d.lambda_[i] ** 2 * theta_r / 4.0 <= design.BETA * a * (1 + 1e-9)
        assert d.lambda_[i] <= d.lambda_auth[i]


def test_k4_keeps_the_phase_margin_with_the_design_delay() -> None:
    lag = RIG.actuators.time_constant_s
    d = design.design(
        RIG.plant.inertia_kg_m2,
        RIG.torque_limits_nm(),
        RIG.experiment.initial_attitude,
        1.0,
        1.0,
        period_s=0.004,
        lag_s=lag,
    )
    delay = design.LINK_DELAY_S + 0.002
    for lam, k3, k4 in zip(d.lambda_, d.k3, d.k4, strict=True):
        assert design.phase_margin_deg(lam, k3, k4, lag, delay) >= design.PM_MIN_DEG - 1e-6
    # on the lightest axis the largest such k4: a little more loses the margin (or hits the
    # damping cap)
    lam, k3, k4 = d.lambda_[0], d.k3[0], d.k4[0]
    if k4 < (k3 / (2 * design.ZETA_MIN)) ** 2 * 0.999:
        assert design.phase_margin_deg(lam, k3, 1.05 * k4, lag, delay) < design.PM_MIN_DEG
    # no delay to keep a margin with: k4 is larger
    quick = design.design(
        RIG.plant.inertia_kg_m2,
        RIG.torque_limits_nm(),
        RIG.experiment.initial_attitude,
        1.0,
        1.0,
        period_s=0.004,
        lag_s=lag,
        link_delay_s=0.0,
    )
    assert quick.k4[0] > d.k4[0]


def test_an_impossible_target_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    cfg = str(CONFIGS / "quanser_3dof_tuned.toml")
    args = ["gains", cfg, "--design", "--disturbance-bound", "1"]
    assert cli.main([*args, "--settling-s", "0.3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "beyond the torque authority" in err
    with pytest.raises(design.DesignError, match="yaw"):
        design.design(
            RIG.plant.inertia_kg_m2, RIG.torque_limits_nm(), RIG.experiment.initial_attitude, 0.7, 1
        )
    assert cli.main([*args, "--settling-s", "1", "--link-delay-s", "-0.1"]) == 2
    assert "link delay" in capsys.readouterr().err
    assert cli.main([*args[:3], "--settling-s", "1"]) == 2  # no --disturbance-bound
    assert "needs --settling-s and --disturbance-bound" in capsys.readouterr().err


def test_a_delay_the_margin_rules_cannot_carry_is_refused(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A long design delay: no k4 keeps the margin (82 ms), or the margin rule wants k1 -> 0
    while L > 0 asks eq 38-39 for an unbounded k2 (52 ms). With L = 0 the 52 ms design is
    fine, k1 floored at K1_MIN."""
    cfg = str(CONFIGS / "quanser_3dof_tuned.toml")
    base = ["gains", cfg, "--design", "--settling-s", "0.86"]
    assert cli.main([*base, "--disturbance-bound", "0", "--link-delay-s", "0.08"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no integral gain keeps" in err
    assert cli.main([*base, "--disturbance-bound", "0.5", "--link-delay-s", "0.05"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "k1 -> 0" in err and "--disturbance-bound 0" in err
    d = design.design(
        RIG.plant.inertia_kg_m2, RIG.torque_limits_nm(), RIG.experiment.initial_attitude,
        0.86, 0.0, period_s=0.004, lag_s=RIG.actuators.time_constant_s, link_delay_s=0.05,
    )  # fmt: skip
    assert min(d.k1) == design.K1_MIN and max(d.k2) == pytest.approx(1e-3)


def test_design_writes_a_loadable_config_that_says_where_it_came_from(tmp_path: Path) -> None:
    out = tmp_path / "designed.toml"
    args = ["gains", str(CONFIGS / "quanser_3dof_tuned.toml"), "--design", "--settling-s", "1.2"]
    assert cli.main([*args, "--disturbance-bound", "2", "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# Produced by the gain designer")
    assert "--settling-s 1.2 --disturbance-bound 2" in text
    cfg = config.load(out)
    assert cfg.controller.kind == "sta" and cfg.controller.discretization == "proper"
    assert cfg.plant == RIG.plant and cfg.actuators == RIG.actuators


def test_shipped_designed_config_is_the_designers_output() -> None:
    shipped = (CONFIGS / "quanser_3dof_designed.toml").read_text()
    assert shipped == design_cli.render(RIG, 0.86, 0.0)


def test_settling_model_decreases_with_lambda_to_the_authority_bound() -> None:
    a, th, eps = 3.18, 0.2, 0.007
    top = design.lambda_auth(a, th)
    ts = [design.settling(lam, a, th, eps) for lam in (1.0, 2.0, 4.0, top)]
    assert all(x > y for x, y in itertools.pairwise(ts))
    assert math.isfinite(top) and top < design.LAMBDA_MAX


def test_k3_is_lambda_and_the_integral_torque_is_the_same_on_every_axis() -> None:
    """k3 = lambda everywhere (the s-loop twice as fast as the surface, also on the heavy yaw);
    J k4 equal on every axis, so the heavier axis gets the smaller k4."""
    inertia = RIG.plant.inertia_kg_m2
    d = design.design(
        inertia,
        RIG.torque_limits_nm(),
        RIG.experiment.initial_attitude,
        1.0,
        0.0,
        period_s=0.004,
        lag_s=RIG.actuators.time_constant_s,
    )
    assert d.k3 == d.lambda_
    torque = [j * k for j, k in zip(inertia, d.k4, strict=True)]
    assert torque[0] > 0.0
    assert max(torque) == pytest.approx(min(torque), rel=1e-12)
    assert d.k4[2] < d.k4[0]  # the rig's yaw: twice the inertia
