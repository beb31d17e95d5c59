"""What compiled estimator kernels would buy the in-process loop (measured, not adopted).

Patches two ``numba.njit`` loops into :class:`qst_mav.estimation.kernels.ErrorCovariance`
(the predict's ``F P F^T + Q`` and the attitude update's products, the same algebra as the
numpy path in another summation order) and times the loop as ``loop_inprocess.py`` does.
numba is not a dependency: ``pip install numba`` first. Alternate with the numpy path::

    python benchmarks/numba_kernels_probe.py numpy
    python benchmarks/numba_kernels_probe.py numba
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path
from typing import Any

import numpy as np

from qst_mav.estimation import kernels


def _patch() -> None:
    import numba  # type: ignore[import-not-found]

    @numba.njit(cache=True)  # type: ignore[untyped-decorator]
    def predict_into(f: Any, p: Any, q: Any, fp: Any) -> None:
        n = p.shape[0]
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += f[i, k] * p[k, j]
                fp[i, j] = acc
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += fp[i, k] * f[j, k]
                p[i, j] = acc + q[i, j]

    @numba.njit(cache=True)  # type: ignore[untyped-decorator]
    def update_into(p: Any, g: Any, ka: Any, x: Any) -> None:
        n = p.shape[0]
        for i in range(n):  # KA = P H^T [S^-1 | S^-1 z], P H^T = P[:, :3]
            for j in range(4):
                acc = 0.0
                for k in range(3):
                    acc += p[i, k] * g[k, j]
                ka[i, j] = acc
        for i in range(n):  # X = P - K (P H^T)^T
            for j in range(n):
                acc = 0.0
                for k in range(3):
                    acc += ka[i, k] * p[j, k]
                x[i, j] = p[i, j] - acc
        for i in range(n):  # P = (X + X^T) / 2
            for j in range(i, n):
                v = 0.5 * (x[i, j] + x[j, i])
                p[i, j] = v
                p[j, i] = v

    def update(p: Any, pht: Any, w: Any, si: Any, v0: float, v1: float, v2: float) -> Any:
        s0, s1, s2 = si
        g = w._g
        g[0], g[1], g[2], g[3] = s0[0], s0[1], s0[2], v0
        g[4], g[5], g[6], g[7] = s1[0], s1[1], s1[2], v1
        g[8], g[9], g[10], g[11] = s2[0], s2[1], s2[2], v2
        update_into(p, w.G, w.KA, w.X)
        return w.dx.tolist()

    eye = np.eye(kernels.DIM_X)
    predict_into(eye, eye.copy(), eye, eye.copy())  # compile (or load) before timing
    kernels.ErrorCovariance.predict = _fast_predict(predict_into)  # type: ignore[method-assign]
    kernels._update_into = update  # type: ignore[assignment]


def _fast_predict(predict_into: Any) -> Any:
    def predict(self: Any, r: Any, gyro_jac: Any, dt: float, q_key: Any) -> None:
        f = self._f  # the numpy path's in-place writes of F (kernels.ErrorCovariance.predict)
        if dt != self._F_dt:
            h2 = 0.5 * dt * dt
            f[3] = f[16] = f[29] = f[42] = f[55] = f[68] = dt
            f[6] = f[19] = f[32] = h2
            self._F_dt = dt
        f[0], f[1], f[2], f[12], f[13], f[14], f[24], f[25], f[26] = r
        if gyro_jac is not None:
            f[40], f[41], f[51], f[53], f[63], f[64] = gyro_jac
        predict_into(self.F, self._own_P(), self._process_noise(dt, q_key), self._FP)

    return predict


if __name__ == "__main__":
    if sys.argv[1:] == ["numba"]:
        _patch()
    elif sys.argv[1:] != ["numpy"]:
        sys.exit("usage: numba_kernels_probe.py numpy|numba")
    sys.argv = [sys.argv[0], "--repeat", "5"]
    runpy.run_path(str(Path(__file__).with_name("loop_inprocess.py")), run_name="__main__")
