"""The estimator's nominal-state algebra on floats is the quat composition it replaces, bit for
bit (so the filter's numbers do not depend on which form runs)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from qst_mav import quat
from qst_mav.estimation.nominal import attitude_innovation, fold_rotation, propagate_attitude

comp = st.floats(-1.0, 1.0, allow_nan=False)
rate = st.floats(-20.0, 20.0, allow_nan=False)
small = st.floats(-1e-3, 1e-3, allow_nan=False)
quats = st.tuples(comp, comp, comp, comp).filter(lambda q: quat.norm(q) > 0.1).map(quat.normalize)
vec = st.tuples(rate, rate, rate)
dts = st.one_of(st.just(0.004), st.floats(1e-6, 0.1))


@given(quats, vec, vec, dts)
def test_propagate_attitude_is_the_composition(q, w, a, dt):
    hdt = 0.5 * dt
    dq = quat.from_rotvec(
        ((w[0] + a[0] * hdt) * dt, (w[1] + a[1] * hdt) * dt, (w[2] + a[2] * hdt) * dt)
    )
    qn, r = propagate_attitude(q, w, a, dt)
    assert qn == quat.mul(q, dq)
    m = quat.to_matrix(quat.conj(dq))
    assert r == (*m[0], *m[1], *m[2])


@given(quats, quats)
def test_attitude_innovation_is_the_composition(q, q_m):
    assert attitude_innovation(q, q_m) == quat.to_rotvec(quat.mul(quat.conj(q), q_m))


@given(quats, st.tuples(small, small, small))
def test_fold_rotation_is_the_composition(q, r):
    assert fold_rotation(q, *r) == quat.normalize(quat.mul(q, quat.from_rotvec(r)))


def test_tiny_angles_take_the_series_branch_as_quat_does():
    q = quat.normalize((0.9, 0.1, -0.2, 0.3))
    r = (1e-9, -2e-9, 0.0)
    assert fold_rotation(q, *r) == quat.normalize(quat.mul(q, quat.from_rotvec(r)))
    assert attitude_innovation(q, q) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("bad", [(math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)])
def test_bad_quaternions_raise_as_quat_does(bad):
    with pytest.raises(quat.QuaternionError):
        attitude_innovation(bad, quat.IDENTITY)
    with pytest.raises(quat.QuaternionError):
        fold_rotation(bad, 0.0, 0.0, 0.0)
