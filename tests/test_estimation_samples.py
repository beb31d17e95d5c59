"""RateEstimator and its input: time from the samples, rejection, gating, gaps, ordering,
steps, fast turns at every attitude."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_estimation import COUNTS, DT, GYRO_SIGMA, make  # one filter setup

from qst_mav import quat
from qst_mav.estimation import RateEstimator
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.testing.truth import (
    Truth,
    as_quat,
    as_vec3,
    multisine_rate,
    multisine_truth,
    quantize_encoders,
)

OMEGA, OMEGADOT = multisine_rate(
    amplitudes=[(1.2, 1.0, 1.5), (0.6, 0.5, 0.8)],
    freqs_hz=[0.6, 1.7],
    phases=[(0.0, 1.0, 2.0), (0.5, 2.5, 1.5)],
)


@pytest.fixture(scope="module")
def truth() -> Truth:
    return multisine_truth(OMEGA, OMEGADOT, duration_s=4.0, sample_dt_s=0.001, substeps=2)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def measured(truth: Truth, k: int) -> tuple[float, tuple[float, float, float, float]]:
    return float(truth.t_s[k]), quantize_encoders(as_quat(truth.q[k]), COUNTS)


def track(est: RateEstimator, truth: Truth, idx: list[int]) -> float:
    """Feed the truth's samples at indices idx; RMS rate error after 0.5 s."""
    errs = []
    for k in idx:
        t, q = measured(truth, k)
        e = est.update(AttitudeSample(t, q), t)
        if t > 0.5:
            errs.append(np.array(e.omega_rad_s) - truth.omega[k])
    return rms(np.array(errs))


REGULAR = list(range(0, 4001, 4))  # 250 Hz out of the 1 kHz truth


# ---- time from the samples -------------------------------------------------------------------


def test_duplicates_and_backwards_are_rejected_counted_and_harmless(truth: Truth) -> None:
    est, clean = make(), make()
    n_dup = n_back = 0
    for j, k in enumerate(REGULAR):
        t, q = measured(truth, k)
        e_clean = clean.update(AttitudeSample(t, q), t)
        e = est.update(AttitudeSample(t, q), t)
        if j % 7 == 3:
            # Same time again (with a different attitude: still a duplicate), then a stale one.
            e = est.update(AttitudeSample(t, quat.IDENTITY), t)
            n_dup += 1
            tb, qb = measured(truth, REGULAR[j - 2])
            e = est.update(AttitudeSample(tb, qb), tb)
            n_back += 1
        assert e.omega_rad_s == e_clean.omega_rad_s
    assert (e.rejected_duplicate, e.rejected_backwards) == (n_dup, n_back)
    assert e.rejected_outlier == 0 and e.resets == 0


def test_irregular_intervals_and_drops(truth: Truth) -> None:
    rng = np.random.default_rng(11)
    idx, k = [], 0
    while k <= 4000:
        if rng.random() > 0.2:  # 20 % dropped
            idx.append(k)
        k += int(rng.integers(2, 7))  # 2..6 ms, irregular
    est = make()
    err_irr = track(est, truth, idx)
    err_reg = track(make(), truth, REGULAR)
    assert est.estimate.resets == 0 and est.estimate.rejected_outlier == 0
    assert est.estimate.healthy
    # Fewer samples per second (about 170 instead of 250): a little worse, not broken.
    assert err_irr < 1.5 * err_reg


def test_long_gap_resets_and_recovers(truth: Truth) -> None:
    est = make(max_gap_s=0.1)
    idx = [k for k in REGULAR if not 2000 < k < 2200]  # 0.2 s without samples
    healthy_after = []
    for k in idx:
        t, q = measured(truth, k)
        e = est.update(AttitudeSample(t, q), t)
        if k >= 2200:
            healthy_after.append(e.healthy)
    assert e.resets == 1
    assert healthy_after[:4] == [False] * 4 and all(healthy_after[5:])
    assert np.linalg.norm(np.array(e.omega_rad_s) - truth.omega[idx[-1]]) < 0.1


def test_nan_inputs_are_rejected_without_harm() -> None:
    est = make("auto")
    est.update(AttitudeSample(0.0, quat.IDENTITY), 0.0)
    e = est.update(AttitudeSample(0.004, (math.nan, 0.0, 0.0, 0.0)), 0.004)
    assert e.rejected_outlier == 1
    e = est.update(AttitudeSample(math.nan, quat.IDENTITY), math.nan)
    assert e.rejected_backwards == 1
    e = est.update(GyroSample(0.005, (math.nan, 0.0, 0.0)), 0.005)
    assert e.rejected_outlier == 2
    e = est.update(AttitudeSample(0.008, (0.0, 0.0, 0.0, 0.0)), 0.008)
    assert e.rejected_outlier == 3
    assert all(math.isfinite(v) for v in (*e.omega_rad_s, *e.q))


