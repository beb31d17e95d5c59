"""The estimator on the SITL plant (the rig's configuration), against the baselines; the
torque model; the lean update against filterpy's."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from qst_mav import config, quat
from qst_mav.bench import estimator as bench
from qst_mav.estimation import RateEstimator
from qst_mav.estimation.factory import estimator_from_config
from qst_mav.estimation.kalman import DIM_X, gated_update
from qst_mav.samples import AttitudeSample, GyroSample

RIG = Path(__file__).resolve().parent.parent / "configs" / "quanser_3dof.toml"
SEED = 3


@pytest.fixture(scope="module")
def cfg() -> config.Config:
    return config.load(RIG)


@pytest.fixture(scope="module")
def rig_run(cfg: config.Config) -> bench.Run:
    return bench.simulate(cfg, gyro=False, duration_s=4.0, seed=SEED)


@pytest.fixture(scope="module")
def gyro_run(cfg: config.Config) -> bench.Run:
    return bench.simulate(cfg, gyro=True, duration_s=5.5, seed=SEED)


def rows(cfg: config.Config, run: bench.Run, gyro: bool) -> dict[str, dict[str, float | str]]:
    return {
        name: bench.evaluate(name, f, run, uses, with_cost=False)
        for name, f, uses in bench.methods(cfg, gyro)
    }


def test_trajectory_stays_inside_the_rig_stops(rig_run: bench.Run) -> None:
    assert rig_run.max_tilt_deg < 37.5
    assert float(np.abs(rig_run.truth_omega).max()) > 0.5  # and it does move


def test_attitude_only_on_the_rig(cfg: config.Config, rig_run: bench.Run) -> None:
    r = rows(cfg, rig_run, gyro=False)
    quanser = r["Quanser 2nd-order filter"]
    plain = r["Kalman (attitude-only)"]
    fed = r["Kalman (attitude-only) + torque commands"]
    assert r["raw differencing"]["rms_rad_s"] > quanser["rms_rad_s"]  # noisy
    # Without torque commands: better than Quanser's filter, with much less lag.
    assert plain["rms_rad_s"] < 0.85 * quanser["rms_rad_s"]
    assert plain["lag_ms"] < 0.5 * quanser["lag_ms"]
    # With them: the target, at most half the RMS at no more lag.
    assert fed["rms_rad_s"] <= 0.5 * quanser["rms_rad_s"]
    assert fed["lag_ms"] <= quanser["lag_ms"]


def test_gyro_mode_on_the_rig(cfg: config.Config, gyro_run: bench.Run) -> None:
    r = rows(cfg, gyro_run, gyro=True)
    # Raw gyro with its bias removed exactly: the filter must still be below it.
    att_t, raw, truth = [], [], []
    last_g = None
    for s in gyro_run.samples:
        if isinstance(s, GyroSample):
            last_g = np.array(s.omega_rad_s) - gyro_run.true_bias[s.t_s]
        elif isinstance(s, AttitudeSample) and last_g is not None and s.t_s >= bench.SETTLE_S:
            att_t.append(s.t_s)
            raw.append(last_g)
    truth = np.stack(
        [np.interp(att_t, gyro_run.truth_t_s, gyro_run.truth_omega[:, i]) for i in range(3)], 1
    )
    raw_unbiased = float(np.sqrt(np.mean(np.square(np.array(raw) - truth))))
    assert r["Kalman (gyro)"]["rms_rad_s"] < raw_unbiased
    assert r["Kalman (gyro)"]["rms_rad_s"] < r["raw gyro"]["rms_rad_s"]
    b_est, b_true = bench._bias_at(cfg, gyro_run, 5.0)
    assert math.dist(b_est, b_true) <= 0.1 * math.hypot(*b_true)


# ---- the torque model ------------------------------------------------------------------------


def test_command_torque_needs_inertia_and_finite_torque(cfg: config.Config) -> None:
    bare = RateEstimator(
        attitude_noise_rad=1e-4,
        gyro_noise_rad_s=1e-3,
        gyro_bias_random_walk=1e-4,
        angular_jerk_psd=300.0,
    )
    with pytest.raises(ValueError, match="inertia"):
        bare.command_torque((0.1, 0.0, 0.0), 0.0)
    est = estimator_from_config(cfg)
    with pytest.raises(ValueError, match="not finite"):
        est.command_torque((math.nan, 0.0, 0.0), 0.0)


def test_commanded_torque_predicts_the_acceleration(cfg: config.Config) -> None:
    """A body at rest given 0.1 N m in roll: omegadot = tau / J after the motor lag, before
    any attitude sample could show it."""
    est = estimator_from_config(cfg)
    j = cfg.plant.inertia_kg_m2[0]
    lag = cfg.actuators.time_constant_s
    for k in range(10):
        est.update(AttitudeSample(k * 0.004, quat.IDENTITY), k * 0.004)
    t0 = 9 * 0.004
    est.command_torque((0.1, 0.0, 0.0), t0)
    assert est.estimate.omegadot_rad_s2[0] == pytest.approx(0.0, abs=1e-6)  # the lag
    # Commanding again later first predicts up to then with the command held.
    est.command_torque((0.1, 0.0, 0.0), t0 + 5 * lag)
    a = est.estimate.omegadot_rad_s2
    assert a[0] == pytest.approx(0.1 / j * (1.0 - math.exp(-5.0)), rel=0.02)
    assert abs(a[1]) < 1e-9 and abs(a[2]) < 1e-9
    assert est.estimate.omega_rad_s[0] > 0.0  # the prediction moved
    # Over-authority commands are clipped as the vehicle clips them.
    lim = est.torque_limit_nm
    assert lim is not None
    est.command_torque((100.0, 0.0, 0.0), t0 + 5 * lag)
    est.command_torque((100.0, 0.0, 0.0), t0 + 20 * lag)  # 72 ms later, within max_gap_s
    assert est.estimate.omegadot_rad_s2[0] == pytest.approx(lim[0] / j, rel=0.02)


# ---- the lean update is filterpy's -----------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    lag=st.floats(0.0, 0.01),
    gyro=st.booleans(),
)
def test_gated_update_equals_filterpy(seed: int, lag: float, gyro: bool) -> None:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(DIM_X, DIM_X))
    P = a @ a.T * 1e-3 + np.eye(DIM_X) * 1e-6
    H = np.zeros((3, DIM_X))
    if gyro:
        H[:, 3:6] = np.eye(3)
        H[:, 6:9] = -lag * np.eye(3)
        H[:, 9:12] = np.eye(3)
    else:
        H[:, 0:3] = np.eye(3)
        H[:, 3:6] = -lag * np.eye(3)
        H[:, 6:9] = 0.5 * lag * lag * np.eye(3)
    R = np.diag(rng.uniform(1e-8, 1e-4, 3))
    z = tuple(float(v) for v in rng.normal(0.0, 0.01, 3))
    kf = KalmanFilter(dim_x=DIM_X, dim_z=3)
    kf.P = P.copy()
    kf.update(np.array(z).reshape(3, 1), R=R, H=H)
    dx, Pn, d = gated_update(P, z, H, R, gate_sigma=math.inf)
    assert dx is not None
    np.testing.assert_allclose(dx, kf.x[:, 0], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(Pn, kf.P, rtol=1e-6, atol=1e-12 * float(np.abs(P).max()))
    assert d == pytest.approx(kf.mahalanobis, rel=1e-9)
    # And the gate: just below d rejects and leaves P alone.
    dx2, P2, _ = gated_update(P, z, H, R, gate_sigma=0.999 * d)
    assert dx2 is None and P2 is P


def test_reset_forgets_the_torque_model(cfg: config.Config) -> None:
    est = estimator_from_config(cfg)
    est.update(AttitudeSample(0.0, quat.IDENTITY), 0.0)
    est.command_torque((0.5, 0.0, 0.0), 0.0)
    est.reset()
    est.update(AttitudeSample(0.0, quat.IDENTITY), 0.0)
    est.update(AttitudeSample(0.004, quat.IDENTITY), 0.004)
    assert est.estimate.omegadot_rad_s2 == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


# ---- the benchmark's command line -----------------------------------------------------------


@pytest.mark.timeout(120)
def test_bench_estimator_json_schema(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from qst_mav.cli import main

    assert main(["bench", "estimator", "--json", "--duration", "2.5", "--seed", "4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["modes"]
    assert set(out["modes"]) == {"attitude-only", "gyro"}
    for mode, rows in out["modes"].items():
        names = [r["method"] for r in rows]
        assert "Quanser 2nd-order filter" in names and "raw differencing" in names
        assert ("raw gyro" in names) == (mode == "gyro")
        for r in rows:
            assert set(r) == {"method", "rms_rad_s", "lag_ms", "cost_us"}
            assert all(math.isfinite(r[k]) and r[k] >= 0 for k in ("rms_rad_s", "cost_us"))
            assert math.isfinite(r["lag_ms"])


def test_bench_estimator_bad_input_exits_2(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    from qst_mav.cli import main

    assert main(["bench", "estimator", "--duration", "0.5"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["bench", "estimator", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err
