import math

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from qst_mav import quat

comp = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(comp, comp, comp, comp).filter(lambda q: quat.norm(q) > 0.1).map(quat.normalize)
vecs = st.tuples(*[st.floats(-10.0, 10.0, allow_nan=False)] * 3)
rates = st.tuples(*[st.floats(-20.0, 20.0, allow_nan=False)] * 3)


def close(a, b, tol=1e-9):
    return np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), atol=tol)


def same_rotation(a, b, tol=1e-9):
    return close(a, b, tol) or close(a, [-x for x in b], tol)


def scipy_rot(q):
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w])  # scipy is scalar-last


@given(quats, quats)
def test_product_keeps_unit_norm_and_matches_scipy(a, b):
    p = quat.mul(a, b)
    assert math.isclose(quat.norm(p), 1.0, abs_tol=1e-12)
    ref = (scipy_rot(a) * scipy_rot(b)).as_matrix()
    assert close(quat.to_matrix(p), ref)


@given(quats, quats)
def test_composition_matches_matrix_product(a, b):
    m = np.array(quat.to_matrix(quat.mul(a, b)))
    assert close(m, np.array(quat.to_matrix(a)) @ np.array(quat.to_matrix(b)))


@given(quats, vecs)
def test_q_and_minus_q_are_the_same_rotation(q, v):
    neg = tuple(-c for c in q)
    assert close(quat.rotate(q, v), quat.rotate(neg, v))
    assert close(quat.to_matrix(q), quat.to_matrix(neg))


@given(quats, vecs)
def test_rotate_matches_scipy_and_inverse(q, v):
    assert close(quat.rotate(q, v), scipy_rot(q).apply(v))
    assert close(quat.rotate_inv(q, quat.rotate(q, v)), v)


@given(quats)
def test_matrix_round_trip(q):
    assert same_rotation(quat.from_matrix(quat.to_matrix(q)), q)


@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip_away_from_gimbal_lock(r, p, y):
    q = quat.from_euler(r, p, y)
    assert close(quat.to_euler(q), (r, p, y), 1e-7)
    ref = Rotation.from_euler("ZYX", [y, p, r]).as_matrix()
    assert close(quat.to_matrix(q), ref)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
@pytest.mark.parametrize("roll,yaw", [(0.3, 1.0), (0.0, math.pi), (-1.0, -2.0)])
def test_euler_at_gimbal_lock_is_defined_and_consistent(pitch, roll, yaw):
    q = quat.from_euler(roll, pitch, yaw)
    r2, p2, y2 = quat.to_euler(q)
    assert r2 == 0.0 and p2 == pitch
    assert same_rotation(quat.from_euler(r2, p2, y2), q, 1e-9)


@given(quats)
def test_S_orthonormal_columns(q):
    S = quat.S(q)
    assert S.shape == (4, 3)
    assert close(S.T @ S, np.eye(3), 1e-12)


@given(quats, rates)
def test_omega_recovered_from_qdot(q, w):
    qd = quat.qdot(q, w)
    assert close(0.5 * quat.S(q) @ np.array(w), qd, 1e-12)  # eq 6
    assert close(quat.omega_from_qdot(q, qd), w, 1e-9)  # eq 20 / Property 1
    # qdot = 1/2 q * (0, w)
    assert close(qd, [0.5 * c for c in quat.mul(q, (0.0, *w))], 1e-12)


@given(st.tuples(*[st.floats(-1.5, 1.5)] * 3))
def test_exp_log_round_trip(v):
    assert close(quat.log(quat.exp(v)), v, 1e-9)


@given(quats)
def test_rotvec_matches_scipy(q):
    r = quat.to_rotvec(q)
    assert close(Rotation.from_rotvec(r).as_matrix(), scipy_rot(q).as_matrix(), 1e-8)
    assert math.isclose(np.linalg.norm(r), scipy_rot(q).magnitude(), abs_tol=1e-7)
    assert same_rotation(quat.from_rotvec(quat.to_rotvec(q)), q)


@given(quats, quats)
def test_error_is_shortest_path(q, qd):
    e = quat.error(q, qd)
    assert e[0] >= 0.0
    assert same_rotation(quat.mul(qd, e), q)
    assert math.isclose(2 * math.acos(min(1.0, e[0])), quat.angle_between(q, qd), abs_tol=1e-6)
    assert quat.angle_between(q, qd) <= math.pi + 1e-12


