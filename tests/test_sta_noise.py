"""The proper step's perturbation estimate low-passed (eq P3f, ``perturbation_filter_s``).

One axis of a rigid body (roll, small angles, the others held at zero) under the controller
at h = 4 ms, integrated exactly over each zero-order-hold interval; the rate it is given is
the true rate plus seeded Gaussian noise of the rig's estimate (0.009 rad/s RMS,
qst_mav.control.design.RATE_NOISE_RAD_S).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import CONFIGS

from qst_mav import config, configfile, quat
from qst_mav.bench.discretizations import fly_hold
from qst_mav.control.factory import controller_from_config
from qst_mav.control.reference import Hold
from qst_mav.control.supertwisting import SuperTwistingController
from qst_mav.experiments import metrics

H = 0.004
J = (0.0552, 0.0552, 0.110)
LIMITS = (1.1225, 1.1225, 0.3456)
DESIGNED = config.load(CONFIGS / "quanser_3dof_designed.toml")


def _controller(t_p: float, k2: float = 1e-3) -> SuperTwistingController:
    c = DESIGNED.controller
    return SuperTwistingController(
        J, c.lambda_, c.k1, (k2, k2, k2), LIMITS, discretization="proper",
        k3=c.k3, k4=c.k4, perturbation_filter_s=t_p,
    )  # fmt: skip


def _fly(
    c: SuperTwistingController, d_nm: float, noise: float, n: int, theta0: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """n steps from roll theta0 at rest under the disturbance d_nm; returns (s, tau) of roll."""
    rng = np.random.default_rng(7)
    th, w = theta0, 0.0
    ref = Hold().sample(0.0)
    ss, taus = [], []
    for _ in range(n):
        meas = w + noise * float(rng.standard_normal())
        tau, st = c.update(quat.from_euler(th, 0.0, 0.0), (meas, 0.0, 0.0), ref, H)
        acc = (tau[0] + d_nm) / J[0]
        th, w = th + H * w + 0.5 * H * H * acc, w + H * acc
        ss.append(st.s[0])
        taus.append(tau[0])
    return np.array(ss), np.array(taus)


@pytest.mark.parametrize("t_p", [0.0, 0.0068, 0.03])
@pytest.mark.parametrize("d_nm", [0.05, -0.1])
def test_filtered_estimate_still_rejects_a_constant_disturbance_exactly(t_p, d_nm):
    s, _ = _fly(_controller(t_p), d_nm, 0.0, 3000)
    assert np.max(np.abs(s[-250:])) < 1e-9, (t_p, np.max(np.abs(s[-250:])))


def test_filter_cuts_the_torque_noise_of_the_first_difference():
    tv = {}
    for t_p in (0.0, 0.0068):
        _, tau = _fly(_controller(t_p), 0.05, 0.009, 2500)
        tv[t_p] = float(np.sum(np.abs(np.diff(tau[-1000:]))))
    # a first difference passes white noise with gain sqrt(2) (3 at Nyquist); the low-pass
    # takes most of that out of the step
    assert tv[0.0068] < 0.8 * tv[0.0], tv


def test_filter_time_constant_is_checked_and_needs_proper():
    with pytest.raises(ValueError, match="perturbation_filter_s"):
        _controller(-1.0)
    with pytest.raises(ValueError, match="perturbation_filter_s"):
        _controller(math.nan)
    # the config key is refused without the proper discretization
    edited = configfile.edit(
        configfile.read_raw(CONFIGS / "quanser_3dof_tuned.toml"),
        {"controller.perturbation_filter_s": 0.01},
    )
    with pytest.raises(config.ConfigError, match="perturbation_filter_s"):
        config.load_dict(edited)


def test_designed_config_flies_the_filter_from_the_designer():
    c = controller_from_config(DESIGNED)
    assert isinstance(c, SuperTwistingController)
    t_m, h = DESIGNED.actuators.time_constant_s, 1.0 / DESIGNED.controller.rate_hz
    assert c.perturbation_filter_s == pytest.approx(t_m + h / 2.0, rel=1e-3)


def _rig_steady_error_deg(changes: dict[str, object]) -> float:
    """The designed config through the pipeline (rig model, encoders, the estimator) from the
    paper's start, 20 s: the largest error over the last 2 s (the comparison's steady error)."""
    tr = fly_hold(configfile.read_raw(CONFIGS / "quanser_3dof_designed.toml"), changes, 20.0, 0)
    err = metrics.error_deg(tr)
    return float(np.max(err[tr.t_s >= tr.t_s[-1] - 2.0]))


@pytest.mark.slow
def test_rig_constant_disturbance_is_rejected_to_the_noise_floor():
    """0.1 N m on every axis: the steady error under 0.05 deg, and within a fifth of an
    encoder count (0.044 deg) of the same run without the disturbance (what is left is the
    encoders' floor, not an offset the disturbance leaves)."""
    with_d = _rig_steady_error_deg({"disturbance.constant_nm": [0.1, 0.1, 0.1]})
    without = _rig_steady_error_deg({})
    assert with_d < 0.05, with_d
    assert abs(with_d - without) < 0.2 * 0.044, (with_d, without)


def test_bench_sta_noise_set_changes_a_variants_law(capsys: pytest.CaptureFixture[str]) -> None:
    """``qst-mav bench sta_noise``: one row per change, the change applied over the variant's
    own [controller] keys (it once was silently overridden by them)."""
    import json

    from qst_mav.cli import main

    argv = ["bench", "sta_noise", "--controllers", "sta-designed", "--scenario", "pulses"]
    argv += ["--seeds", "1", "--set", "controller.perturbation_filter_s=0.08"]
    assert main(argv) == 0
    base, changed = (json.loads(ln) for ln in capsys.readouterr().out.splitlines())
    assert changed["change"] == {"controller.perturbation_filter_s": 0.08}
    assert base["pulse_peak_deg"] > 0.5 and changed["pulse_peak_deg"] > 0.5
    assert changed["tv_nm"] != base["tv_nm"]
    crossings = base["count_crossings_last10s"]  # the rig's encoders: three per-axis counts
    assert len(crossings) == 3 and all(isinstance(n, int) and n >= 0 for n in crossings)


def test_count_crossings_are_the_true_attitudes_count_changes() -> None:
    """The rest anatomy's crossing count: the true attitude's encoder count changes per axis
    over the last 10 s, on a synthetic trace that crosses known boundaries; none without
    encoders."""
    from qst_mav import quat
    from qst_mav.bench.sta_noise import _crossings

    step = 2.0 * np.pi / 8192
    roll = np.array([0.0, 0.4, 0.6, 0.6, 0.4, 1.6, 1.6]) * step  # 0, 0, 1, 1, 0, 2, 2
    q = np.array([quat.from_euler(float(r), 0.0, 2.2 * step) for r in roll])
    assert _crossings(q, 8192) == {"count_crossings_last10s": [3, 0, 0]}
    assert _crossings(q, None) == {}
