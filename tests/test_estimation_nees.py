"""Consistency of the rate estimator: NEES against chi-square bounds over 50 seeds.

The truth follows the filter's own process model (white angular jerk, body frame, attitude on
the quaternion) with Gaussian measurement noise, so a correct filter's errors are distributed
with its own covariance: the normalized estimation error squared (NEES), averaged over the 50
runs at each time, lies inside the two-sided 95 % chi-square interval at about 95 % of the
times (Bar-Shalom, Li, Kirubarajan, *Estimation with Applications to Tracking*, sec. 5.4).
The rates reached (tens of rad/s) make these fast turns: the attitude error's coupling
through ``exp(-[omega x] dt)`` matters here.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from qst_mav import quat
from qst_mav.estimation import RateEstimator
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.testing.truth import as_quat, as_vec3, random_jerk_truth

RUNS = 50
DT = 0.004
DURATION_S = 1.0
PSD = 1e3
SIGMA_ATT = 1e-3
SIGMA_GYRO = 5e-3
BIAS_STD = 0.05
BIAS_RW = 1e-3
RATE0_STD = 2.0
ACC0_STD = 20.0


def _nees_runs(gyro: bool) -> np.ndarray:
    """NEES (RUNS, steps) of [delta_theta, omega, omegadot(, bias)] after each update."""
    out = []
    for seed in range(RUNS):
        rng = np.random.default_rng(1000 + seed)
        truth = random_jerk_truth(
            rng,
            duration_s=DURATION_S,
            sample_dt_s=DT,
            jerk_psd=PSD,
            omega0_std=RATE0_STD,
            omegadot0_std=ACC0_STD,
            q0=quat.normalize(tuple(rng.normal(size=4))),  # type: ignore[arg-type]
        )
        est = RateEstimator(
            mode="gyro" if gyro else "attitude-only",
            attitude_noise_rad=SIGMA_ATT,
            gyro_noise_rad_s=SIGMA_GYRO,
            gyro_bias_random_walk=BIAS_RW,
            angular_jerk_psd=PSD,
            initial_rate_std_rad_s=RATE0_STD,
            initial_accel_std_rad_s2=ACC0_STD,
            initial_bias_std_rad_s=BIAS_STD,
            gate_sigma=100.0,  # consistency is about the filter, not the gate
        )
        bias = rng.normal(0.0, BIAS_STD, 3)
        nees = []
        for k, t in enumerate(truth.t_s):
            q_true = as_quat(truth.q[k])
            if gyro and k > 0:
                bias = bias + rng.normal(0.0, BIAS_RW * np.sqrt(DT), 3)
                g = truth.omega[k] + bias + rng.normal(0.0, SIGMA_GYRO, 3)
                est.update(GyroSample(float(t), as_vec3(g)), float(t))
            noise = as_vec3(rng.normal(0.0, SIGMA_ATT, 3))
            q_m = quat.mul(q_true, quat.from_rotvec(noise))
            e = est.update(AttitudeSample(float(t), q_m), float(t))
            if k == 0:
                continue  # the initial covariance is given, not estimated
            err = np.concatenate(
                [
                    quat.to_rotvec(quat.mul(quat.conj(e.q), q_true)),
                    truth.omega[k] - e.omega_rad_s,
                    truth.omegadot[k] - e.omegadot_rad_s2,
                    bias - e.bias_rad_s if gyro else [],
                ]
            )
            n = len(err)
            P = est.covariance()[:n, :n]
            nees.append(float(err @ np.linalg.solve(P, err)))
        out.append(nees)
    return np.array(out)


@pytest.mark.parametrize("gyro", [False, True], ids=["attitude-only", "gyro"])
def test_nees_within_chi_square_bounds(gyro: bool) -> None:
    nees = _nees_runs(gyro)
    dof = 12 if gyro else 9
    mean = nees.mean(axis=0)  # average over the runs at each time
    lo = chi2.ppf(0.025, RUNS * dof) / RUNS
    hi = chi2.ppf(0.975, RUNS * dof) / RUNS
    inside = np.mean((mean >= lo) & (mean <= hi))
    # 95 % expected; neighbouring times are correlated, so allow some slack, not much.
    assert inside >= 0.85, (inside, float(mean.mean()), lo, hi)
    # No bias either way over the whole run: overconfident and underconfident both fail.
    assert 0.9 * dof <= float(mean.mean()) <= 1.1 * dof
