"""Torque activity of a comparison run, split into the transient and the rest.

The campaign's ``torque_tv_nm`` sums |delta tau| over the whole run; this prints it for the
first ``--split`` seconds and for the rest, per law, the mean over seeds 0..N-1 (the same
in-process runs as ``qst-mav compare``)::

    python benchmarks/tv_split.py motor-lag-4x sta-designed px4-cascade lqr geometric
    python benchmarks/tv_split.py encoder-half sta-designed geometric --seeds 10
"""

from __future__ import annotations

import argparse

import numpy as np

from qst_mav.compare.runs import Task, check_names, fly


def split(controller: str, scenario: str, seed: int, at_s: float) -> tuple[float, float]:
    trace, _, _ = fly(Task(controller, scenario, seed, 20.0))
    d = np.abs(np.diff(trace.tau_nm, axis=0)).sum(axis=1)
    t = trace.t_s[1:] - trace.t_s[0]
    return float(d[t < at_s].sum()), float(d[t >= at_s].sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("controllers", nargs="+")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--split", type=float, default=2.0, help="seconds (default 2)")
    a = p.parse_args()
    check_names(a.controllers, [a.scenario])
    print(f"{a.scenario}, seeds 0-{a.seeds - 1}: torque TV (N m) before / after {a.split:g} s")
    for c in a.controllers:
        parts = np.array([split(c, a.scenario, k, a.split) for k in range(a.seeds)])
        first, rest = parts.mean(axis=0)
        print(f"  {c:16s} {first:6.1f} + {rest:6.1f} = {first + rest:6.1f}")


if __name__ == "__main__":
    main()
