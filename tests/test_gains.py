"""Gain analysis (eq 29-43) and ``qst-mav gains``."""

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import cli, config
from qst_mav.control import gains, sta

PAPER = config.load(str(CONFIGS / "paper.toml"))


@given(st.floats(0.5, 300.0), st.floats(0.1, 100.0))
def test_h_max_tolerated_is_the_edge_of_qbar_positivity(k1, k2):
    h = gains.h_max_tolerated(k1, k2)
    assert h > 0
    lo_in, _ = gains._eig2(gains.qbar_matrix(k1, k2, 0.999 * h))
    lo_out, _ = gains._eig2(gains.qbar_matrix(k1, k2, 1.001 * h))
    assert lo_in > 0 > lo_out
    assert gains.conditions_hold(k1, k2, 0.999 * h)
    assert not gains.conditions_hold(k1, k2, 1.001 * h)
    assert gains.gamma(k1, k2, 1.001 * h) is None


@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(0.5, 50), st.floats(0.1, 50))
def test_v_is_the_quadratic_form_of_p(x1, x2, k1, k2):
    a, b, c = gains.p_matrix(k1, k2)
    z1 = math.copysign(math.sqrt(abs(x1)), x1)
    assert gains.lyapunov_v(x1, x2, k1, k2) == pytest.approx(
        a * z1 * z1 + 2 * b * z1 * x2 + c * x2 * x2, rel=1e-9, abs=1e-12
    )


def _settle_time(k1, k2, x1, x2, rho, t_max, dt=5e-4, hold_s=0.5):
    """Backward-Euler simulation of eq 25-26 (the perturbation rho(t) taken at the start of
    each step); the first time after which s = 0 (to 1e-12) and stays for hold_s, else None."""
    t, t_in = 0.0, None
    while t < t_max:
        z, x2, _ = sta.implicit_step(x1, x2 + dt * rho(t), k1, k2, dt)
        x1 += dt * z
        t += dt
        if abs(x1) < 1e-12:
            if t_in is None:
                t_in = t
            elif t - t_in >= hold_s:
                return t_in
        else:
            t_in = None
    return None


@settings(max_examples=25, deadline=None)
@given(
    st.floats(2.0, 30.0),  # k1
    st.floats(0.2, 3.0),  # h_max
    st.floats(1.2, 4.0),  # margin on the exact eq 39
    st.floats(-2.0, 2.0),  # s0
    st.floats(-2.0, 2.0),  # x2_0
    st.floats(-1.0, 1.0),  # rho amplitude (fraction of h_max)
    st.floats(0.1, 20.0),  # rho angular frequency
    st.booleans(),  # square wave (switching at the full bound) instead of a smooth one
)
def test_sliding_dynamics_reach_zero_before_t_r(k1, h, margin, s0, x20, amp, w, square):
    assume(abs(s0) + abs(x20) > 0.05)
    k2 = margin * (3 * h + 2 * h * h / (k1 * k1))
    assert gains.conditions_hold(k1, k2, h)
    t_r = gains.convergence_time_bound(s0, x20, k1, k2, h)
    assert t_r is not None and t_r > 0

    # |rho| <= h_max: a square wave at amp * h_max, or a sinusoid plus a constant
    def rho(t: float) -> float:
        if square:
            return h * amp * math.copysign(1.0, math.sin(w * t))
        return h * (0.5 * amp * math.sin(w * t) + 0.5 * amp)

    t_settle = _settle_time(k1, k2, s0, x20, rho, t_max=min(t_r, 60.0))
    assert t_settle is not None and t_settle < t_r


def test_paper_gains_numbers():
    rows = gains.analyze(PAPER)
    assert [r.axis for r in rows] == ["roll", "pitch", "yaw"]
    assert all(r.conditions_hold for r in rows)  # h_max = 1 is inside
    roll = rows[0]
    # exact eq 39: h_tol solves 2 h^2 / k1^2 + 3 h = k2
    h = roll.h_max_tolerated
    assert 2 * h * h / 200.0**2 + 3 * h == pytest.approx(40.0)
    # default s0 = lambda * vec(q0), q0 the paper's start (0.96, 0.2, 0.2, -0.1) normalized
    q0 = np.array([0.96, 0.2, 0.2, -0.1]) / np.linalg.norm([0.96, 0.2, 0.2, -0.1])
    assert [r.s0 for r in rows] == pytest.approx(list(np.array([2, 2, 1.5]) * q0[1:]))
    v0 = gains.lyapunov_v(roll.s0, 0.0, 200.0, 40.0)
    assert roll.T_r_s == pytest.approx(2 * math.sqrt(v0) / roll.gamma)


def test_gains_json_schema(capsys):
    assert cli.main(["gains", str(CONFIGS / "paper.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["axes"]
    keys = [
        "axis",
        "lambda",
        "k1",
        "k2",
        "h_max",
        "conditions_hold",
        "h_max_tolerated",
        "gamma",
        "T_r_s",
    ]
    assert [list(a) for a in out["axes"]] == [keys] * 3
    assert [a["axis"] for a in out["axes"]] == ["roll", "pitch", "yaw"]
    assert out["axes"][2]["k1"] == 150.0 and out["axes"][2]["conditions_hold"] is True


def test_gains_cli_overrides_and_failures(capsys):
    assert cli.main(["gains", str(CONFIGS / "paper.toml"), "--json", "--h-max", "1,100,1"]) == 0
    pitch = json.loads(capsys.readouterr().out)["axes"][1]
    assert pitch["conditions_hold"] is False and pitch["gamma"] is None and pitch["T_r_s"] is None
    assert cli.main(["gains", str(CONFIGS / "paper.toml")]) == 0
    assert "eq 38-39 hold" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["gains", str(CONFIGS / "paper.toml"), "--s0", "1,2"])
    assert e.value.code == 2
    assert "expected 3 comma-separated numbers" in capsys.readouterr().err
    assert cli.main(["gains", "no/such.toml"]) == 2
    assert "cannot read" in capsys.readouterr().err
