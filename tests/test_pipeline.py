"""ControlPipeline and SampleGate: pure, deterministic, fed with fakes and with the real stages."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, quat
from qst_mav.control.factory import reference_from_config
from qst_mav.control.reference import Hold, RefSample
from qst_mav.pipeline import (
    GATE_REASONS,
    REJECT_BACKWARDS,
    REJECT_DUPLICATE,
    REJECT_ESTIMATOR,
    REJECT_NAN,
    REJECT_NORM,
    REJECT_OUTPUT,
    ControlPipeline,
    SampleGate,
)
from qst_mav.samples import AttitudeSample, GyroSample

CFG = config.load(str(CONFIGS / "quanser_3dof.toml"))
Q0 = quat.normalize((0.96, 0.2, 0.2, -0.1))


@dataclass
class FakeEstimate:
    q: tuple[float, float, float, float]
    omega_rad_s: tuple[float, float, float]
    healthy: bool = True
    rejected_duplicate: int = 0
    rejected_backwards: int = 0
    rejected_outlier: int = 0


@dataclass
class FakeEstimator:
    """Passes the attitude through; rates from a fixed value; outliers on demand."""

    omega: tuple[float, float, float] = (0.0, 0.0, 0.0)
    healthy: bool = True
    outlier_at: set[float] = field(default_factory=set)
    calls: list[object] = field(default_factory=list)
    outliers: int = 0
    resets: int = 0
    q: tuple[float, float, float, float] = quat.IDENTITY

    def update(self, sample: object, t_s: float) -> FakeEstimate:
        self.calls.append(sample)
        if isinstance(sample, AttitudeSample):
            if t_s in self.outlier_at:
                self.outliers += 1
            else:
                self.q = sample.q
        return FakeEstimate(self.q, self.omega, self.healthy, rejected_outlier=self.outliers)

    def reset(self) -> None:
        self.resets += 1


@dataclass(frozen=True)
class FakeStatus:
    s: tuple[float, float, float]
    integral: tuple[float, float, float]
    z: tuple[float, float, float]
    saturated: tuple[bool, bool, bool]
    error_deg: float


@dataclass
class FakeController:
    """tau = gain * (vector part of q) + integral; integral grows by dt each call."""

    gain: float = 1.0
    integral: float = 0.0
    dts: list[float] = field(default_factory=list)
    refs: list[RefSample] = field(default_factory=list)
    nan: bool = False

    def update(self, q, omega_rad_s, ref, dt_s):  # type: ignore[no-untyped-def]
        self.dts.append(dt_s)
        self.refs.append(ref)
        self.integral += dt_s
        if self.nan:
            return (math.nan, 0.0, 0.0), FakeStatus((0,) * 3, (0,) * 3, (0,) * 3, (False,) * 3, 0)
        tau = tuple(self.gain * v + self.integral for v in q[1:])
        st_ = FakeStatus((1.0, 2.0, 3.0), (self.integral,) * 3, (0.0,) * 3, (False, True, False), 5)
        return tau, st_

    def reset(self) -> None:
        self.integral = 0.0


def _pipe(est=None, ctl=None, ref=None, authority=(1.0, 1.0, 1.0)) -> ControlPipeline:
    return ControlPipeline(
        est or FakeEstimator(),
        ctl or FakeController(),
        authority,
        ref or Hold(quat.IDENTITY),
        nominal_dt_s=0.004,
        max_dt_s=0.1,
        norm_tolerance=0.01,
    )


def test_cycle_wires_estimator_controller_allocation():
    ctl = FakeController(gain=2.0)
    p = _pipe(ctl=ctl, authority=(0.5, 1.0, 2.0))
    q = quat.normalize((1.0, 0.1, -0.2, 0.3))
    r = p.on_attitude(AttitudeSample(1.0, q))
    assert r.rejected is None and r.controlled
    dt = 0.004  # first cycle: the nominal period
    tau = tuple(2.0 * v + dt for v in q[1:])
    assert r.tau_nm == pytest.approx(tau)
    want = [max(-1.0, min(1.0, t / a)) for t, a in zip(tau, (0.5, 1.0, 2.0), strict=True)]
    assert r.controls == pytest.approx(want)
    assert r.tau_cmd_nm == pytest.approx(
        [c * a for c, a in zip(want, (0.5, 1.0, 2.0), strict=True)]
    )
    # roll: 2*q_x + dt / 0.5 < 1 not saturated by allocation; pitch saturated by the controller
    assert r.sat_mask & 2
    assert not r.sat_mask & 4


def test_dt_follows_vehicle_time_and_is_capped():
    ctl = FakeController()
    p = _pipe(ctl=ctl)
    for t in (10.0, 10.004, 10.012, 15.0):
        p.on_attitude(AttitudeSample(t, quat.IDENTITY))
    assert ctl.dts == pytest.approx([0.004, 0.004, 0.008, 0.1])


def test_reference_runs_on_mission_time_from_first_controlled_sample():
    ctl = FakeController()
    p = _pipe(ctl=ctl, ref=reference_from_config("step:10,0,0,1.0", CFG))
    for t in (100.0, 100.5, 101.0, 101.5):
        p.on_attitude(AttitudeSample(t, quat.IDENTITY))
    angles = [math.degrees(quat.angle_between(r.q_d, quat.IDENTITY)) for r in ctl.refs]
    assert angles == pytest.approx([0.0, 0.0, 10.0, 10.0])


def test_override_replaces_the_reference():
    ctl = FakeController()
    p = _pipe(ctl=ctl)
    q_d = quat.from_euler(0.2, 0.0, 0.0)
    p.override = RefSample(q_d, (0.1, 0.0, 0.0), (0.0, 0.0, 0.0))
    p.on_attitude(AttitudeSample(1.0, quat.IDENTITY))
    p.override = None
    p.on_attitude(AttitudeSample(1.004, quat.IDENTITY))
    assert ctl.refs[0].q_d == q_d and ctl.refs[0].omega_d_rad_s == (0.1, 0.0, 0.0)
    assert ctl.refs[1].q_d == quat.IDENTITY


@pytest.mark.parametrize(
    ("sample", "why"),
    [
        (AttitudeSample(2.0, (math.nan, 0.0, 0.0, 0.0)), REJECT_NAN),
        (AttitudeSample(math.nan, quat.IDENTITY), REJECT_NAN),
        (AttitudeSample(2.0, (math.inf, 0.0, 0.0, 0.0)), REJECT_NAN),
        (AttitudeSample(2.0, (1.02, 0.0, 0.0, 0.0)), REJECT_NORM),
        (AttitudeSample(2.0, (0.0, 0.0, 0.0, 0.0)), REJECT_NORM),
        (AttitudeSample(0.5, quat.IDENTITY), REJECT_BACKWARDS),
        (AttitudeSample(1.0, quat.IDENTITY), REJECT_DUPLICATE),
    ],
)
def test_invalid_samples_are_rejected_and_change_nothing(sample, why):
    est, ctl = FakeEstimator(), FakeController()
    p = _pipe(est=est, ctl=ctl)
    good = p.on_attitude(AttitudeSample(1.0, quat.normalize((1.0, 0.1, 0.0, 0.0))))
    n_est, n_ctl = len(est.calls), len(ctl.dts)
    r = p.on_attitude(sample)
    assert r.rejected == why and why in GATE_REASONS
    assert not r.controlled
    assert r.controls == good.controls  # the last command, finite
    assert len(est.calls) == n_est and len(ctl.dts) == n_ctl
    # the next good sample is controlled normally, dt from the last good one
    r2 = p.on_attitude(AttitudeSample(1.004, quat.IDENTITY))
    assert r2.rejected is None and ctl.dts[-1] == pytest.approx(0.004)


def test_norm_within_tolerance_is_accepted():
    p = _pipe()
    assert p.on_attitude(AttitudeSample(1.0, (1.009, 0.0, 0.0, 0.0))).rejected is None
    assert p.on_attitude(AttitudeSample(1.004, (0.991, 0.0, 0.0, 0.0))).rejected is None


def test_estimator_outlier_is_flagged_but_flown_on_its_prediction():
    est = FakeEstimator(outlier_at={1.004})
    ctl = FakeController()
    p = _pipe(est=est, ctl=ctl)
    p.on_attitude(AttitudeSample(1.0, quat.IDENTITY))
    r = p.on_attitude(AttitudeSample(1.004, quat.normalize((1.0, 0.5, 0.0, 0.0))))
    assert r.rejected == REJECT_ESTIMATOR and REJECT_ESTIMATOR not in GATE_REASONS
    assert r.controlled and len(ctl.dts) == 2
    assert r.estimate.q == quat.IDENTITY  # the estimator's own value, not the outlier


def test_unhealthy_estimate_gives_zero_and_resets_controller():
    est = FakeEstimator()
    ctl = FakeController()
    p = _pipe(est=est, ctl=ctl)
    p.on_attitude(AttitudeSample(1.0, quat.normalize((1.0, 0.3, 0.0, 0.0))))
    assert ctl.integral > 0
    est.healthy = False
    r = p.on_attitude(AttitudeSample(1.004, quat.normalize((1.0, 0.3, 0.0, 0.0))))
    assert r.controls == (0.0, 0.0, 0.0) and ctl.integral == 0.0


def test_nonfinite_torque_is_never_passed_on():
    ctl = FakeController(nan=True)
    p = _pipe(ctl=ctl)
    r = p.on_attitude(AttitudeSample(1.0, quat.IDENTITY))
    assert r.rejected == REJECT_OUTPUT
    assert r.controls == (0.0, 0.0, 0.0)


def test_observe_updates_estimate_only_and_resets_keep_reference_clock():
    est, ctl = FakeEstimator(), FakeController()
    p = _pipe(est=est, ctl=ctl)
    r = p.observe(AttitudeSample(1.0, quat.IDENTITY))
    assert not r.controlled and r.controls == (0.0, 0.0, 0.0) and ctl.dts == []
    p.on_attitude(AttitudeSample(1.004, quat.IDENTITY))
    assert p.t0_s == 1.004
    p.reset()
    assert est.resets == 1 and ctl.integral == 0.0
    # after reset the gate accepts a restarted vehicle clock; the mission clock is kept
    assert p.on_attitude(AttitudeSample(0.5, quat.IDENTITY)).rejected is None
    assert p.t0_s == 1.004
    assert ctl.dts[-1] == pytest.approx(0.004)


def test_gyro_gate():
    est = FakeEstimator()
    p = _pipe(est=est)
    assert p.on_gyro(GyroSample(1.0, (0.1, 0.0, 0.0))) is None
    assert p.on_gyro(GyroSample(1.0, (0.1, 0.0, 0.0))) == REJECT_DUPLICATE
    assert p.on_gyro(GyroSample(0.9, (0.1, 0.0, 0.0))) == REJECT_BACKWARDS
    assert p.on_gyro(GyroSample(1.1, (math.nan, 0.0, 0.0))) == REJECT_NAN
    assert len(est.calls) == 1


@given(
    st.lists(
        st.tuples(
            st.one_of(st.floats(0, 10, width=32), st.just(math.nan), st.just(math.inf)),
            st.one_of(st.floats(0.97, 1.03), st.just(math.nan)),
            st.floats(-1, 1),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_gate_never_lets_through_what_it_promises_to_reject(items):
    g = SampleGate(0.01)
    last = -math.inf
    accepted = 0
    for t, scale, a in items:
        u = quat.normalize((1.0, a, 0.1, 0.0))
        q = (u[0] * scale, u[1] * scale, u[2] * scale, u[3] * scale)
        why = g.check_attitude(AttitudeSample(t, q))
        n = math.sqrt(sum(x * x for x in q))
        ok = math.isfinite(t) and math.isfinite(n) and abs(n - 1.0) <= 0.01 and t > last
        assert (why is None) == ok
        if ok:
            last = t
            accepted += 1


def _real_loop(seconds: float, seed: int) -> list[tuple[float, ...]]:
    from qst_mav.sitl.plant import Plant

    plant = Plant.from_config(CFG, np.random.default_rng(seed))
    plant.set_state(CFG.experiment.initial_attitude, (0.0, 0.0, 0.0))
    p = ControlPipeline.from_config(CFG, reference_from_config("hold", CFG))
    out = []
    for _ in range(int(seconds * CFG.link.attitude_rate_hz)):
        r = p.on_attitude(plant.measure_attitude())
        assert all(math.isfinite(c) and -1.0 <= c <= 1.0 for c in r.controls)
        plant.command_controls(r.controls)
        plant.advance(1.0 / CFG.link.attitude_rate_hz)
        out.append((*r.controls, math.degrees(quat.angle_between(plant.q, quat.IDENTITY))))
    return out


def test_real_stages_are_deterministic_and_stabilise_in_process():
    a = _real_loop(6.0, seed=3)
    b = _real_loop(6.0, seed=3)
    assert a == b  # bit for bit: no clock, no hidden randomness
    err = [row[3] for row in a]
    assert err[0] > 30.0
    # From 34.7 deg: under 1.5 deg from 4 s on, 0.6 deg from 5 s on (settling set by lambda)
    assert max(err[int(4.0 * 250) :]) < 1.5 and max(err[int(5.0 * 250) :]) < 0.6


class TorqueEstimator(FakeEstimator):
    """A fake estimator that also takes torque commands, recording them."""

    def __init__(self) -> None:
        super().__init__()
        self.commands: list[tuple[tuple[float, float, float], float]] = []

    def command_torque(self, tau_nm, t_s):  # type: ignore[no-untyped-def]
        self.commands.append((tuple(tau_nm), t_s))


def test_estimator_hears_the_commanded_torque_and_when_none_is_applied():
    est = TorqueEstimator()
    p = _pipe(est=est, ctl=FakeController(gain=2.0), authority=(0.5, 1.0, 2.0))
    q = quat.normalize((1.0, 0.1, -0.2, 0.3))
    r = p.on_attitude(AttitudeSample(1.0, q))
    assert est.commands == [(r.tau_cmd_nm, 1.0)]  # after saturation, at the sample's time
    p.on_attitude(AttitudeSample(1.0, q))  # a duplicate: the vehicle keeps the last command
    assert len(est.commands) == 1
    p.reset_controller()  # disarmed: nothing applied from the next sample on
    p.observe(AttitudeSample(1.004, q))
    p.observe(AttitudeSample(1.008, q))
    assert est.commands[1:] == [((0.0, 0.0, 0.0), 1.004)]
    p.reset()  # a reset estimator knows no torque: nothing to tell it until control resumes
    p.observe(AttitudeSample(1.012, q))
    assert len(est.commands) == 2


def test_torque_feedback_is_what_quiets_the_rig():
    """The same loop without the estimator's torque input, for the record: rates from the
    encoders alone leave a limit cycle of degrees (and outlier rejections)."""
    from qst_mav.sitl.plant import Plant

    plant = Plant.from_config(CFG, np.random.default_rng(3))
    plant.set_state(CFG.experiment.initial_attitude, (0.0, 0.0, 0.0))
    p = ControlPipeline.from_config(CFG, reference_from_config("hold", CFG))
    p._command_torque = None  # as an estimator without the optional input
    err = []
    for _ in range(6 * 250):
        r = p.on_attitude(plant.measure_attitude())
        plant.command_controls(r.controls)
        plant.advance(0.004)
        err.append(math.degrees(quat.angle_between(plant.q, quat.IDENTITY)))
    with_torque = [row[3] for row in _real_loop(6.0, seed=3)]
    assert max(err[1250:]) > 3.0 * max(with_torque[1250:])
