"""RateEstimator: contract, tracking, bias, sample hygiene (time, duplicates, outliers, gaps)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from hypothesis import given
from hypothesis import strategies as st

from qst_mav import config, quat
from qst_mav.estimation import RateEstimate, RateEstimator
from qst_mav.estimation.factory import estimator_from_config
from qst_mav.estimation.kalman import inv3, q_chain
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.testing.truth import (
    Truth,
    as_quat,
    as_vec3,
    multisine_rate,
    multisine_truth,
    quantize_encoders,
)

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
COUNTS = 8192
SIGMA_ENC = 2.0 * math.pi / COUNTS / math.sqrt(12.0)
DT = 0.004  # 250 Hz
GYRO_SIGMA = 0.003


def make(mode: str = "attitude-only", **kw: float) -> RateEstimator:
    args = {
        "mode": mode,
        "attitude_noise_rad": SIGMA_ENC,
        "gyro_noise_rad_s": GYRO_SIGMA,
        "gyro_bias_random_walk": 1e-4,
        "angular_jerk_psd": 1e3,
    }
    args.update(kw)
    return RateEstimator(**args)  # type: ignore[arg-type]


# A rate rich enough to exercise all three axes, inside the rig's +/-37.5 deg pitch/roll.
OMEGA, OMEGADOT = multisine_rate(
    amplitudes=[(1.2, 1.0, 1.5), (0.6, 0.5, 0.8), (0.3, 0.3, 0.3)],
    freqs_hz=[0.6, 1.7, 4.1],
    phases=[(0.0, 1.0, 2.0), (0.5, 2.5, 1.5), (1.0, 0.2, 3.0)],
)


@pytest.fixture(scope="module")
def multisine() -> Truth:
    return multisine_truth(OMEGA, OMEGADOT, duration_s=8.0, sample_dt_s=DT)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def run_attitude(est: RateEstimator, truth: Truth, measure=None) -> np.ndarray:
    """Feed quantized attitudes; return the estimated rates (N, 3)."""
    out = np.empty_like(truth.omega)
    for k, t in enumerate(truth.t_s):
        q = as_quat(truth.q[k])
        qm = measure(q) if measure else quantize_encoders(q, COUNTS)
        out[k] = est.update(AttitudeSample(float(t), qm), float(t)).omega_rad_s
    return out


def raw_difference(truth: Truth) -> np.ndarray:
    qm = [quantize_encoders(as_quat(r), COUNTS) for r in truth.q]
    out = np.zeros_like(truth.omega)
    for k in range(1, len(qm)):
        r = quat.to_rotvec(quat.mul(quat.conj(qm[k - 1]), qm[k]))
        out[k] = np.array(r) / (truth.t_s[k] - truth.t_s[k - 1])
    return out


# ---- contract -------------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.stem)
def test_from_config_every_shipped_config(path: Path) -> None:
    cfg = config.load(path)
    est = estimator_from_config(cfg)
    assert est.mode == cfg.estimator.mode
    assert est.attitude_noise_rad == pytest.approx(cfg.estimator_attitude_noise_rad())
    if cfg.sensors.encoder_counts_per_rev == COUNTS:
        assert est.attitude_noise_rad == pytest.approx(SIGMA_ENC)
    e = est.update(AttitudeSample(0.0, quat.IDENTITY), 0.0)
    assert isinstance(e, RateEstimate)


def test_estimate_is_frozen_with_slots_and_counters() -> None:
    e = make().update(AttitudeSample(1.0, quat.IDENTITY), 1.0)
    assert not hasattr(e, "__dict__")
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.healthy = True  # type: ignore[misc]
    names = {f.name for f in dataclasses.fields(e)}
    assert {
        "omega_rad_s",
        "omegadot_rad_s2",
        "bias_rad_s",
        "q",
        "healthy",
        "rejected_duplicate",
        "rejected_backwards",
        "rejected_outlier",
        "resets",
    } <= names


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="mode"):
        make(mode="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="angular_jerk_psd"):
        make(angular_jerk_psd=0.0)
    with pytest.raises(TypeError, match="AttitudeSample or GyroSample"):
        make().update((1.0, 0.0, 0.0, 0.0), 0.0)  # type: ignore[arg-type]


def test_unhealthy_until_warm_then_healthy_and_reset_clears() -> None:
    est = make()
    healthy = [est.update(AttitudeSample(k * DT, quat.IDENTITY), k * DT).healthy for k in range(8)]
    assert healthy[:4] == [False] * 4 and all(healthy[5:])
    est.update(AttitudeSample(1.0, quat.IDENTITY), 1.0)  # a 0.97 s gap
    assert est.estimate.resets == 1 and not est.estimate.healthy
    est.reset()
    e = est.estimate
    assert not e.healthy and e.resets == 0 and e.mode == "none"


# ---- the math underneath ------------------------------------------------------------------


@given(
    dt=st.floats(1e-4, 0.1),
    psd=st.floats(1e-2, 1e6),
)
def test_closed_form_q_equals_filterpy(dt: float, psd: float) -> None:
    ref = Q_continuous_white_noise(3, dt, psd)
    got = np.array(q_chain(dt, psd)).reshape(3, 3)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0.0)


@given(st.lists(st.floats(-10.0, 10.0), min_size=9, max_size=9), st.floats(1e-3, 10.0))
def test_inv3_inverts_positive_definite(vals: list[float], ridge: float) -> None:
    m = np.array(vals).reshape(3, 3)
    s = m @ m.T + ridge * np.eye(3)
    np.testing.assert_allclose(inv3(s) @ s, np.eye(3), atol=1e-9 * np.linalg.cond(s))


# ---- tracking -------------------------------------------------------------------------------


def test_attitude_only_beats_raw_differencing_by_far(multisine: Truth) -> None:
    est_w = run_attitude(make(), multisine)
    raw = raw_difference(multisine)
    settle = multisine.t_s > 0.5
    err_kf = rms(est_w[settle] - multisine.omega[settle])
    err_raw = rms(raw[settle] - multisine.omega[settle])
    # Two independent count roundings over 4 ms: sqrt(2) * 0.22 mrad / 4 ms = 0.078 rad/s RMS.
    assert err_raw > 0.06
    assert err_kf < 0.4 * err_raw
    assert err_kf < 0.035


def test_attitude_only_acceleration_tracks(multisine: Truth) -> None:
    est = make()
    acc = np.empty_like(multisine.omegadot)
    for k, t in enumerate(multisine.t_s):
        qm = quantize_encoders(as_quat(multisine.q[k]), COUNTS)
        acc[k] = est.update(AttitudeSample(float(t), qm), float(t)).omegadot_rad_s2
    settle = multisine.t_s > 0.5
    err = rms(acc[settle] - multisine.omegadot[settle])
    scale = rms(multisine.omegadot[settle])
    # The second derivative of 0.22 mrad noise is hard to get; it must still be informative.
    assert err < 0.6 * scale


@pytest.mark.parametrize("bias", [(0.03, -0.02, 0.015), (-0.1, 0.05, 0.0)])
def test_gyro_bias_within_10_percent_in_5_s(multisine: Truth, bias: tuple[float, ...]) -> None:
    rng = np.random.default_rng(7)
    est = make("gyro")
    for k, t in enumerate(multisine.t_s):
        if t > 5.0:
            break
        g = multisine.omega[k] + np.array(bias) + rng.normal(0.0, GYRO_SIGMA, 3)
        est.update(GyroSample(float(t), as_vec3(g)), float(t))
        qm = quantize_encoders(as_quat(multisine.q[k]), COUNTS)
        e = est.update(AttitudeSample(float(t), qm), float(t))
    b_err = np.array(e.bias_rad_s) - np.array(bias)
    assert np.linalg.norm(b_err) <= 0.1 * np.linalg.norm(bias)
    assert e.mode == "gyro" and e.healthy


def test_gyro_mode_beats_raw_gyro(multisine: Truth) -> None:
    rng = np.random.default_rng(3)
    bias = np.array([0.01, -0.01, 0.005])
    est = make("gyro")
    w_est = np.empty_like(multisine.omega)
    raw = np.empty_like(multisine.omega)
    for k, t in enumerate(multisine.t_s):
        g = multisine.omega[k] + bias + rng.normal(0.0, GYRO_SIGMA, 3)
        raw[k] = g
        est.update(GyroSample(float(t), as_vec3(g)), float(t))
        qm = quantize_encoders(as_quat(multisine.q[k]), COUNTS)
        w_est[k] = est.update(AttitudeSample(float(t), qm), float(t)).omega_rad_s
    settle = multisine.t_s > 5.0
    err_kf = rms(w_est[settle] - multisine.omega[settle])
    # Against the raw gyro with its bias removed exactly: the filter must filter noise too.
    err_raw = rms(raw[settle] - bias - multisine.omega[settle])
    assert err_kf < err_raw


def test_auto_switches_to_gyro_on_first_gyro_sample() -> None:
    est = make("auto")
    assert est.update(AttitudeSample(0.0, quat.IDENTITY), 0.0).mode == "attitude-only"
    assert est.update(GyroSample(0.002, (0.0, 0.0, 0.0)), 0.002).mode == "gyro"
    only = make("attitude-only")
    only.update(AttitudeSample(0.0, quat.IDENTITY), 0.0)
    assert only.update(GyroSample(0.002, (5.0, 0.0, 0.0)), 0.002).omega_rad_s == (0.0, 0.0, 0.0)


def test_levant_differentiator_is_exact_without_noise() -> None:
    """Without noise its only error is explicit Euler's, first order in the step: four times
    the rate, a quarter of the error."""
    from qst_mav.estimation.baselines import LevantDifferentiator

    errs = []
    for dt in (0.004, 0.001):
        tr = multisine_truth(OMEGA, OMEGADOT, duration_s=3.0, sample_dt_s=dt, substeps=2)
        lev = LevantDifferentiator(jerk_bound=400.0)  # the multi-sine's jerk peaks near 290
        out = np.array(
            [
                lev.update(AttitudeSample(float(t), as_quat(tr.q[k])), float(t))
                for k, t in enumerate(tr.t_s)
            ]
        )
        settle = tr.t_s > 1.0
        errs.append(rms(out[settle] - tr.omega[settle]))
        assert errs[-1] < 0.1 * rms(tr.omega[settle])
    assert errs[1] < 0.35 * errs[0]


@pytest.mark.parametrize("counts", [1.25, 1.4])
def test_a_count_flip_at_rest_is_not_a_manoeuvre(counts: float) -> None:
    """On the rig at rest the filter's angle std falls to a fifth of a count, so two axes
    flipping a count at once (1.25 counts from the estimate) lie just outside the 5-sigma
    gate; the manoeuvre retry took them at gain ~1 (a rate jump of ~0.2 rad/s, a torque
    kick). Within 1.5 counts they are fused with the filter's own gain, no widening; two
    counts still widen."""
    cfg = config.load(CONFIGS / "quanser_3dof_designed.toml")
    step = 2.0 * math.pi / cfg.sensors.encoder_counts_per_rev

    def at_rest_then(k: float) -> tuple[RateEstimate, RateEstimator, float]:
        est = estimator_from_config(cfg)
        t = 0.0
        for i in range(1250):
            t = i * DT
            est.update(AttitudeSample(t, quat.IDENTITY), t)
            est.command_torque((0.0, 0.0, 0.0), t)
        p_rate = float(est.covariance()[3, 3])
        t += DT
        e = est.update(AttitudeSample(t, quat.from_rotvec((k * step, k * step, 0.0))), t)
        return e, est, float(est.covariance()[3, 3]) / p_rate

    e, est, grown = at_rest_then(counts)
    assert est.last_mahalanobis > cfg.estimator.gate_sigma  # outside the gate ...
    assert grown == pytest.approx(1.0, rel=1e-6)  # ... and not widened
    assert max(abs(w) for w in e.omega_rad_s) < 0.03
    assert at_rest_then(2.0)[2] > 10.0  # two counts: a manoeuvre (or a glitch) as before
