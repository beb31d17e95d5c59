"""The SITL plant in-process: dynamics against physics and scipy, actuators, hard stops,
disturbances, sensors and encoder quantization. No sockets, no clock."""

from __future__ import annotations

import copy
import math
import os
import struct
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from qst_mav import quat
from qst_mav.allocation import QuanserMixer, from_controls
from qst_mav.config import Config, load_dict
from qst_mav.sitl.plant import (
    LOG_COLUMNS,
    OMEGA,
    BodyParams,
    Plant,
    Q,
    attitude_from_encoder_counts,
    encoder_counts,
    f,
    quantize_angle,
    quantize_attitude,
)
from qst_mav.sitl.plant.sensors import rotated

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def raw(name: str) -> dict[str, Any]:
    return tomllib.loads((CONFIGS / f"{name}.toml").read_text())


def make(name: str, **sections: dict[str, Any]) -> Config:
    """A shipped config with some keys replaced (sections merged key by key)."""
    d = copy.deepcopy(raw(name))
    for sec, vals in sections.items():
        d.setdefault(sec, {}).update(vals)
    return load_dict(d, f"{name}+test")


def quiet_free_body(
    inertia: tuple[float, float, float], omega0: tuple[float, float, float]
) -> Plant:
    cfg = make(
        "free_body",
        plant={"inertia_kg_m2": list(inertia), "initial_rate_rad_s": list(omega0)},
        sensors={
            "gyro_noise_density": 0.0,
            "gyro_bias_random_walk": 0.0,
            "attitude_noise_rad": 0.0,
        },
    )
    return Plant.from_config(cfg, np.random.default_rng(0))


def momentum_and_energy(p: Plant) -> tuple[np.ndarray, float]:
    j = np.array([p.params.jx, p.params.jy, p.params.jz])
    w = np.array(p.omega_rad_s)
    h_body = j * w
    h_ned = np.array(quat.rotate(p.q, tuple(h_body)))  # inertial frame: conserved
    return h_ned, 0.5 * float(w @ (j * w))


# ---- dynamics ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("inertia", "omega0"),
    [
        ((0.0552, 0.0552, 0.110), (1.0, -0.5, 2.0)),
        ((0.05, 0.08, 0.11), (0.3, 2.5, -0.4)),  # near the unstable middle axis
        ((0.02, 0.07, 0.13), (3.0, 0.2, 1.5)),
    ],
)
def test_torque_free_conserves_momentum_and_energy(inertia, omega0):
    """Over 10 s, |H_ned| and kinetic energy are conserved to 1e-6 relative (RK4 at 1 ms)."""
    p = quiet_free_body(inertia, omega0)
    h0, e0 = momentum_and_energy(p)
    p.advance(10.0)
    assert p.steps == 10_000
    h1, e1 = momentum_and_energy(p)
    assert np.linalg.norm(h1 - h0) / np.linalg.norm(h0) < 1e-6
    assert abs(e1 - e0) / e0 < 1e-6
    assert abs(quat.norm(p.q) - 1.0) < 1e-12


def test_axisymmetric_precession_matches_the_analytic_solution():
    """J = (a, a, c): omega_z is constant and (omega_x, omega_y) turns at Omega = (c-a)/a wz."""
    a, c = 0.0552, 0.110
    w0 = (0.8, -0.3, 2.0)
    p = quiet_free_body((a, a, c), w0)
    big_omega = (c - a) / a * w0[2]
    for _ in range(5):
        p.advance(1.0)
        t = p.t_s
        wx = w0[0] * math.cos(big_omega * t) - w0[1] * math.sin(big_omega * t)
        wy = w0[0] * math.sin(big_omega * t) + w0[1] * math.cos(big_omega * t)
        assert p.omega_rad_s == pytest.approx((wx, wy, w0[2]), abs=1e-9)


