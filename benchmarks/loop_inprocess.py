"""The in-process loop's CPU per simulated second on whatever ``qst_mav`` is first on the path.

Uses only what the loop's API has had since the issue was filed (``config.load`` and
``experiments.inprocess.run``), so an old checkout can be timed beside main in one session::

    git archive 9978e53 | tar -x -C /tmp/old
    PYTHONPATH=/tmp/old python benchmarks/loop_inprocess.py   # the issue's starting point
    PYTHONPATH=.        python benchmarks/loop_inprocess.py   # this checkout

Prints the best of ``--repeat`` (default 5) x real time per CPU second of the 20 s ``sta``
stabilisation on the rig (configs/quanser_3dof_tuned.toml of that checkout).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import qst_mav
from qst_mav import config
from qst_mav.experiments import inprocess


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--duration", type=float, default=20.0)
    args = p.parse_args()
    root = Path(qst_mav.__file__).resolve().parent.parent
    cfg = config.load(root / "configs" / "quanser_3dof_tuned.toml")
    q = (0.96, 0.2, 0.2, -0.1)
    n = math.sqrt(sum(x * x for x in q))
    q0 = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)

    def fly(duration_s: float) -> None:
        inprocess.run(cfg, reference_spec="hold", initial_q=q0, duration_s=duration_s, seed=0)

    fly(0.2)  # imports and caches
    best = math.inf
    for _ in range(args.repeat):
        c0 = time.process_time()
        fly(args.duration)
        best = min(best, time.process_time() - c0)
    print(f"{root}: {args.duration / best:.1f}x real time per CPU second ({best:.3f} s CPU)")


if __name__ == "__main__":
    main()
