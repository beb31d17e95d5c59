"""References: analytic rates and accelerations against finite differences, parsing."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import CONFIGS

from qst_mav import config, quat
from qst_mav.control.factory import reference_from_config
from qst_mav.control.reference import (
    Hold,
    RefSample,
    Sequence,
    Sine,
    Step,
    load_sequence,
    min_jerk,
)

CFG = config.load(str(CONFIGS / "quanser_3dof.toml"))
angle = st.floats(-math.pi, math.pi, allow_nan=False)
unit_q = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(
    lambda q: sum(x * x for x in q) > 0.05
)


def _fd_omega(ref, t, h=1e-6):
    """omega from a central difference of q_d: 2 S(q)^T qdot (eq 20 via quat.omega_from_qdot)."""
    qa, qb, q = ref.sample(t - h).q_d, ref.sample(t + h).q_d, ref.sample(t).q_d
    if sum(a * b for a, b in zip(qa, qb, strict=True)) < 0:
        qb = tuple(-x for x in qb)
    if sum(a * b for a, b in zip(qa, q, strict=True)) < 0:
        q = tuple(-x for x in q)
    qd = tuple((b - a) / (2 * h) for a, b in zip(qa, qb, strict=True))
    return quat.omega_from_qdot(q, qd)


def _fd_omegadot(ref, t, h=1e-5):
    a, b = ref.sample(t - h).omega_d_rad_s, ref.sample(t + h).omega_d_rad_s
    return tuple((y - x) / (2 * h) for x, y in zip(a, b, strict=True))


@given(
    st.tuples(*[st.floats(0.0, 1.5)] * 3),
    st.tuples(*[st.floats(0.0, 2.0)] * 3),
    st.tuples(angle, angle, angle),
    unit_q,
    st.floats(0.0, 20.0),
)
def test_sine_derivatives_match_finite_differences(amp, freq, phase, base, t):
    ref = Sine(amp, freq, phase, base)
    s = ref.sample(t)
    assert quat.norm(s.q_d) == pytest.approx(1.0, abs=1e-12)
    assert s.omega_d_rad_s == pytest.approx(_fd_omega(ref, t), abs=2e-5)
    assert s.omegadot_d_rad_s2 == pytest.approx(_fd_omegadot(ref, t), abs=2e-4)


def test_sine_is_euler_sinusoid():
    ref = Sine((0.1, 0.2, 0.3), (0.5, 0.25, 0.1), (0.0, 0.3, 0.0))
    t = 0.7
    r, p, y = quat.to_euler(ref.sample(t).q_d)
    assert r == pytest.approx(0.1 * math.sin(2 * math.pi * 0.5 * t))
    assert p == pytest.approx(0.2 * math.sin(2 * math.pi * 0.25 * t + 0.3))
    assert y == pytest.approx(0.3 * math.sin(2 * math.pi * 0.1 * t))


waypoints = st.lists(unit_q, min_size=2, max_size=5)


@given(waypoints, st.lists(st.floats(0.2, 3.0), min_size=4, max_size=4), st.floats(0.0, 1.0))
def test_sequence_derivatives_and_waypoints(qs, gaps, frac):
    times = [0.5]
    for g in gaps[: len(qs) - 1]:
        times.append(times[-1] + g)
    ref = Sequence(tuple(times), tuple(qs))
    # Waypoints are passed exactly (up to sign) at rest.
    for t, q in zip(times, qs, strict=True):
        s = ref.sample(t)
        assert quat.angle_between(s.q_d, q) < 1e-6
        assert s.omega_d_rad_s == pytest.approx((0, 0, 0), abs=1e-9)
        assert s.omegadot_d_rad_s2 == pytest.approx((0, 0, 0), abs=1e-9)
    # Inside a segment (away from its ends) analytic = finite difference.
    t = times[0] + 1e-3 + frac * (times[-1] - times[0] - 2e-3)
    s = ref.sample(t)
    assert s.omega_d_rad_s == pytest.approx(_fd_omega(ref, t), abs=5e-5)
    assert s.omegadot_d_rad_s2 == pytest.approx(_fd_omegadot(ref, t), rel=1e-3, abs=5e-3)
    # Held outside the time range.
    assert ref.sample(-5.0).q_d == ref.attitudes[0]
    assert ref.sample(times[-1] + 9).q_d == ref.attitudes[-1]


def test_sequence_is_continuous_and_shortest():
    qs = (quat.IDENTITY, quat.from_euler(0.0, 0.0, math.radians(170)))
    ref = Sequence((0.0, 2.0), qs)
    prev = ref.sample(0.0).q_d
    peak = 0.0
    for k in range(1, 2001):
        q = ref.sample(k * 1e-3).q_d
        assert quat.angle_between(q, prev) < 2.8e-3  # no jumps: peak rate 2.78 rad/s * 1 ms
        assert sum(a * b for a, b in zip(q, prev, strict=True)) > 0  # no sign jumps
        peak = max(peak, abs(ref.sample(k * 1e-3).omega_d_rad_s[2]))
        prev = q
    # Minimum jerk peak speed: 15/8 * angle / T, about the yaw axis only.
    assert peak == pytest.approx(15 / 8 * math.radians(170) / 2.0, rel=1e-3)


def test_min_jerk_law():
    assert min_jerk(0.0) == (0.0, 0.0, 0.0)
    assert min_jerk(1.0) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    assert min_jerk(0.5)[0] == pytest.approx(0.5)


def test_hold_and_step():
    q = quat.from_euler(0.1, 0.2, 0.3)
    assert Hold(q).sample(3.0) == RefSample(q, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    s = Step(q, 1.0)
    assert s.sample(0.999).q_d == quat.IDENTITY
    assert s.sample(1.0).q_d == pytest.approx(q)


def test_parse_forms(tmp_path):
    assert reference_from_config("hold", CFG).sample(0).q_d == quat.IDENTITY
    r = reference_from_config("hold:10,0,0", CFG).sample(5).q_d
    assert quat.to_euler(r)[0] == pytest.approx(math.radians(10))
    st_ = reference_from_config("step:0,5,-20,2.5", CFG)
    assert st_.sample(2.0).q_d == quat.IDENTITY
    assert quat.to_euler(st_.sample(3.0).q_d) == pytest.approx(
        (0.0, math.radians(5), math.radians(-20))
    )
    sn = reference_from_config("sine:pitch,10,0.5", CFG)  # pitch = 10 deg sin(pi t)
    assert quat.to_euler(sn.sample(0.5).q_d) == pytest.approx((0, math.radians(10), 0), abs=1e-12)
    assert quat.to_euler(sn.sample(1.0).q_d) == pytest.approx((0, 0, 0), abs=1e-12)
    ph = reference_from_config("sine:yaw,20,0.25,90", CFG)  # yaw = 20 deg cos(pi t / 2)
    assert quat.to_euler(ph.sample(0.0).q_d)[2] == pytest.approx(math.radians(20))
    full = reference_from_config("sine", CFG)
    assert isinstance(full, Sine) and full.frequency_hz == CFG.experiment.track_frequency_hz
    csv_path = tmp_path / "seq.csv"
    csv_path.write_text("# a comment\nt_s,roll_deg,pitch_deg,yaw_deg\n0,0,0,0\n2,10,0,90\n")
    seq = reference_from_config(f"file:{csv_path}", CFG)
    assert quat.to_euler(seq.sample(2.0).q_d) == pytest.approx(
        (math.radians(10), 0.0, math.radians(90))
    )
    toml_path = tmp_path / "seq.toml"
    toml_path.write_text(
        "[[point]]\nt_s = 0\nq = [1, 0, 0, 0]\n[[point]]\nt_s = 1\nyaw_deg = 30\n"
        "roll_deg = 0\npitch_deg = 0\n"
    )
    seq2 = load_sequence(toml_path)
    assert quat.to_euler(seq2.sample(1.0).q_d)[2] == pytest.approx(math.radians(30))


@pytest.mark.parametrize(
    ("spec", "msg"),
    [
        ("wobble", "unknown reference"),
        ("step:1,2", "expected 3 to 4"),
        ("step:1,x,3", "'x' is not a number"),
        ("hold:1,2,nan", "not a finite number"),
        ("sine:heave,10,1", "axis 'heave'"),
        ("sine:roll,10,-1", "negative"),
        ("file:", "path is missing"),
        ("file:/nonexistent/seq.csv", "cannot read"),
    ],
)
def test_parse_errors(spec, msg):
    with pytest.raises(ValueError, match=msg):
        reference_from_config(spec, CFG)


def test_file_errors(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("t_s,roll_deg,pitch_deg,yaw_deg\n0,0,0,0\n0,1,1,1\n")
    with pytest.raises(ValueError, match="increase strictly"):
        load_sequence(p)
    p.write_text("t_s,roll_deg,pitch_deg,yaw_deg\n0,0,zz,0\n")
    with pytest.raises(ValueError, match="point 1: pitch_deg"):
        load_sequence(p)
    p.write_text("t_s,foo\n0,1\n")
    with pytest.raises(ValueError, match="give roll_deg"):
        load_sequence(p)
    t = tmp_path / "bad.toml"
    t.write_text("[[point]]\nt_s = 0\nq = [0, 0, 0, 0]\n")
    with pytest.raises(ValueError, match="zero norm"):
        load_sequence(t)
    (tmp_path / "x.txt").write_text("t_s,roll_deg,pitch_deg,yaw_deg\n0,0,0,0\n")
    with pytest.raises(ValueError, match=r"\.csv or \.toml"):
        load_sequence(tmp_path / "x.txt")