@given(quats, rates, st.floats(0.0, 0.1))
def test_integrate_is_exact_at_constant_rate(q, w, dt):
    # Exact: integrating dt in n pieces gives the same as one step.
    n = 7
    qq = q
    for _ in range(n):
        qq = quat.integrate(qq, w, dt / n)
    assert close(qq, quat.integrate(q, w, dt), 1e-9)
    ref = scipy_rot(q) * Rotation.from_rotvec(np.array(w) * dt)
    assert close(quat.to_matrix(quat.integrate(q, w, dt)), ref.as_matrix(), 1e-9)


def test_integrate_matches_fine_euler_ode():
    q = quat.normalize((0.9, 0.1, -0.3, 0.2))
    w = (1.0, -2.0, 0.5)
    qq = q
    for _ in range(100000):
        d = quat.qdot(qq, w)
        qq = quat.normalize(tuple(a + 1e-5 * b for a, b in zip(qq, d, strict=True)))
    assert close(qq, quat.integrate(q, w, 1.0), 1e-4)


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0, 0, 1), (math.inf, 0, 0, 0)])
def test_normalize_rejects_bad_quaternions(bad):
    with pytest.raises(quat.QuaternionError):
        quat.normalize(bad)
    with pytest.raises(quat.QuaternionError):
        quat.inv(bad)


@given(quats)
def test_inverse(q):
    assert close(quat.mul(q, quat.inv(q)), quat.IDENTITY, 1e-12)


def test_skew_is_cross_product():
    a, b = (1.0, 2.0, 3.0), (-0.5, 0.25, 4.0)
    assert close(np.array(quat.skew(a)) @ np.array(b), np.cross(a, b))
    assert close(quat.cross(a, b), np.cross(a, b))


@given(st.lists(quats, min_size=1, max_size=5), st.lists(quats, min_size=5, max_size=5))
@example(a=[quat.normalize((0.0, 1.0, 0.0, 1.0))], b=[(0.0, 0.0, 0.0, 1.0)] * 5)  # gimbal lock
@example(a=[quat.normalize((0.0, 1.0, 1e-05, 1.0))], b=[(0.0, 0.0, 0.0, 1.0)] * 5)  # 1e-5 from it
def test_batched_versions_match_single(a, b):
    a = (a * 5)[:5]
    A, B = np.array(a), np.array(b)
    assert close(quat.mul_batch(A, B), [quat.mul(x, y) for x, y in zip(a, b, strict=True)])
    eb = quat.to_euler_batch(A)
    for q, e in zip(a, eb, strict=True):
        assert same_rotation(quat.from_euler(*e), q, 1e-6)
    assert close(
        quat.angle_between_batch(A, B),
        [quat.angle_between(x, y) for x, y in zip(a, b, strict=True)],
        1e-6,
    )
    v = np.array([[1.0, 2.0, 3.0]] * 5)
    assert close(quat.rotate_batch(A, v), [quat.rotate(q, (1.0, 2.0, 3.0)) for q in a])


def test_mavlink_convention_body_x_forward_yaw_90_points_east():
    q = quat.from_euler(0.0, 0.0, math.pi / 2)
    assert close(quat.rotate(q, (1.0, 0.0, 0.0)), (0.0, 1.0, 0.0))  # NED: east is +y


# ---- ZYX Euler-rate kinematics (the one copy) --------------------------------------------------

_ang = st.floats(-3.0, 3.0, allow_nan=False)
_tilt = st.floats(-1.4, 1.4, allow_nan=False)  # away from pitch = +/-90 deg
_rate = st.floats(-5.0, 5.0, allow_nan=False)


@given(_ang, _tilt, _ang, _rate, _rate, _rate)
def test_euler_rates_to_body_is_the_quaternion_kinematics(roll, pitch, yaw, dr, dp, dy):
    # Independent oracle: differentiate from_euler along the Euler rates (central difference)
    # and read the body rate from qdot (eq 6 inverted).
    h = 1e-6
    qp = quat.from_euler(roll + dr * h, pitch + dp * h, yaw + dy * h)
    qm = quat.from_euler(roll - dr * h, pitch - dp * h, yaw - dy * h)
    q = quat.from_euler(roll, pitch, yaw)
    qd = tuple((a - b) / (2 * h) for a, b in zip(qp, qm, strict=True))
    w = quat.omega_from_qdot(q, qd)
    assert quat.euler_rates_to_body(roll, pitch, dr, dp, dy) == pytest.approx(w, abs=1e-6)


@given(_ang, _tilt, st.tuples(_rate, _rate, _rate))
def test_body_to_euler_rates_inverts_euler_rates_to_body(roll, pitch, w):
    back = quat.euler_rates_to_body(roll, pitch, *quat.body_to_euler_rates(roll, pitch, w))
    assert back == pytest.approx(w, abs=1e-9 / math.cos(pitch) ** 2)