def test_asymmetric_body_matches_a_tight_scipy_solution():
    """Euler's equations plus eq 6 kinematics, solved by scipy at rtol 1e-12, agree with the
    plant's RK4 to 1e-7 on omega and 1e-7 on q over 8 s."""
    params = BodyParams(0.03, 0.07, 0.11)
    w0 = (1.2, 0.4, -2.2)
    p = quiet_free_body((params.jx, params.jy, params.jz), w0)
    q0 = p.q

    def rhs(t: float, x: np.ndarray) -> list[float]:
        return list(f(t, tuple(x), (0.0, 0.0, 0.0), params))

    ts = [2.0, 4.0, 6.0, 8.0]
    sol = solve_ivp(rhs, (0.0, 8.0), [*q0, *w0], t_eval=ts, rtol=1e-12, atol=1e-12, method="DOP853")
    assert sol.success
    for i, _t in enumerate(ts):
        p.advance(2.0)
        ref = sol.y[:, i]
        qref = ref[Q] / np.linalg.norm(ref[Q])
        assert p.omega_rad_s == pytest.approx(tuple(ref[OMEGA]), abs=1e-7)
        assert quat.angle_between(p.q, tuple(qref)) < 1e-7


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_constant_torque_about_one_axis(axis):
    """About a principal axis: omega = u t / J and the angle is u t^2 / (2 J), exactly."""
    cfg = make("free_body", actuators={"time_constant_s": 0.0, "torque_limit_nm": [1.0, 1.0, 1.0]})
    p = Plant.from_config(cfg, np.random.default_rng(0))
    p.set_state(quat.IDENTITY, (0.0, 0.0, 0.0))
    c = [0.0, 0.0, 0.0]
    c[axis] = 0.05
    p.command_controls(c)
    p.advance(0.5)
    j = cfg.plant.inertia_kg_m2[axis]
    w = [0.0, 0.0, 0.0]
    w[axis] = 0.05 / j * 0.5
    assert p.omega_rad_s == pytest.approx(tuple(w), abs=1e-12)
    assert quat.to_rotvec(p.q)[axis] == pytest.approx(0.05 / j * 0.25 / 2.0, rel=1e-9)


def test_advance_carries_remainders_and_counts_steps():
    p = quiet_free_body((0.05, 0.05, 0.1), (0.0, 0.0, 0.0))
    taken = [p.advance(1.0 / 300.0) for _ in range(300)]  # 3.33 steps each
    assert sum(taken) == 1000
    assert set(taken) == {3, 4}
    assert p.t_s == pytest.approx(1.0, abs=1e-12)


# ---- actuators --------------------------------------------------------------------------------


def test_quanser_motor_lag_and_forward_model():
    cfg = make("quanser_3dof", disturbance={"pulses": []})
    p = Plant.from_config(cfg, np.random.default_rng(0))
    c = (0.3, -0.2, 0.5)
    p.command_controls(c)
    expected_v = QuanserMixer(cfg.actuators).allocate(from_controls(c, p.authority_nm))
    assert p.voltages_v == pytest.approx(expected_v.commands)
    # The torque held over step k is the lagged forward model: 1 - exp(-k h / T) of the
    # achieved torque (all four motors start at 0 V, and the torque is linear in voltage).
    tau_final = expected_v.achieved_nm
    h, tc = cfg.plant.step_s, cfg.actuators.time_constant_s
    for k in range(1, 11):
        p.step()
        frac = 1.0 - math.exp(-k * h / tc)
        assert p.applied_torque_nm == pytest.approx(tuple(frac * t for t in tau_final), rel=1e-9)
    p.set_state(quat.IDENTITY, (0.0, 0.0, 0.0))
    for _ in range(200):  # 40 time constants: settled
        p.step()
    assert p.applied_torque_nm == pytest.approx(tau_final, rel=1e-9)
    assert tau_final == pytest.approx(from_controls(c, p.authority_nm), rel=1e-9)


def test_ideal_actuators_saturate_and_motors_off_zeroes():
    cfg = make("free_body", actuators={"time_constant_s": 0.0, "torque_limit_nm": [2.0, 1.0, 0.5]})
    p = Plant.from_config(cfg, np.random.default_rng(0))
    p.command_controls((1.0, -1.0, 1.0))
    p.step()
    assert p.applied_torque_nm == pytest.approx((2.0, -1.0, 0.5))
    assert p.voltages_v == (0.0, 0.0, 0.0, 0.0)
    p.motors_off()
    p.step()
    assert p.applied_torque_nm == (0.0, 0.0, 0.0)


