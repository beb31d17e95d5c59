import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import allocation, config

QUANSER = config.load(str(CONFIGS / "quanser_3dof.toml"))
PAPER = config.load(str(CONFIGS / "paper.toml"))
torque = st.floats(-3.0, 3.0, allow_nan=False)


@given(st.floats(-1.1, 1.1), st.floats(-1.1, 1.1), st.floats(-0.34, 0.34))
def test_quanser_round_trip_inside_authority(r, p, y):
    m = allocation.QuanserMixer(QUANSER.actuators)
    # Inside the feasible set (roll/pitch use at most 90 % of the head room, yaw is small).
    r, p = 0.9 * r * 22 / 24, 0.9 * p * 22 / 24
    y = y * 0.05
    a = m.allocate((r, p, y))
    assert not a.saturated
    assert a.achieved_nm == pytest.approx((r, p, y), abs=1e-9)
    assert m.torques(a.commands) == pytest.approx((r, p, y), abs=1e-9)


@given(torque, torque, torque)
def test_quanser_limits_and_priority(r, p, y):
    m = allocation.QuanserMixer(QUANSER.actuators)
    a = m.allocate((r, p, y))
    assert all(abs(v) <= 24.0 + 1e-9 for v in a.commands)
    # Roll and pitch are never given up for yaw: they are what they would be with no yaw demand.
    b = m.allocate((r, p, 0.0))
    assert a.achieved_nm[0] == pytest.approx(b.achieved_nm[0], abs=1e-9)
    assert a.achieved_nm[1] == pytest.approx(b.achieved_nm[1], abs=1e-9)
    # Yaw keeps its sign and never exceeds the demand.
    assert a.achieved_nm[2] * y >= -1e-12 and abs(a.achieved_nm[2]) <= abs(y) + 1e-9


def test_quanser_signs_and_bias():
    m = allocation.QuanserMixer(QUANSER.actuators)
    vf, vb, vl, vr = m.allocate((0.0, 0.0, 0.0)).commands
    assert (vf, vb, vl, vr) == (2.0, 2.0, 2.0, 2.0)
    vf, vb, vl, vr = m.allocate((0.0, 0.5, 0.0)).commands
    assert vf > vb  # nose up: front pushes harder
    vf, vb, vl, vr = m.allocate((0.5, 0.0, 0.0)).commands
    assert vl > vr  # right arm down: left pushes harder


@given(torque, torque, st.floats(-0.5, 0.5))
def test_rotor_model_limits_and_round_trip(r, p, y):
    m = allocation.RotorMixer(PAPER.actuators)
    thrust = PAPER.plant.mass_kg * 9.81
    a = m.allocate((r, p, y), thrust)
    assert all(-1e-6 <= w <= m.speed_sq_max + 1e-6 for w in a.commands)
    tau, _ = m.torques(a.commands)
    assert tau == pytest.approx(a.achieved_nm, abs=1e-9)
    small = m.allocate((0.01 * r, 0.01 * p, 0.001 * y), thrust)
    assert not small.saturated
    assert small.achieved_nm == pytest.approx((0.01 * r, 0.01 * p, 0.001 * y), abs=1e-9)
    assert m.torques(small.commands)[1] == pytest.approx(thrust)


def test_rotor_steady_state_voltage_positive_and_growing():
    m = allocation.RotorMixer(PAPER.actuators)
    v1, v2 = m.steady_state_voltage(500.0), m.steady_state_voltage(1500.0)
    assert 0 < v1 < v2


@given(torque, torque, torque)
def test_controls_normalization(r, p, y):
    lim = config.actuator_torque_authority(QUANSER.actuators)
    c, sat = allocation.to_controls((r, p, y), lim)
    assert all(-1.0 <= x <= 1.0 for x in c)
    for t, a, s, x in zip((r, p, y), lim, sat, c, strict=True):
        assert s == (abs(t) > a)
        if not s:
            assert math.isclose(x * a, t, abs_tol=1e-12)
    assert allocation.from_controls(c, lim) == pytest.approx(
        tuple(max(-a, min(a, t)) for t, a in zip((r, p, y), lim, strict=True))
    )


