"""Small ground-truth generators for testing rate estimators without the SITL plant.

Two kinds of truth, both integrated on the quaternion (eq 6) at a fine step:

- :func:`random_jerk_truth`: the estimator's own process model (per-axis constant angular
  acceleration driven by white jerk, body frame), sampled exactly, for consistency (NEES)
  tests: if the filter is right, its errors are Gaussian with its own covariance.
- :func:`multisine_truth`: an analytic multi-sine body rate, for tracking and accuracy.

:func:`quantize_encoders` models the rig's encoders: the three gimbal angles (ZYX Euler) each
rounded to a whole count.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from qst_mav import quat
from qst_mav.estimation.kalman import q_chain
from qst_mav.quat import FloatArray, Quat, Vec3


@dataclass(frozen=True)
class Truth:
    """True state at the sample times ``t_s`` (N,): ``q`` (N, 4), ``omega`` and
    ``omegadot`` (N, 3), body frame, SI."""

    t_s: FloatArray
    q: FloatArray
    omega: FloatArray
    omegadot: FloatArray


def random_jerk_truth(
    rng: np.random.Generator,
    *,
    duration_s: float,
    sample_dt_s: float,
    jerk_psd: float,
    omega0_std: float,
    omegadot0_std: float,
    substeps: int = 4,
    q0: Quat = quat.IDENTITY,
) -> Truth:
    """Body rates from white angular jerk of PSD ``jerk_psd`` (rad^2/s^5), per axis.

    Rate and acceleration are sampled exactly from the discrete constant-acceleration model
    on a step ``sample_dt_s / substeps`` (the same Q as the filter's), and the attitude is
    integrated with the mid-step rate; the attitude model error is O(dt^3) per step.
    """
    h = sample_dt_s / substeps
    n = round(duration_s / sample_dt_s)
    c = np.array(q_chain(h, jerk_psd)).reshape(3, 3)[1:, 1:]  # (rate, acc) block
    chol = np.linalg.cholesky(c)
    w = rng.normal(0.0, omega0_std, 3)
    a = rng.normal(0.0, omegadot0_std, 3)
    q = q0
    ts = np.empty(n + 1)
    qs = np.empty((n + 1, 4))
    ws = np.empty((n + 1, 3))
    as_ = np.empty((n + 1, 3))
    ts[0], qs[0], ws[0], as_[0] = 0.0, q, w, a
    for k in range(1, n + 1):
        for _ in range(substeps):
            noise = chol @ rng.standard_normal((2, 3))
            w_new = w + a * h + noise[0]
            a_new = a + noise[1]
            mid = 0.5 * (w + w_new)
            q = quat.integrate(q, (float(mid[0]), float(mid[1]), float(mid[2])), h)
            w, a = w_new, a_new
        ts[k], qs[k], ws[k], as_[k] = k * sample_dt_s, quat.normalize(q), w, a
    return Truth(ts, qs, ws, as_)


def multisine_rate(
    amplitudes: Sequence[Vec3], freqs_hz: Sequence[float], phases: Sequence[Vec3]
) -> tuple[Callable[[float], Vec3], Callable[[float], Vec3]]:
    """omega(t) = sum_i A_i sin(2 pi f_i t + phi_i) per axis, and its derivative."""

    def omega(t: float) -> Vec3:
        out = [0.0, 0.0, 0.0]
        for amp, f, ph in zip(amplitudes, freqs_hz, phases, strict=True):
            wt = 2.0 * math.pi * f * t
            for j in range(3):
                out[j] += amp[j] * math.sin(wt + ph[j])
        return (out[0], out[1], out[2])

    def omegadot(t: float) -> Vec3:
        out = [0.0, 0.0, 0.0]
        for amp, f, ph in zip(amplitudes, freqs_hz, phases, strict=True):
            wf = 2.0 * math.pi * f
            for j in range(3):
                out[j] += amp[j] * wf * math.cos(wf * t + ph[j])
        return (out[0], out[1], out[2])

    return omega, omegadot


def multisine_truth(
    omega: Callable[[float], Vec3],
    omegadot: Callable[[float], Vec3],
    *,
    duration_s: float,
    sample_dt_s: float,
    substeps: int = 8,
    q0: Quat = quat.IDENTITY,
) -> Truth:
    """Integrate a given body rate omega(t) on the quaternion, sampled every sample_dt_s."""
    h = sample_dt_s / substeps
    n = round(duration_s / sample_dt_s)
    ts = np.arange(n + 1, dtype=np.float64) * sample_dt_s
    qs = np.empty((n + 1, 4))
    q = q0
    qs[0] = q
    for k in range(1, n + 1):
        t0 = ts[k - 1]
        for i in range(substeps):
            q = quat.integrate(q, omega(t0 + (i + 0.5) * h), h)
        q = quat.normalize(q)
        qs[k] = q
    ws = np.array([omega(float(t)) for t in ts])
    as_ = np.array([omegadot(float(t)) for t in ts])
    return Truth(ts, qs, ws, as_)


def quantize_encoders(q: Quat, counts_per_rev: int) -> Quat:
    """The rig's measurement: ZYX gimbal angles each rounded to a whole encoder count."""
    c = 2.0 * math.pi / counts_per_rev
    r, p, y = quat.to_euler(q)
    return quat.from_euler(round(r / c) * c, round(p / c) * c, round(y / c) * c)


def as_quat(row: FloatArray) -> Quat:
    return (float(row[0]), float(row[1]), float(row[2]), float(row[3]))


def as_vec3(row: FloatArray) -> Vec3:
    return (float(row[0]), float(row[1]), float(row[2]))