def test_rotor_actuators_reach_the_mixer_torque():
    cfg = make("paper")
    p = Plant.from_config(cfg, np.random.default_rng(0))
    c = (0.05, -0.05, 0.1)
    p.command_controls(c)
    for _ in range(200):
        p.step()
    assert p.applied_torque_nm == pytest.approx(p.commanded_torque_nm, rel=1e-6)
    assert p.commanded_torque_nm == pytest.approx(from_controls(c, p.authority_nm), rel=1e-6)
    assert all(v > 0.0 for v in p.voltages_v)


@pytest.mark.parametrize(
    "bad", [(math.nan, 0.0, 0.0), (0.0, 1.5, 0.0), (0.0, 0.0, -1.01), (math.inf, 0.0, 0.0)]
)
def test_bad_controls_raise_and_change_nothing(bad):
    p = Plant.from_config(make("quanser_3dof"), np.random.default_rng(0))
    p.command_controls((0.1, 0.1, 0.1))
    before = (p.commanded_torque_nm, p.voltages_v)
    with pytest.raises(ValueError, match=r"-1\.\.1"):
        p.command_controls(bad)
    assert (p.commanded_torque_nm, p.voltages_v) == before


# ---- mechanics --------------------------------------------------------------------------------


def test_hard_stops_hold_the_body_and_report_contact():
    cfg = make("quanser_3dof", disturbance={"pulses": []})
    lim = cfg.plant.hard_stop_pitch_rad
    assert lim is not None
    p = Plant.from_config(cfg, np.random.default_rng(0))
    p.set_state(quat.IDENTITY, (0.0, 0.0, 0.0))
    p.command_controls((0.0, 1.0, 0.0))
    contact_steps = 0
    for _ in range(1500):
        p.step()
        _, pitch, _ = quat.to_euler(p.q)
        assert pitch <= lim + 1e-12
        if p.stop_contact[1]:
            contact_steps += 1
            assert p.stop_contact == (0, 1)
            assert p.omega_rad_s[1] == pytest.approx(0.0, abs=1e-9)  # inelastic
    assert contact_steps > 500
    assert quat.to_euler(p.q)[1] == pytest.approx(lim, abs=1e-9)
    # Pushing the other way leaves the stop and reaches both lower ones.
    p.command_controls((-1.0, -1.0, 0.0))
    lim_r = cfg.plant.hard_stop_roll_rad
    assert lim_r is not None
    seen = set()
    for _ in range(600):
        p.step()
        roll, pitch, _ = quat.to_euler(p.q)
        assert -lim_r - 1e-12 <= roll and -lim - 1e-12 <= pitch <= lim + 1e-12
        seen.add(p.stop_contact)
        if p.stop_contact == (-1, -1):
            assert (roll, pitch) == pytest.approx((-lim_r, -lim), abs=1e-9)
            assert p.log_values(True)[LOG_COLUMNS.index("stop_roll")] == -1
    assert (-1, 0) in seen and (-1, -1) in seen


def test_free_body_has_no_stops():
    cfg = make("free_body", actuators={"time_constant_s": 0.0})
    p = Plant.from_config(cfg, np.random.default_rng(0))
    p.set_state(quat.IDENTITY, (0.0, 0.0, 0.0))
    p.command_controls((0.0, 0.05, 0.0))
    p.advance(1.0)
    assert quat.to_euler(p.q)[1] > math.radians(45.0)
    assert p.stop_contact == (0, 0)


# ---- disturbances -----------------------------------------------------------------------------


