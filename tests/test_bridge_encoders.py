"""Encoder counts to the attitude quaternion (ZYX gimbal order), range checks, rate filter."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, quat
from qst_mav.bridge.encoders import EncoderGeometry, GimbalRateFilter, body_rates_from_euler_rates
from qst_mav.sitl.plant import attitude_from_encoder_counts, encoder_counts

N = 8192
RES = 2 * math.pi / N
counts = st.integers(-N // 4 + 1, N // 4 - 1)  # within +/-90 deg: ZYX is unique there


@pytest.fixture(scope="module")
def cfg():
    return config.load(str(CONFIGS / "quanser_3dof.toml"))


def test_geometry_from_the_rig_config(cfg):
    g = EncoderGeometry.from_config(cfg)
    assert g.counts_per_rev == 8192
    assert g.sign == (1, 1, 1)
    assert g.pitch_limit_rad == pytest.approx(math.radians(37.5 + 2.0))
    assert g.roll_limit_rad == pytest.approx(math.radians(37.5 + 2.0))
    assert g.rad_per_count == pytest.approx(math.radians(0.0439453125))


def test_bad_geometry_settings_are_named(cfg):
    from dataclasses import replace

    bad = replace(cfg, bridge=replace(cfg.bridge, encoder_sign=(1.0, 0.5, 1.0)))
    with pytest.raises(config.ConfigError, match=r"bridge.encoder_sign.*pitch"):
        EncoderGeometry.from_config(bad)
    none = replace(cfg, sensors=replace(cfg.sensors, encoder_counts_per_rev=0))
    with pytest.raises(config.ConfigError, match="encoder_counts_per_rev"):
        EncoderGeometry.from_config(none)


def test_yaw_is_the_vertical_shaft():
    g = EncoderGeometry(N)
    q = g.attitude((N // 8, 0, 0))  # 45 deg of yaw
    assert q == pytest.approx((math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)))
    # The nose (body x) turns right in NED (towards +y, east).
    nose = quat.rotate(q, (1.0, 0.0, 0.0))
    assert nose == pytest.approx((math.sqrt(0.5), math.sqrt(0.5), 0.0))


def test_pitch_rides_on_yaw_and_roll_on_pitch():
    """ZYX: q = q_z(yaw) q_y(pitch) q_x(roll), yaw outermost."""
    g = EncoderGeometry(N)
    yaw, pitch, roll = N // 4, N // 36, N // 24  # 90, 10, 15 deg
    q = g.attitude((yaw, pitch, roll))
    qz = quat.from_rotvec((0.0, 0.0, yaw * RES))
    qy = quat.from_rotvec((0.0, pitch * RES, 0.0))
    qx = quat.from_rotvec((roll * RES, 0.0, 0.0))
    assert q == pytest.approx(quat.mul(quat.mul(qz, qy), qx), abs=1e-12)
    # Nose up by the pitch angle, pointing east after 90 deg of yaw: NED z is down.
    nose = quat.rotate(q, (1.0, 0.0, 0.0))
    p = pitch * RES
    assert nose == pytest.approx((0.0, math.cos(p), -math.sin(p)), abs=1e-12)


@given(counts, counts, counts)
def test_same_attitude_as_the_sitl_encoders(y, p, r):
    """The bridge and the SITL agree on what three counts mean."""
    g = EncoderGeometry(N)
    assert g.attitude((y, p, r)) == pytest.approx(
        attitude_from_encoder_counts(y, p, r, N), abs=1e-12
    )
    # And the SITL's quantizer returns the counts of that attitude.
    assert encoder_counts(g.attitude((y, p, r)), N) == (y, p, r)


@given(counts, counts, counts, st.sampled_from([(1, 1, 1), (-1, 1, -1), (1, -1, 1)]))
def test_counts_and_angles_round_trip_with_signs(y, p, r, sign):
    g = EncoderGeometry(N, sign=sign)
    assert g.counts(*g.angles((y, p, r))) == (y, p, r)
    yaw, pitch, roll = g.angles((y, p, r))
    assert (yaw, pitch, roll) == pytest.approx(
        (sign[0] * y * RES, sign[1] * p * RES, sign[2] * r * RES)
    )


@given(st.floats(-math.pi, math.pi), st.floats(-1.2, 1.2), st.floats(-math.pi, math.pi))
def test_quantization_error_is_at_most_half_a_count_per_axis(yaw, pitch, roll):
    q = quat.from_euler(roll, pitch, yaw)
    c = encoder_counts(q, N)
    qq = EncoderGeometry(N).attitude(c)
    # Three independent half-count errors bound the rotation between them.
    assert quat.angle_between(q, qq) <= 3 * 0.5 * RES + 1e-9


def test_range_fault_beyond_hard_stop_plus_margin():
    lim = math.radians(39.5)
    g = EncoderGeometry(N, pitch_limit_rad=lim, roll_limit_rad=lim)
    inside = round(math.radians(39.4) / RES)
    outside = round(math.radians(39.6) / RES)
    assert g.range_fault((5 * N, inside, -inside)) is None  # yaw turns freely
    msg = g.range_fault((0, -outside, 0))
    assert msg is not None and "pitch" in msg and "-39.6" in msg
    msg = g.range_fault((0, 0, outside))
    assert msg is not None and "roll" in msg
    assert EncoderGeometry(N).range_fault((0, N // 2, N // 2)) is None  # free body: no limits


def test_body_rates_from_euler_rates_match_the_quaternion_kinematics():
    roll, pitch, yaw = 0.3, -0.4, 1.0
    rd, pd, yd = 0.5, -0.2, 0.8
    w = body_rates_from_euler_rates(roll, pitch, rd, pd, yd)
    h = 1e-6
    q0 = quat.from_euler(roll, pitch, yaw)
    q1 = quat.from_euler(roll + rd * h, pitch + pd * h, yaw + yd * h)
    qd = tuple((b - a) / h for a, b in zip(q0, q1, strict=True))
    assert w == pytest.approx(quat.omega_from_qdot(q0, qd), abs=1e-5)


def test_rate_filter_follows_a_quantized_ramp():
    """Yaw at 1 rad/s and pitch at -0.5 rad/s read through 8192-count encoders at 500 Hz."""
    f = GimbalRateFilter()
    dt = 0.002
    w = (0.0, 0.0, 0.0)
    for k in range(400):
        t = k * dt
        yaw = round(1.0 * t / RES) * RES
        pitch = round(-0.5 * t / RES) * RES
        w = f.update(t, yaw, pitch, 0.0)
    pitch = -0.5 * 399 * dt
    expect = body_rates_from_euler_rates(0.0, pitch, 0.0, -0.5, 1.0)
    assert w == pytest.approx(expect, abs=0.05)


def test_rate_filter_restarts_after_a_gap():
    f = GimbalRateFilter()
    f.update(0.0, 0.0, 0.0, 0.0)
    f.update(0.002, 0.01, 0.0, 0.0)
    assert f.update(5.0, 3.0, 0.0, 0.0) == (0.0, 0.0, 0.0)  # a 5 s gap is no derivative
