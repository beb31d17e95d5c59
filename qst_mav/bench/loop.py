"""``qst-mav bench loop``: the in-process closed loop's throughput, and a campaign's.

* loop: the rig (``configs/quanser_3dof_designed.toml``: 250 Hz control, 1 kHz RK4 plant,
  encoders, attitude-only Kalman filter told the torque, super-twisting law) flying the
  paper's stabilisation run in this process, ``--repeat`` times; simulated seconds per wall
  second and per CPU second of this process (the per-core figure: on a shared machine the
  wall clock also counts other work). One controller kind per ``--controllers`` entry.
* ``--campaign``: a comparison campaign (:mod:`.campaign`, figures off) into a temporary
  directory on the local process pool and, with ``--dask``, on a Dask LocalCluster of as
  many single-threaded worker processes, with the wall time of each and what that rate means
  for the issue's campaign (5 controllers x 10 scenarios x 20 seeds x 20 s).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from qst_mav import blas
from qst_mav.compare import campaign, engines
from qst_mav.compare.runs import Task, fly
from qst_mav.compare.scenarios import SCENARIOS
from qst_mav.sitl.plant.dynamics import kernel
from qst_mav.sitl.plant.dynamics import rk4 as rk4_py

ISSUE_SIM_S = 5 * 10 * 20 * 20.0  # the issue's campaign, in simulated seconds


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--controllers", default="sta", help="comma-separated controller.kind names")
    p.add_argument("--campaign", action="store_true", help="also time a campaign")
    p.add_argument("--runs", type=int, default=4, help="campaign: seeds per cell")
    p.add_argument("--scenarios", default="all", help="campaign: comma-separated or all")
    p.add_argument("--workers", type=int, default=None, help="campaign: processes (every core)")
    p.add_argument("--dask", action="store_true", help="campaign: also on a Dask LocalCluster")


def _loop(controller: str, duration_s: float, repeat: int) -> None:
    task = Task(controller, "stabilize", 0, duration_s)
    fly(Task(controller, "stabilize", 0, 0.2))  # imports and caches
    walls, cpus = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        trace = fly(task)[0]
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    w, c = min(walls), min(cpus)
    print(
        f"| {controller} | {len(trace)} | {w:.3f} | {duration_s / w:.1f}x | {c:.3f} | "
        f"{duration_s / c:.1f}x | {len(trace) / c:,.0f} |"
    )


def _campaign(args: argparse.Namespace, controllers: tuple[str, ...], engine: str) -> None:
    every = list(SCENARIOS)
    scen = tuple(every if args.scenarios == "all" else args.scenarios.split(","))
    with tempfile.TemporaryDirectory() as d:
        plan = campaign.Plan(
            controllers=controllers,
            scenarios=scen,
            runs=args.runs,
            seed=0,
            duration_s=args.duration,
            out_dir=Path(d),
            engine=engine,
            workers=args.workers,
        )
        t0 = time.perf_counter()
        out = campaign.run(plan)
        wall = time.perf_counter() - t0
    sim = out.ran * args.duration
    n = args.workers or engines.workers_default()
    issue_min = ISSUE_SIM_S / (sim / wall) / 60.0
    load = os.getloadavg()[0]
    print(
        f"| {engine} | {n} | {out.ran} | {wall:.1f} | {sim / wall:.1f}x | "
        f"{sim / wall / n:.1f}x | {issue_min:.1f} min | {load:.1f} |"
    )


def run(args: argparse.Namespace) -> int:
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    rk4 = "python (QST_MAV_JIT=0 or no numba)" if kernel() is rk4_py else "numba"
    print(f"plant RK4: {rk4}")
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    print(
        f"in-process closed loop, rig, stabilisation run of {args.duration:g} s, best of ", end=""
    )
    print(f"{args.repeat}")
    print(
        "| controller | cycles | wall (s) | x real time | CPU (s) | x real time per core |", end=""
    )
    print(" cycles per CPU s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    blas.single_thread()  # as a campaign worker runs: per core means one core
    for c in controllers:
        _loop(c, args.duration, args.repeat)
    if args.campaign:
        print()
        print(f"campaign: {', '.join(controllers)} x {args.scenarios} x {args.runs} seeds")
        print(
            "| engine | workers | runs | wall (s) | x real time | per worker | issue's campaign |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- |")
        _campaign(args, controllers, "local")
        if args.dask:
            _campaign(args, controllers, "dask")
    return 0