def test_scheduled_pulses_and_constant_disturbance():
    cfg = make(
        "quanser_3dof",
        disturbance={
            "constant_nm": [0.01, 0.0, -0.02],
            "pulses": [
                {"t_s": 0.1, "axis": "pitch", "magnitude_nm": 0.3, "duration_s": 0.05},
                {"t_s": 0.2, "axis": "roll+pitch", "magnitude_nm": -0.2, "duration_s": 0.1},
            ],
        },
    )
    p = Plant.from_config(cfg, np.random.default_rng(0))
    seen: dict[float, tuple[float, float, float]] = {}
    for _ in range(400):
        t = p.t_s  # the disturbance held over [t, t + h)
        p.step()
        seen[round(t, 6)] = p.disturbance_nm
    assert seen[0.05] == pytest.approx((0.01, 0.0, -0.02))
    assert seen[0.1] == pytest.approx((0.01, 0.3, -0.02))
    assert seen[0.149] == pytest.approx((0.01, 0.3, -0.02))
    assert seen[0.15] == pytest.approx((0.01, 0.0, -0.02))
    assert seen[0.25] == pytest.approx((-0.19, -0.2, -0.02))
    assert seen[0.3] == pytest.approx((0.01, 0.0, -0.02))


def test_random_disturbance_is_seeded_with_the_configured_std():
    cfg = make("free_body", disturbance={"random_std_nm": 0.05, "random_bandwidth_hz": 20.0})

    def run(seed: int) -> np.ndarray:
        p = Plant.from_config(cfg, np.random.default_rng(seed))
        out = []
        for _ in range(40_000):
            p.step()
            out.append(p.disturbance_nm)
        return np.array(out)

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    # 40 s at 20 Hz bandwidth: ~800 correlation times per axis, std known to ~5 %.
    assert np.std(a, axis=0) == pytest.approx([0.05, 0.05, 0.05], rel=0.12)
    assert abs(float(np.mean(a))) < 0.01


# ---- sensors ----------------------------------------------------------------------------------


def test_gyro_white_noise_matches_the_density():
    n_density = 0.002
    cfg = make(
        "free_body",
        sensors={"gyro_noise_density": n_density, "gyro_bias_random_walk": 0.0,
                 "gyro_initial_bias_rad_s": [0.01, -0.02, 0.03], "imu_rate_hz": 250.0},
    )  # fmt: skip
    p = Plant.from_config(cfg, np.random.default_rng(3))
    g = np.array([p.measure_gyro().omega_rad_s for _ in range(20_000)])
    sigma = n_density * math.sqrt(250.0)
    # std of a std estimate with 20000 samples is 0.5 %; mean error sigma / sqrt(N).
    assert np.std(g, axis=0) == pytest.approx([sigma] * 3, rel=0.03)
    assert np.mean(g, axis=0) == pytest.approx([0.01, -0.02, 0.03], abs=4 * sigma / math.sqrt(2e4))


def test_gyro_bias_random_walk_matches_the_density():
    b_rw = 0.003
    cfg = make("free_body", sensors={"gyro_noise_density": 0.0, "gyro_bias_random_walk": b_rw})
    p = Plant.from_config(cfg, np.random.default_rng(4))
    biases = []
    for _ in range(20_000):
        p.advance(0.004)
        biases.append(p.measure_gyro().omega_rad_s)  # the body is at rest: reading = bias
    inc = np.diff(np.array(biases), axis=0)
    assert np.std(inc, axis=0) == pytest.approx([b_rw * math.sqrt(0.004)] * 3, rel=0.03)


def test_attitude_noise_matches_the_configured_std():
    sigma = 0.002
    cfg = make("free_body", sensors={"attitude_noise_rad": sigma})
    p = Plant.from_config(cfg, np.random.default_rng(5))
    q_true = p.q
    errs = np.array(
        [quat.to_rotvec(quat.mul(quat.conj(q_true), p.measure_attitude().q)) for _ in range(20_000)]
    )
    assert np.std(errs, axis=0) == pytest.approx([sigma] * 3, rel=0.03)
    assert np.abs(np.mean(errs, axis=0)).max() < 4 * sigma / math.sqrt(2e4)