# ---- outliers --------------------------------------------------------------------------------


def test_isolated_outliers_are_gated_and_counted(truth: Truth) -> None:
    rng = np.random.default_rng(5)
    est = make()
    glitches = set(REGULAR[100::97])
    errs = []
    for k in REGULAR:
        t, q = measured(truth, k)
        if k in glitches:
            axis = rng.normal(size=3)
            axis *= math.radians(rng.uniform(2.0, 30.0)) / np.linalg.norm(axis)
            q = quat.mul(q, quat.from_rotvec(as_vec3(axis)))
        e = est.update(AttitudeSample(t, q), t)
        if t > 0.5:
            errs.append(np.array(e.omega_rad_s) - truth.omega[k])
    assert e.rejected_outlier == len(glitches) and e.resets == 0
    assert rms(np.array(errs)) < 1.2 * track(make(), truth, REGULAR)


def test_outliers_in_a_row_reinitialise_on_the_measurements() -> None:
    est = make(outlier_reset_count=5)
    for k in range(50):
        est.update(AttitudeSample(k * DT, quat.IDENTITY), k * DT)
    jumped = quat.from_euler(0.0, 0.0, 0.5)  # the encoder zero moved: every sample disagrees
    for k in range(50, 60):
        e = est.update(AttitudeSample(k * DT, jumped), k * DT)
    assert e.rejected_outlier == 5 and e.resets == 1
    assert quat.angle_between(e.q, jumped) < 1e-3
    assert e.healthy  # five accepted samples after the restart


def test_gyro_outliers_are_gated(truth: Truth) -> None:
    rng = np.random.default_rng(2)
    est = make("gyro")
    n_bad = 0
    for j, k in enumerate(REGULAR):
        t, q = measured(truth, k)
        g = truth.omega[k] + rng.normal(0.0, GYRO_SIGMA, 3)
        if j % 50 == 25:
            g = g + np.array([3.0, 0.0, 0.0])  # a spike
            n_bad += 1
        est.update(GyroSample(t, as_vec3(g)), t)
        e = est.update(AttitudeSample(t, q), t)
    assert e.rejected_outlier == n_bad
    assert np.linalg.norm(np.array(e.omega_rad_s) - truth.omega[REGULAR[-1]]) < 0.05


# ---- the two streams -------------------------------------------------------------------------


def test_gyro_arriving_after_a_newer_attitude_is_fused_with_its_lag(truth: Truth) -> None:
    rng = np.random.default_rng(9)
    noise = rng.normal(0.0, GYRO_SIGMA, (len(truth.t_s), 3))
    in_order, late = make("gyro"), make("gyro")
    errs: dict[str, list[np.ndarray]] = {"in_order": [], "late": []}
    for k in REGULAR[1:]:
        t, q = measured(truth, k)
        kg = k - 2  # gyro sampled 2 ms before the attitude
        g = as_vec3(truth.omega[kg] + noise[kg])
        tg = float(truth.t_s[kg])
        in_order.update(GyroSample(tg, g), tg)
        e1 = in_order.update(AttitudeSample(t, q), t)
        late.update(AttitudeSample(t, q), t)  # the link delivered the attitude first
        e2 = late.update(GyroSample(tg, g), tg)
        if t > 0.5:
            errs["in_order"].append(np.array(e1.omega_rad_s) - truth.omega[k])
            errs["late"].append(np.array(e2.omega_rad_s) - truth.omega[k])
    assert e2.rejected_backwards == 0 and e2.rejected_outlier == 0
    assert rms(np.array(errs["late"])) < 1.3 * rms(np.array(errs["in_order"]))
    # Far older than max_gap: stale, rejected.
    e3 = late.update(GyroSample(tg - 1.0, g), tg - 1.0)
    assert e3.rejected_backwards == 1


