"""The rate estimator's filter kernels: the error-state covariance, its predict and its update.

The error state is ``x = [delta_theta (3), omega (3), omegadot (3), bias (3)]`` (12 states, SI,
body FRD; :mod:`qst_mav.estimation.kalman` explains the model). Its mean is zero between
updates (the error-state reset folds it into the nominal state), so a kernel here carries only
the covariance P and returns the correction ``dx`` of an accepted measurement.

The forms are filterpy's: the predict is ``KalmanFilter.predict``'s ``F P F^T + Q`` on the
zero state, the update ``KalmanFilter.update`` and ``.mahalanobis`` with the short form
``P - K H P`` symmetrized (tested equal to filterpy's to rounding). They are written out here
because at 12 states numpy's per-call cost, not the arithmetic, sets the time: filterpy's
predict and update each spend about as much again on copies. F and Q are filled in place from
closed forms (:func:`q_chain`, tested against filterpy's ``Q_continuous_white_noise``, which
alone costs 20 us a call), F's dt entries and Q reused while dt repeats.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from qst_mav.types import FloatArray, Vec3

__all__ = [
    "DIM_X",
    "ErrorCovariance",
    "UpdateWork",
    "flat_view",
    "gated_update",
    "gated_update_blocks",
    "inv3",
    "inv3_rows",
    "q_chain",
]

# State layout (slices of x).
TH, W, A, B = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
DIM_X = 12

Rows3 = tuple[Vec3, Vec3, Vec3]
Rot9 = tuple[float, float, float, float, float, float, float, float, float]


def _flat_index(rows: list[int], cols: list[int]) -> np.ndarray:
    return np.array([r * DIM_X + c for r, c in zip(rows, cols, strict=True)], dtype=np.intp)


# F's entries that change are written by flat (row-major) index r * 12 + c through a
# memoryview (ErrorCovariance.predict): nine scalar stores cost a fifth of one fancy-indexed
# assignment from a tuple.
# The rate-rate block, for reset_transition.
_F_WW_IDX = _flat_index(
    [3 + i for i in range(3) for _ in range(3)], [3 + j for _ in range(3) for j in range(3)]
)
# Q entries: the (angle, rate, acceleration) chain of each axis, then the bias diagonal.
_Q_CHAIN = [(i, j) for i in range(3) for j in range(3)]
_Q_IDX = _flat_index(
    [3 * i + a for i, _ in _Q_CHAIN for a in range(3)] + [9, 10, 11],
    [3 * j + a for _, j in _Q_CHAIN for a in range(3)] + [9, 10, 11],
)

# Q is rebuilt only when dt changes; sample intervals repeat (vehicle clocks tick in us or ms),
# so a small cache keyed by dt hits almost always.
_Q_CACHE_SIZE = 64


def q_chain(dt: float, psd: float) -> list[float]:
    """Process noise of one axis' (angle, rate, acceleration) chain under white jerk.

    Row-major 3x3, ``psd * [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2],
    [dt^3/6, dt^2/2, dt]]``: the same as ``filterpy.common.Q_continuous_white_noise(3, dt,
    psd)`` (tested), without its 20 us per call.
    """
    d2 = dt * dt
    d3 = d2 * dt
    d4 = d3 * dt
    return [
        psd * d4 * dt / 20.0,
        psd * d4 / 8.0,
        psd * d3 / 6.0,
        psd * d4 / 8.0,
        psd * d3 / 3.0,
        psd * d2 / 2.0,
        psd * d3 / 6.0,
        psd * d2 / 2.0,
        psd * dt,
    ]


def inv3_rows(m: list[list[float]]) -> Rows3:
    """Inverse of a 3x3 matrix (rows of plain floats) by cofactors, as three row tuples.

    The innovation covariance S of every update is inverted this way: about 2 us faster than
    ``numpy.linalg.inv`` at this size. S is positive definite here (R > 0), so the
    determinant is positive.
    """
    (a, b, c), (d, e, f), (g, h, i) = m
    c00 = e * i - f * h
    c10 = f * g - d * i
    c20 = d * h - e * g
    r = 1.0 / (a * c00 + b * c10 + c * c20)
    return (
        (c00 * r, (c * h - b * i) * r, (b * f - c * e) * r),
        (c10 * r, (a * i - c * g) * r, (c * d - a * f) * r),
        (c20 * r, (b * g - a * h) * r, (a * e - b * d) * r),
    )


def inv3(m: FloatArray) -> FloatArray:
    """:func:`inv3_rows` as a 3x3 array."""
    return np.array(inv3_rows(m.tolist()))


def flat_view(a: FloatArray) -> memoryview[float]:
    """The buffer of a C-contiguous float64 array as a flat memoryview: a scalar store into
    it (``v[i] = x``) writes ``a.flat[i]`` without a numpy call."""
    assert a.flags.c_contiguous and a.dtype == np.float64
    return a.data.cast("B").cast("d")


def gated_update(
    P: FloatArray,
    z: Vec3,
    H: FloatArray,
    R: FloatArray,
    gate_sigma: float,
    work: UpdateWork | None = None,
) -> tuple[list[float] | None, FloatArray, float]:
    """The Kalman update of a zero-mean error state by a 3-vector innovation z, gated.

    Returns ``(dx, P_new, d)``: the state correction, the posterior covariance and the
    Mahalanobis distance ``d = sqrt(z^T S^-1 z)``; ``dx`` is None (and P returned as given)
    when ``d > gate_sigma`` or is NaN. The same numbers as ``filterpy``'s
    ``KalmanFilter.update`` and ``.mahalanobis`` with ``x = 0`` to rounding (tested; ``S^-1 z``,
    d and ``dx = P H^T S^-1 z`` are summed in another order), with the short
    form ``P - K H P`` symmetrized instead of Joseph's: filterpy's update spends about 7 us
    more (copies, ``deepcopy(z)``, the Joseph products), a fifth of the whole update here.
    With ``work`` the posterior is written into P itself (see :func:`gated_update_blocks`).
    """
    PHT = P @ H.T
    return gated_update_blocks(P, PHT, (H @ PHT + R).tolist(), z, gate_sigma, work)


class UpdateWork:
    """Preallocated arrays for :func:`gated_update_blocks`: ``[S^-1 | S^-1 z]`` (3 x 4), its
    product with ``P H^T`` (12 x 4: the gain K beside dx) and ``K (P H^T)^T`` (12 x 12).
    Writing into them with ``out=`` runs the same products as the allocating forms (the same
    BLAS calls on the same operands, so the same numbers) without allocating three arrays
    and slicing per update."""

    __slots__ = ("G", "K", "KA", "X", "XT", "_g", "dx")

    def __init__(self) -> None:
        self.G = np.empty((3, 4))
        self._g = flat_view(self.G)
        self.KA = np.empty((DIM_X, 4))
        self.K, self.dx = self.KA[:, :3], self.KA[:, 3]
        self.X = np.empty((DIM_X, DIM_X))
        self.XT = self.X.T


def gated_update_blocks(
    P: FloatArray,
    PHT: FloatArray,
    S: list[list[float]],
    z: Vec3,
    gate_sigma: float,
    work: UpdateWork | None = None,
) -> tuple[list[float] | None, FloatArray, float]:
    """:func:`gated_update` given ``P H^T`` and ``S = H P H^T + R`` (rows of floats): for
    ``H = [I 0 0 0]`` and a diagonal R these are the slice ``P[:, :3]`` and ``P[:3, :3]``
    with R's diagonal added (the same numbers as the products with the 0/1 entries of H, for
    a finite P), two matrix products and a 3x3 sum fewer per attitude sample.

    With ``work`` (:class:`UpdateWork`) the same numbers are computed in its arrays and the
    posterior overwrites P (PHT may be a view of P: it is read before P is written); the
    returned covariance is then P itself."""
    si = inv3_rows(S)
    # S^-1 z and d^2 = z^T S^-1 z on plain floats (a numpy call costs more than 3x3 here).
    z0, z1, z2 = z
    s0, s1, s2 = si
    v0 = s0[0] * z0 + s0[1] * z1 + s0[2] * z2
    v1 = s1[0] * z0 + s1[1] * z1 + s1[2] * z2
    v2 = s2[0] * z0 + s2[1] * z1 + s2[2] * z2
    d2 = z0 * v0 + z1 * v1 + z2 * v2
    d = math.sqrt(d2) if d2 >= 0.0 else math.nan
    if not d <= gate_sigma:  # also rejects NaN
        return None, P, d
    if work is not None:
        return _update_into(P, PHT, work, si, v0, v1, v2), P, d
    # One product gives the gain K = P H^T S^-1 and dx = K z = P H^T (S^-1 z) beside it.
    # (built flat and reshaped: a third cheaper than from nested tuples)
    KA = PHT @ np.array((*s0, v0, *s1, v1, *s2, v2)).reshape(3, 4)
    M = P - KA[:, :3] @ PHT.T
    Pn = M + M.T  # (M + M^T) / 2, halved in place
    Pn *= 0.5
    return KA[:, 3].tolist(), Pn, d


def _update_into(
    P: FloatArray, PHT: FloatArray, w: UpdateWork, si: Rows3, v0: float, v1: float, v2: float
) -> list[float]:
    """:func:`gated_update_blocks`' products in ``w``'s arrays, the posterior into P; dx."""
    s0, s1, s2 = si
    g = w._g
    g[0], g[1], g[2], g[3] = s0[0], s0[1], s0[2], v0
    g[4], g[5], g[6], g[7] = s1[0], s1[1], s1[2], v1
    g[8], g[9], g[10], g[11] = s2[0], s2[1], s2[2], v2
    np.matmul(PHT, w.G, w.KA)  # out positional: a third cheaper than out= for matmul
    dx = w.dx.tolist()
    X = w.X
    np.matmul(w.K, PHT.T, X)
    np.subtract(P, X, X)  # M = P - K (P H^T)^T
    np.add(X, w.XT, P)  # (M + M^T) / 2
    np.multiply(P, 0.5, P)
    return dx


def _q_fill(c: list[float], qb: float) -> list[float]:
    """Q's entries in :data:`_Q_IDX` order: each axis' chain on the diagonal, then the bias."""
    return [v for v in c for _ in range(3)] + [qb, qb, qb]


class ErrorCovariance:
    """P of the error state with its predict (``F P F^T + Q``) and its gated updates.

    P is held in a ``filterpy.kalman.KalmanFilter`` (``.kf.P``) so filterpy's own tools (its
    ``mahalanobis``, its ``update``, as the tests use them) see the same object; the
    arithmetic is this module's. ``F`` is the transition matrix, filled in place per interval.
    The predict and the updates write P in place (``out=``: no 12 x 12 allocation per cycle);
    :meth:`start` and :meth:`inflate` do too, so ``.kf.P`` stays one array.
    """

    def __init__(self) -> None:
        self.kf = KalmanFilter(dim_x=DIM_X, dim_z=3)
        self.kf.x = np.zeros((DIM_X, 1))
        self._adopt(np.array(self.kf.P, dtype=np.float64, order="C"))  # filterpy's eye
        self.F = np.eye(DIM_X)
        self._FT = self.F.T  # a view: follows F's in-place writes
        self._f = flat_view(self.F)
        self._FP = np.empty((DIM_X, DIM_X))  # F P, the predict's intermediate
        self._work = UpdateWork()
        self._q_cache: dict[tuple[float, bool, float, float], FloatArray] = {}
        self.last_mahalanobis = math.nan  # of the last gated update, for diagnostics
        self.reset_transition()

    def reset_transition(self) -> None:
        """Forget F's dt entries and the last Q; the rate-rate block back to identity."""
        self._F_dt = math.nan  # the dt whose entries F holds
        self._q_last: tuple[float, bool, float, FloatArray] | None = None
        self.F.flat[_F_WW_IDX] = np.eye(3).ravel()

    @property
    def P(self) -> FloatArray:
        return self.kf.P

    def _own_P(self) -> FloatArray:
        """``.kf.P``, the array this object writes in place (a C-contiguous float64 copy,
        once, if something assigned another array to ``.kf.P``)."""
        P = self.kf.P
        if P is not self._P:
            self._adopt(np.array(P, dtype=np.float64, order="C"))
            P = self._P
        return P

    def _adopt(self, P: FloatArray) -> None:
        """Make P the array held, with the views the attitude update reads."""
        self._P = self.kf.P = P
        self._p = flat_view(P)  # P's entries as floats, without a numpy call
        self._PHT = P[:, TH]  # P H^T for H = [I 0 0 0]: a view, follows P's writes

    def start(self, diag: tuple[float, float, float, float]) -> None:
        """P diagonal, per axis: (angle, rate, acceleration, bias) variances."""
        P = self._own_P()
        P.fill(0.0)
        for i in range(3):
            for block, v in enumerate(diag):
                P[3 * block + i, 3 * block + i] = v

    # ---- predict --------------------------------------------------------------------------

    def predict(
        self,
        r: Rot9,
        gyro_jac: tuple[float, float, float, float, float, float] | None,
        dt: float,
        q_key: tuple[bool, float, float],
    ) -> None:
        """``P <- F P F^T + Q`` over dt, F with the error rotation r (``exp(-[step x])``,
        row-major) and,
        while the torque model is on, the gyroscopic off-diagonal rate entries ``gyro_jac``
        (:meth:`TorqueModel.gyro_jacobian`). ``q_key`` is (bias walks, jerk PSD, bias random
        walk). The same ``dot(dot(F, P), F.T) + Q`` as filterpy's ``KalmanFilter.predict(F=F,
        Q=Q)`` on the zero state, bit for bit (the same BLAS products, into preallocated
        arrays), without its ``F x``, ``B u`` and copies."""
        f = self._f  # F flat: entry (row, col) at row * 12 + col
        if dt != self._F_dt:  # (0,3) (1,4) (2,5) dt, (0,6) (1,7) (2,8) dt^2/2, (3,6) ... dt
            h2 = 0.5 * dt * dt
            f[3] = f[16] = f[29] = f[42] = f[55] = f[68] = dt
            f[6] = f[19] = f[32] = h2
            self._F_dt = dt
        f[0], f[1], f[2], f[12], f[13], f[14], f[24], f[25], f[26] = r  # rows 0-2, cols 0-2
        if gyro_jac is not None:  # (3,4) (3,5) (4,3) (4,5) (5,3) (5,4)
            f[40], f[41], f[51], f[53], f[63], f[64] = gyro_jac
        P = self._own_P()
        FP = self._FP
        np.dot(self.F, P, FP)  # (out positional, as in the update)
        np.dot(FP, self._FT, P)
        np.add(P, self._process_noise(dt, q_key), P)

    def _process_noise(self, dt: float, q_key: tuple[bool, float, float]) -> FloatArray:
        """Q of an interval dt (12 x 12), from a small cache keyed by dt and the model."""
        last = self._q_last
        gyro, psd, bias_rw = q_key
        if last is not None and last[0] == dt and last[1] == gyro and last[2] == psd:
            return last[3]  # the interval repeats (vehicle clocks tick in us or ms)
        # Keyed by dt to the nanosecond: float timestamps make 0.004 and 0.0040000000000000036.
        dt9 = round(dt, 9)
        key = (dt9, gyro, psd, bias_rw)
        Q = self._q_cache.get(key)
        if Q is None:
            qb = bias_rw**2 * dt if gyro else 0.0
            Q = np.zeros((DIM_X, DIM_X))
            Q.flat[_Q_IDX] = _q_fill(q_chain(dt9, psd), qb)
            if len(self._q_cache) >= _Q_CACHE_SIZE:
                self._q_cache.clear()
            self._q_cache[key] = Q
        self._q_last = (dt, gyro, psd, Q)
        return Q

    def inflate(self, dt: float, psd: float) -> None:
        """Add the (angle, rate, acceleration) process noise of dt at jerk PSD ``psd`` to P."""
        extra = np.zeros((DIM_X, DIM_X))
        extra.flat[_Q_IDX] = _q_fill(q_chain(dt, psd), 0.0)
        self._own_P()
        self.kf.P += extra

    # ---- update ---------------------------------------------------------------------------

    def update_attitude(self, z: Vec3, r: float, gate_sigma: float) -> list[float] | None:
        """The attitude update at the filter's time, ``H = [I 0 0 0]`` and ``R = r I``, by
        slices (:func:`gated_update_blocks`); returns dx, or None when gated out."""
        P = self._own_P()
        p = self._p  # S = H P H^T + R = P[:3, :3] + r I, read entry by entry (flat: r * 12 + c)
        S = [
            [p[0] + r, p[1], p[2]],
            [p[12], p[13] + r, p[14]],
            [p[24], p[25], p[26] + r],
        ]
        return self._take(gated_update_blocks(P, self._PHT, S, z, gate_sigma, self._work))

    def update(
        self, z: Vec3, H: FloatArray, R: FloatArray, gate_sigma: float
    ) -> list[float] | None:
        """A general gated update (:func:`gated_update`); returns dx, or None when gated out."""
        return self._take(gated_update(self._own_P(), z, H, R, gate_sigma, self._work))

    def _take(self, got: tuple[list[float] | None, FloatArray, float]) -> list[float] | None:
        self.last_mahalanobis = got[2]
        return got[0]