def test_transport_delay_shows_the_old_state_stamped_now():
    cfg = make(
        "free_body",
        sensors={"transport_delay_s": 0.02, "attitude_noise_rad": 0.0, "gyro_noise_density": 0.0,
                 "gyro_bias_random_walk": 0.0},
        actuators={"time_constant_s": 0.0},
    )  # fmt: skip
    p = Plant.from_config(cfg, np.random.default_rng(0))
    p.command_controls((0.2, 0.0, 0.0))
    history = {}
    for _ in range(100):
        p.step()
        history[p.steps] = (p.q, p.omega_rad_s)
    a = p.measure_attitude()
    g = p.measure_gyro()
    assert a.t_s == pytest.approx(0.1) and g.t_s == pytest.approx(0.1)
    assert a.q == history[80][0]
    assert g.omega_rad_s == pytest.approx(history[80][1], abs=1e-15)


# ---- encoders ---------------------------------------------------------------------------------


def test_rig_attitude_is_quantized_to_encoder_counts():
    cfg = make("quanser_3dof")
    n = cfg.sensors.encoder_counts_per_rev
    assert n == 8192
    p = Plant.from_config(cfg, np.random.default_rng(0))
    res = 2.0 * math.pi / n
    for _ in range(50):
        p.advance(0.004)
        q_meas = p.measure_attitude().q
        angles = quat.to_euler(q_meas)
        for a, a_true in zip(angles, quat.to_euler(p.q), strict=True):
            k = a / res
            assert abs(k - round(k)) < 1e-6  # an integer count
            assert abs(a - a_true) <= 0.5 * res + 1e-9


@given(
    yaw=st.integers(-4095, 4096),
    pitch=st.integers(-2000, 2000),
    roll=st.integers(-2000, 2000),
)
def test_encoder_counts_round_trip(yaw, pitch, roll):
    q = attitude_from_encoder_counts(yaw, pitch, roll, 8192)
    c = encoder_counts(q, 8192)
    # Yaw comes back within one turn: +4096 counts (+180 deg) may read as -4096, the same
    # angle (the sim rig unwraps turns like a real incremental encoder).
    assert ((c[0] - yaw) % 8192, c[1], c[2]) == (0, pitch, roll)
    # the same attitude; at +4096 counts the -4096 reading rebuilds it as -q
    back = quantize_attitude(q, 8192)
    sign = 1.0 if sum(a * b for a, b in zip(back, q, strict=True)) >= 0.0 else -1.0
    assert tuple(sign * v for v in back) == pytest.approx(q, abs=1e-12)
    if yaw != 4096:
        assert back == pytest.approx(q, abs=1e-12)


@given(
    st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(v * v for v in q) > 1e-6),
    st.sampled_from([8192, 4096, 1000]),
)
def test_quantize_attitude_is_the_composition_bit_for_bit(q, n):
    """The written-out quantize_attitude is the encoder round trip it stands for."""
    composed = attitude_from_encoder_counts(*encoder_counts(q, n), n)
    assert quantize_attitude(q, n) == composed


@given(st.floats(-10.0, 10.0), st.sampled_from([8192, 4096, 1000]))
def test_quantize_angle_is_the_nearest_count(angle, n):
    res = 2.0 * math.pi / n
    qa = quantize_angle(angle, n)
    assert abs(qa - angle) <= 0.5 * res + 1e-12
    assert abs(qa / res - round(qa / res)) < 1e-9


def test_same_seed_same_measurements():
    cfg = make("free_body")
    a = Plant.from_config(cfg, np.random.default_rng(9))
    b = Plant.from_config(cfg, np.random.default_rng(9))
    for _ in range(100):
        a.step()
        b.step()
        assert a.measure_gyro() == b.measure_gyro()
        assert a.measure_attitude() == b.measure_attitude()


