"""``qst-mav bench quat``: single-quaternion math on plain floats against 4-element numpy.

The control loop calls quaternion products, rotations and integration a few times per cycle at
up to 1 kHz; this measures which representation is faster for one quaternion at a time.
"""

from __future__ import annotations

import argparse
import json
import timeit
from collections.abc import Callable

import numpy as np

from qst_mav import quat


def _np_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    out = np.empty(4)
    out[0] = aw * bw - av @ bv
    out[1:] = aw * bv + bw * av + np.cross(av, bv)
    return out


def _np_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u = q[1:]
    t = 2.0 * np.cross(u, v)
    return v + q[0] * t + np.cross(u, t)


def _np_integrate(q: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    h = 0.5 * dt * w
    a = float(np.linalg.norm(h))
    e = np.empty(4)
    e[0] = np.cos(a)
    e[1:] = h * (np.sin(a) / a if a > 1e-8 else 1.0)
    return _np_mul(q, e)


def measure(number: int) -> list[dict[str, float | str]]:
    qa = quat.normalize((0.9, 0.1, -0.3, 0.2))
    qb = quat.normalize((0.2, 0.7, 0.1, -0.4))
    v = (0.3, -1.2, 2.0)
    na, nb, nv = np.array(qa), np.array(qb), np.array(v)
    cases: list[tuple[str, Callable[[], object], Callable[[], object]]] = [
        ("mul", lambda: quat.mul(qa, qb), lambda: _np_mul(na, nb)),
        ("rotate", lambda: quat.rotate(qa, v), lambda: _np_rotate(na, nv)),
        ("integrate", lambda: quat.integrate(qa, v, 0.001), lambda: _np_integrate(na, nv, 0.001)),
    ]
    rows: list[dict[str, float | str]] = []
    for name, f_float, f_np in cases:
        t_float = min(timeit.repeat(f_float, number=number, repeat=5)) / number * 1e6
        t_np = min(timeit.repeat(f_np, number=number, repeat=5)) / number * 1e6
        rows.append(
            {
                "op": name,
                "floats_us": t_float,
                "numpy_us": t_np,
                "numpy_over_floats": t_np / t_float,
            }
        )
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--number", type=int, default=20000, help="calls per timing repeat")
    p.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.number <= 10**9:
        raise SystemExit(f"qst-mav bench quat: --number must be 1..1e9, got {args.number}")
    rows = measure(args.number)
    if args.json:
        print(json.dumps({"quat": rows}, indent=2))
        return 0
    print(f"{'op':<10} {'floats us':>10} {'numpy us':>10} {'ratio':>7}")
    for r in rows:
        print(
            f"{r['op']:<10} {r['floats_us']:>10.3f} {r['numpy_us']:>10.3f} "
            f"{r['numpy_over_floats']:>6.1f}x"
        )
    return 0
