"""The covariance kernels' in-place hot path gives the allocating forms' numbers, bit for bit."""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from qst_mav.estimation.kernels import (
    DIM_X,
    ErrorCovariance,
    UpdateWork,
    gated_update,
    gated_update_blocks,
)

seeds = st.integers(0, 2**32 - 1)
dts = st.sampled_from([0.004, 0.0040000000000000036, 0.001, 0.02, 0.0037])


def _spd(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    a = rng.standard_normal((DIM_X, DIM_X))
    return scale * (a @ a.T + DIM_X * np.eye(DIM_X))


def _rot9(rng: np.random.Generator) -> tuple[float, ...]:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return tuple(float(v) for v in q.ravel())


def _expected_F(r: tuple[float, ...], jac: tuple[float, ...] | None, dt: float) -> np.ndarray:
    """F written out from the filter's model: rotation block, dt and dt^2/2 chains, the
    gyroscopic rate entries, identity elsewhere (bias included)."""
    F = np.eye(DIM_X)
    F[:3, :3] = np.array(r).reshape(3, 3)
    for i in range(3):
        F[i, 3 + i] = dt
        F[i, 6 + i] = 0.5 * dt * dt
        F[3 + i, 6 + i] = dt
    if jac is not None:
        for (i, j), v in zip(((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)), jac, strict=True):
            F[3 + i, 3 + j] = v
    return F


@settings(max_examples=60, deadline=None)
@given(seeds, dts, st.booleans(), st.booleans())
def test_predict_is_filterpys_predict_bit_for_bit(seed: int, dt: float, gyro: bool, jac_on: bool):
    rng = np.random.default_rng(seed)
    cov = ErrorCovariance()
    cov.start((1e-6, 0.3, 40.0, 1e-4))
    P0 = _spd(rng, 0.01)
    cov.kf.P[...] = P0
    ref = KalmanFilter(dim_x=DIM_X, dim_z=3)
    ref.x = np.zeros((DIM_X, 1))
    ref.P = P0.copy()
    # Two intervals, the second with a new rotation, so stale F entries would show.
    for _ in range(2):
        r = _rot9(rng)
        jac = tuple(float(v) for v in 1e-3 * rng.standard_normal(6)) if jac_on else None
        cov.predict(r, jac, dt, (gyro, 50.0, 1e-4))
        Q = cov._process_noise(dt, (gyro, 50.0, 1e-4))
        ref.predict(F=_expected_F(r, jac, dt), Q=Q)
        assert np.array_equal(cov.P, ref.P)


@settings(max_examples=60, deadline=None)
@given(seeds, st.booleans())
def test_the_in_place_update_gives_the_allocating_numbers(seed: int, by_slices: bool) -> None:
    rng = np.random.default_rng(seed)
    P = _spd(rng, 1e-3)
    z = tuple(float(v) for v in 1e-3 * rng.standard_normal(3))
    if by_slices:  # the attitude update's form: H = [I 0 0 0]
        S = P[:3, :3].tolist()
        for i in range(3):
            S[i][i] += 1e-6
        dx, Pn, d = gated_update_blocks(P, P[:, :3], S, z, math.inf)
        P_in = P.copy()
        dx2, Pn2, d2 = gated_update_blocks(P_in, P_in[:, :3], S, z, math.inf, UpdateWork())
    else:  # a general H, as the gyro update's
        H = np.zeros((3, DIM_X))
        H[:, 3:6] = np.eye(3)
        H[:, 6:9] = -0.002 * np.eye(3)
        H[:, 9:] = np.eye(3)
        R = 1e-5 * np.eye(3)
        dx, Pn, d = gated_update(P, z, H, R, math.inf)
        P_in = P.copy()
        dx2, Pn2, d2 = gated_update(P_in, z, H, R, math.inf, UpdateWork())
    assert dx2 == dx and d2 == d
    assert Pn2 is P_in  # written in place
    assert np.array_equal(Pn2, Pn)


def test_a_gated_out_update_leaves_p_alone() -> None:
    rng = np.random.default_rng(3)
    P = _spd(rng, 1e-6)
    before = P.copy()
    dx, Pn, d = gated_update_blocks(P, P[:, :3], P[:3, :3].tolist(), (1.0, 0.0, 0.0), 3.0,
                                    UpdateWork())  # fmt: skip
    assert dx is None and d > 3.0 and Pn is P
    assert np.array_equal(P, before)


def test_start_and_inflate_keep_one_array() -> None:
    cov = ErrorCovariance()
    P = cov.P
    cov.start((1.0, 2.0, 3.0, 4.0))
    cov.inflate(0.01, 5.0)
    cov.predict((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), None, 0.004, (False, 1.0, 0.0))
    assert cov.P is P
    assert np.diag(P)[9] == 4.0  # the bias block untouched by Q in attitude-only mode