def test_log_row_has_the_contract_columns():
    assert ",".join(LOG_COLUMNS) == (
        "t_s,q_w,q_x,q_y,q_z,omega_x_rad_s,omega_y_rad_s,omega_z_rad_s,tau_x_nm,tau_y_nm,"
        "tau_z_nm,v_front_v,v_back_v,v_left_v,v_right_v,d_x_nm,d_y_nm,d_z_nm,stop_roll,"
        "stop_pitch,armed"
    )
    p = Plant.from_config(make("quanser_3dof"), np.random.default_rng(0))
    p.command_controls((0.1, 0.0, 0.0))
    p.step()
    row = p.log_values(armed=True)
    assert len(row) == len(LOG_COLUMNS)
    assert row[0] == pytest.approx(0.001)
    assert row[LOG_COLUMNS.index("v_left_v")] > row[LOG_COLUMNS.index("v_right_v")]
    assert row[-1] == 1


def test_rk4_step_is_the_generic_rk4_of_f_bit_for_bit() -> None:
    """The written-out RK4 stages are the textbook form of ``f`` term for term."""
    from qst_mav.sitl.plant import BodyParams, f, rk4_step

    def generic(x: tuple[float, ...], u: tuple[float, float, float], p: BodyParams, h: float):
        k1 = f(0.0, x, u, p)
        k2 = f(h / 2, tuple(a + 0.5 * h * b for a, b in zip(x, k1, strict=True)), u, p)
        k3 = f(h / 2, tuple(a + 0.5 * h * b for a, b in zip(x, k2, strict=True)), u, p)
        k4 = f(h, tuple(a + h * b for a, b in zip(x, k3, strict=True)), u, p)
        y = [
            a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
        ]
        n = 1.0 / math.sqrt(sum(v * v for v in y[:4]))
        return (y[0] * n, y[1] * n, y[2] * n, y[3] * n, y[4], y[5], y[6])

    rng = np.random.default_rng(3)
    p = BodyParams(0.0552, 0.0552, 0.110)
    for i in range(600):
        x = tuple((rng.standard_normal(7) * 10.0 ** rng.uniform(-6, 2)).tolist())
        u = tuple(rng.standard_normal(3).tolist())
        h = (1e-3, 2.5e-4, 0.004, 0.0037)[i % 4]
        assert rk4_step(0.0, x, u, p, h) == generic(x, u, p, h)  # type: ignore[arg-type]


@given(
    st.tuples(*[st.floats(-1.0, 1.0)] * 4),
    st.tuples(*[st.floats(-4.0, 4.0)] * 3) | st.tuples(*[st.floats(-1e-8, 1e-8)] * 3),
)
def test_sensor_rotation_is_the_composition_bit_for_bit(q, r):
    """The attitude sensor's written-out noise rotation is ``q * from_rotvec(r)``."""
    assert rotated(q, *r) == quat.mul(q, quat.from_rotvec(r))


_FINITE = st.floats(-1e3, 1e3, allow_nan=False) | st.floats(-1e-6, 1e-6, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(*[_FINITE] * 7),
    st.tuples(*[_FINITE] * 3),
    st.tuples(*[st.floats(1e-4, 10.0)] * 3),
    st.sampled_from((1e-3, 2.5e-4, 0.004, 0.0037)),
)
def test_the_compiled_rk4_gives_the_bits_of_the_python_one(x, u, j, h) -> None:
    """numba compiles :func:`rk4` without fast-math: the same IEEE operations in the same
    order, so the plant's numbers do not depend on whether numba is installed."""
    pytest.importorskip("numba")
    from qst_mav.sitl.plant import dynamics

    k = dynamics.kernel()
    assert k is not dynamics.rk4 or os.environ.get("QST_MAV_JIT") == "0"

    def outcome(fn: Any) -> object:
        try:
            return struct.pack("7d", *fn(x, u, *j, h))  # bytes: -0.0 is not 0.0 here
        except ZeroDivisionError:  # a zero quaternion: both raise
            return ZeroDivisionError

    assert outcome(k) == outcome(dynamics.rk4)