def test_gyro_before_the_first_attitude_is_used() -> None:
    est = make("gyro")
    est.update(GyroSample(0.0, (1.0, -2.0, 0.5)), 0.0)
    e = est.update(AttitudeSample(0.001, quat.IDENTITY), 0.001)
    assert np.allclose(e.omega_rad_s, (1.0, -2.0, 0.5), atol=0.02)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["att", "gyro"]),
            st.floats(-0.02, 0.2),
            st.floats(-0.5, 0.5),
        ),
        max_size=60,
    )
)
def test_any_sample_order_is_accounted_for(events: list[tuple[str, float, float]]) -> None:
    """Whatever the order and timing, nothing raises and every sample is used or counted."""
    est = make("auto", max_gap_s=0.1)
    t = 0.0
    used = 0
    last = {"att": -math.inf, "gyro": -math.inf}
    for kind, dt, x in events:
        t += dt
        before = est.estimate
        if kind == "att":
            e = est.update(AttitudeSample(t, quat.from_euler(x, 0.0, 0.0)), t)
        else:
            e = est.update(GyroSample(t, (x, 0.0, 0.0)), t)
        rejected = (
            e.rejected_duplicate
            + e.rejected_backwards
            + e.rejected_outlier
            - before.rejected_duplicate
            - before.rejected_backwards
            - before.rejected_outlier
        )
        assert rejected in (0, 1)
        if t <= last[kind]:
            assert rejected == 1  # duplicate or backwards within its stream
        last[kind] = max(last[kind], t)
        used += 1 - rejected
        assert all(math.isfinite(v) for v in (*e.omega_rad_s, *e.q, *e.bias_rad_s))
    assert used <= len(events)


# ---- steps and fast turns --------------------------------------------------------------------


def test_rate_step_is_tracked_without_gating() -> None:
    """A 2 rad/s step in roll rate made in 40 ms (50 rad/s^2): the rig's authority is 20."""

    def omega(t: float) -> tuple[float, float, float]:
        s = min(max((t - 0.5) / 0.04, 0.0), 1.0)
        return (2.0 * s, 0.0, 0.0)

    def omegadot(t: float) -> tuple[float, float, float]:
        return (50.0 if 0.5 <= t < 0.54 else 0.0, 0.0, 0.0)

    tr = multisine_truth(omega, omegadot, duration_s=1.0, sample_dt_s=DT, substeps=8)
    est = make()
    for k, t in enumerate(tr.t_s):
        e = est.update(AttitudeSample(float(t), quantize_encoders(as_quat(tr.q[k]), COUNTS)), t)
        if t >= 0.1:
            assert e.healthy
        if t >= 0.64:  # 100 ms after the step ended
            assert abs(e.omega_rad_s[0] - 2.0) < 0.1, (t, e.omega_rad_s)
    # The jerk at the corners is unbounded, far outside the model: at most a couple of samples
    # may fail the gate (and widen the covariance); the filter must not restart.
    assert e.rejected_outlier <= 2 and e.resets == 0


@settings(max_examples=15, deadline=None)
@given(
    q0=st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: quat.norm(q) > 0.1),
    flips=st.lists(st.booleans(), min_size=125, max_size=125),
)
def test_fast_turn_at_any_attitude_and_sign_of_q(
    q0: tuple[float, float, float, float], flips: list[bool]
) -> None:
    """Spinning at 8 rad/s while tumbling: the body rates do not depend on where it starts
    (rigid rotation of the whole trajectory), and q and -q are the same measurement."""

    def omega(t: float) -> tuple[float, float, float]:
        return (3.0 * math.sin(4.0 * t), 2.0, 8.0)

    def omegadot(t: float) -> tuple[float, float, float]:
        return (12.0 * math.cos(4.0 * t), 0.0, 0.0)

    tr = multisine_truth(
        omega, omegadot, duration_s=0.5, sample_dt_s=DT, substeps=4, q0=quat.normalize(q0)
    )
    a, b = make(attitude_noise_rad=5e-4), make(attitude_noise_rad=5e-4)
    rng = np.random.default_rng(0)
    for k, t in enumerate(tr.t_s[:125]):
        q = quat.mul(as_quat(tr.q[k]), quat.from_rotvec(as_vec3(rng.normal(0.0, 5e-4, 3))))
        ea = a.update(AttitudeSample(float(t), q), float(t))
        qb = (-q[0], -q[1], -q[2], -q[3]) if flips[k] else q
        eb = b.update(AttitudeSample(float(t), qb), float(t))
    np.testing.assert_allclose(ea.omega_rad_s, eb.omega_rad_s, atol=1e-9)
    np.testing.assert_allclose(ea.omega_rad_s, omega(float(tr.t_s[124])), atol=0.15)
    assert ea.rejected_outlier == 0 and ea.resets == 0