# ---- priority, reachability and bias (issue 3 review) -------------------------------------

volts = st.floats(-24.0, 24.0)


@given(volts, volts, volts, volts)
def test_quanser_every_achievable_torque_is_allocated_exactly(vf, vb, vl, vr):
    # Whatever four in-range voltages can make, the mixer makes without calling it saturated.
    m = allocation.QuanserMixer(QUANSER.actuators)
    tau = m.torques((vf, vb, vl, vr))
    a = m.allocate(tau)
    assert a.achieved_nm == pytest.approx(tau, abs=1e-9)
    assert all(abs(v) <= 24.0 + 1e-9 for v in a.commands)


@given(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1))
def test_rotor_every_achievable_torque_is_allocated_exactly(a1, a2, a3, a4):
    m = allocation.RotorMixer(PAPER.actuators)
    w = tuple(x * m.speed_sq_max for x in (a1, a2, a3, a4))
    tau, _ = m.torques(w)
    a = m.allocate(tau, PAPER.plant.mass_kg * 9.81)
    assert a.achieved_nm == pytest.approx(tau, abs=1e-9)
    assert all(-1e-6 <= x <= m.speed_sq_max + 1e-6 for x in a.commands)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_full_authority_is_reachable_and_normalization_agrees(axis):
    lim = config.actuator_torque_authority(QUANSER.actuators)
    m = allocation.QuanserMixer(QUANSER.actuators)
    for sign in (1.0, -1.0):
        c = [0.0, 0.0, 0.0]
        c[axis] = sign
        tau = allocation.from_controls(tuple(c), lim)
        a = m.allocate(tau)
        assert not a.saturated
        assert a.achieved_nm == pytest.approx(tau, abs=1e-9)
        tau_over = list(tau)
        tau_over[axis] *= 1.01
        over = m.allocate(tuple(tau_over))
        assert over.saturated
        assert over.achieved_nm[axis] == pytest.approx(tau[axis], abs=1e-9)
    r = allocation.RotorMixer(PAPER.actuators)
    rlim = config.actuator_torque_authority(PAPER.actuators)
    tau = [0.0, 0.0, 0.0]
    tau[axis] = rlim[axis]
    ra = r.allocate(tuple(tau), PAPER.plant.mass_kg * 9.81)
    assert not ra.saturated and ra.achieved_nm == pytest.approx(tuple(tau), abs=1e-9)


@given(torque, torque, torque)
def test_quanser_bias_is_kept_when_feasible_and_yaw_never_distorts_roll_pitch(r, p, y):
    m = allocation.QuanserMixer(QUANSER.actuators)
    a = m.allocate((r, p, y))
    vf, vb, vl, vr = a.commands
    lk, kt = m.arm * m.kf, m.kt
    a_r, a_p, yy = r / (2 * lk), p / (2 * lk), y / (2 * kt)
    # with the bias fixed: c_lr = 2 + y/2, c_fb = 2 - y/2, each pair within +/-24 V
    if abs(2 + yy / 2) + abs(a_r) <= 24 and abs(2 - yy / 2) + abs(a_p) <= 24:
        assert (vf + vb + vl + vr) / 4 == pytest.approx(2.0, abs=1e-9)
        assert not a.saturated
    for t, got in zip((r, p, y), a.achieved_nm, strict=True):
        assert got * t >= -1e-12 and abs(got) <= abs(t) + 1e-9


def test_throttle():
    assert allocation.max_thrust_n(QUANSER.actuators) == pytest.approx(4 * 0.1188 * 24)
    assert allocation.to_throttle(-1.0, 10.0) == 0.0
    assert allocation.to_throttle(5.0, 10.0) == 0.5
    assert allocation.to_throttle(50.0, 10.0) == 1.0
    assert allocation.to_throttle(5.0, 0.0) == 0.0