def test_hard_stops_skip_the_atan2_only_inside_the_roll_limit() -> None:
    """The stops' quick test (``|a| < tan(limit) b``) decides as the roll angle does, also
    within a hair of the limit on both sides."""
    from qst_mav.sitl.plant.mechanics import HardStops

    lim = math.radians(37.5)
    stops = HardStops(lim, lim)
    rng = np.random.default_rng(5)
    for i in range(4000):
        roll = lim + (rng.uniform(-1e-9, 1e-9) if i % 2 else rng.uniform(-1.5, 1.5))
        q = quat.from_euler(roll, rng.uniform(-0.5, 0.5), rng.uniform(-3.0, 3.0))
        x = (*q, *rng.standard_normal(3).tolist())
        qw, qx, qy, qz = q
        r = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        p = abs(2.0 * (qw * qy - qx * qz)) > math.sin(lim)
        assert (stops.apply(x) is x) == (abs(r) <= lim and not p)
    # A 90 deg roll stop has no quick test: a roll past 135 deg (b < 0) is still caught.
    wide = HardStops(0.5 * math.pi, None)
    for roll_deg in (136.0, 170.0, -170.0, 179.9):
        x = (*quat.from_euler(math.radians(roll_deg), 0.0, 0.0), 0.0, 0.0, 0.0)
        assert wide.apply(x) is not x
        assert wide.contact == (1 if roll_deg > 0 else -1, 0)


def test_a_pulse_only_disturbance_is_the_constant_outside_its_pulses() -> None:
    """The plant skips ``Disturbances.at`` outside ``busy``: the torque it holds is at()'s."""
    from qst_mav.sitl.plant.disturbances import Disturbances

    pulses = [
        {"t_s": 0.05, "axis": "pitch", "magnitude_nm": 0.3, "duration_s": 0.02},
        {"t_s": 0.1, "axis": "roll+pitch", "magnitude_nm": -0.2, "duration_s": 0.01},
    ]
    cfg = make("quanser_3dof", disturbance={"constant_nm": [0.01, -0.02, 0.03], "pulses": pulses})
    plant = Plant.from_config(cfg, np.random.default_rng(0))
    twin = Disturbances(cfg.disturbance, plant.step_s, np.random.default_rng(1))
    assert plant.disturbances.busy == (50, 110)
    for k in range(150):
        plant.step()
        assert plant.disturbance_nm == twin.at(k)
    quiet = make("quanser_3dof", disturbance={"constant_nm": [0.01, 0.0, 0.0], "pulses": []})
    assert Disturbances(quiet.disturbance, 0.001, np.random.default_rng(0)).busy == (0, 0)


def test_qst_mav_jit_0_flies_the_python_rk4_to_the_same_run(monkeypatch) -> None:
    """A closed-loop run (rig, pulses, the STA) with the compiled kernel and with the Python
    one: the same trace to the bit."""
    pytest.importorskip("numba")
    from qst_mav.compare.runs import Task, fly

    def run() -> tuple[object, ...]:
        trace = fly(Task("sta-designed", "pulses", 0, 1.5))[0]
        return tuple(np.asarray(v).tobytes() for v in vars(trace).values())

    from qst_mav.sitl.plant import dynamics

    monkeypatch.delenv("QST_MAV_JIT", raising=False)
    compiled = run()
    monkeypatch.setenv("QST_MAV_JIT", "0")
    assert dynamics.kernel() is dynamics.rk4
    assert run() == compiled


def test_a_cache_numba_cannot_load_costs_a_compile_and_a_failing_compile_the_python_rk4() -> None:
    """``dynamics._compile``: the cached build first, then an uncached one, then rk4 itself
    (with a warning naming the error)."""
    from qst_mav.sitl.plant import dynamics

    calls: list[bool] = []

    class Numba:
        def __init__(self, fail: set[bool]) -> None:
            self.fail = fail

        def njit(self, sig: str, cache: bool) -> Any:
            calls.append(cache)
            if cache in self.fail:
                raise ModuleNotFoundError("No module named 'sitl'")
            return lambda fn: ("compiled", fn)

    assert dynamics._compile(Numba({True})) == ("compiled", dynamics.rk4)
    assert calls == [True, False]
    with pytest.warns(UserWarning, match="No module named 'sitl'"):
        assert dynamics._compile(Numba({True, False})) is dynamics.rk4
