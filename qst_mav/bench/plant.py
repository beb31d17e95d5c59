"""``qst-mav bench plant``: plant steps per second in-process, and lockstep steps per second
through a ``qst-mav sitl --lockstep`` subprocess answered over UDP by a minimal pymavlink peer
(so the number is the vehicle's own ceiling, not a controller's)."""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from qst_mav import cliargs, config
from qst_mav.sitl.plant import Plant
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.mavclient import MavClient

CONFIGS = ("quanser_3dof", "free_body", "paper")


def in_process(name: str, steps: int, repeat: int) -> dict[str, Any]:
    """Best-of-repeat plant steps per second with a control held (actuators, stops active)."""
    cfg = config.load(name)
    best = 0.0
    for _ in range(repeat):
        p = Plant.from_config(cfg, np.random.default_rng(0))
        p.command_controls((0.05, -0.05, 0.02))
        t0 = time.perf_counter()
        for _ in range(steps):
            p.step()
        best = max(best, steps / (time.perf_counter() - t0))
    return {"config": name, "steps": steps, "steps_per_s": best, "us_per_step": 1e6 / best}


def lockstep_udp(name: str, duration_s: float, log: str | None) -> dict[str, Any]:
    """Run a lockstep vehicle for duration_s of simulated time, answering each attitude sample
    at once with zero controls; wall-clock steps and control cycles per second."""
    args = ["--config", name, "--lockstep", "--armed",
            "--duration", str(duration_s)]  # fmt: skip
    if log:
        args += ["--log", log]
    with SitlProcess(args) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        cycles = 0
        t0 = t1 = 0.0
        zeros = [0.0] * 8
        while sitl.poll() is None:
            for m in c.recv(0.5):
                if m.get_type() == "ATTITUDE_QUATERNION":
                    if cycles == 0:
                        t0 = time.perf_counter()
                    c.controls(m.time_boot_ms * 1000, zeros)
                    cycles += 1
                    t1 = time.perf_counter()
        rc = sitl.wait(10.0)
        summary = sitl.lines[-1] if sitl.lines else ""
    if rc != 0:
        raise SystemExit(f"qst-mav bench plant: the SITL exited with {rc}")
    steps = round(duration_s / config.load(args[1]).plant.step_s)
    wall = t1 - t0
    return {
        "config": name,
        "log": bool(log),
        "sim_s": duration_s,
        "wall_s": wall,
        "cycles_per_s": (cycles - 1) / wall,
        "steps_per_s": steps / wall,
        "real_time_factor": duration_s / wall,
        "summary": summary,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=100_000, help="in-process steps per repeat")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--lockstep-s", type=float, default=10.0, help="simulated s over UDP (0: skip)")
    p.add_argument("--log", metavar="FILE", help="also write the ground-truth log in lockstep")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    if args.steps < 1 or args.repeat < 1 or not 0 <= args.lockstep_s < math.inf:
        raise SystemExit("qst-mav bench plant: --steps, --repeat must be >= 1, --lockstep-s >= 0")
    if args.log:
        cliargs.output_file(args.log, "--log")  # before the runs, not in the SITL afterwards
    rows = [in_process(n, args.steps, args.repeat) for n in CONFIGS]
    ls = []
    if args.lockstep_s > 0:
        ls.append(lockstep_udp("quanser_3dof", args.lockstep_s, None))
        ls.append(lockstep_udp("free_body", args.lockstep_s, None))
        if args.log:
            ls.append(lockstep_udp("quanser_3dof", args.lockstep_s, args.log))
    if args.json:
        print(json.dumps({"in_process": rows, "lockstep_udp": ls}, indent=2))
        return 0
    print(f"{'in-process':<14} {'steps/s':>10} {'us/step':>8}")
    for r in rows:
        print(f"{r['config']:<14} {r['steps_per_s']:>10,.0f} {r['us_per_step']:>8.2f}")
    if ls:
        print(f"\n{'lockstep UDP':<14} {'log':>4} {'steps/s':>10} {'cycles/s':>9} {'x real':>7}")
        for r in ls:
            print(
                f"{r['config']:<14} {'yes' if r['log'] else 'no':>4} {r['steps_per_s']:>10,.0f} "
                f"{r['cycles_per_s']:>9,.0f} {r['real_time_factor']:>7.1f}"
            )
    return 0
