"""Discretizations compared on the rig model (docs/EXPERIMENTS.md, "Discretizations compared").

Flies the in-process closed loop (the daemon's pipeline against the SITL plant, encoders only,
the attitude-only Kalman filter told the commanded torque) on a config for each discretization
and prints, per run: settling (2 %) and final error from the paper's start, the torque total
variation per axis over the 20 s and over its last 10 s (steady state, where only noise moves
the torque), the saturated fraction after 1.5 s, and the steady error under a constant
disturbance on every axis. Every number comes from ``qst_mav.experiments.metrics``.

    qst-mav bench discretizations [--config NAME|FILE] [--disc D ...]
        [--set SECTION.KEY=JSON ...]

The runs are deterministic (the rig has no random source: encoder quantization is the noise),
so ``--seed`` changes nothing on the shipped rig configs.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from qst_mav import config, configfile
from qst_mav.cliargs import UsageError
from qst_mav.experiments import inprocess, metrics

DISCS = ("explicit", "implicit", "proper")


def fly_hold(raw: dict[str, Any], changes: dict[str, Any], seconds: float, seed: int) -> Any:
    """The trace of a raw rig config with ``changes``, pulses off, holding level from its
    ``experiment.initial_attitude``, in process."""
    cfg = config.load_dict(configfile.edit(raw, {"disturbance.pulses": [], **changes}))
    return inprocess.run(
        cfg,
        reference_spec="hold",
        initial_q=cfg.experiment.initial_attitude,
        duration_s=seconds,
        seed=seed,
    ).trace


def measure(raw: dict[str, Any], disc: str, changes: dict[str, Any], seed: int) -> dict[str, Any]:
    ch = {"controller.discretization": disc, **changes}
    tr = fly_hold(raw, ch, 20.0, seed)
    m = metrics.compute(tr)
    steady = tr.t_s >= tr.t_s[-1] - 10.0
    late = tr.t_s >= tr.t_s[0] + 1.5
    d = fly_hold(raw, {**ch, "disturbance.constant_nm": [0.1, 0.1, 0.1]}, 20.0, seed)
    dm = metrics.compute(d)
    return {
        "discretization": disc,
        "settling_s": m["settling_time_s"],
        "final_error_deg": m["final_error_deg"],
        "tv_20s_nm": [round(x, 2) for x in m["torque_total_variation_nm"]],
        "tv_last10s_nm": [round(x, 2) for x in metrics.total_variation(tr.tau_nm[steady])],
        "saturated_after_1.5s": float(np.mean(np.any(tr.saturated[late], axis=1))),
        "const_0.1nm_final_error_deg": dm["final_error_deg"],
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="quanser_3dof_tuned", help="a shipped name or a path")
    p.add_argument("--disc", action="append", choices=DISCS, help="default: all three")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    p.add_argument("--seed", type=int, default=0)


def _setting(text: str) -> tuple[str, Any]:
    key, eq, value = text.partition("=")
    try:
        if not (eq and key):
            raise ValueError("expected SECTION.KEY=JSON")
        return key, json.loads(value)
    except ValueError as exc:
        raise UsageError(f"--set {text!r}: {exc}") from None


def run(a: argparse.Namespace) -> int:
    raw = configfile.read_raw(config.resolve_path(a.config))
    changes = dict(_setting(t) for t in a.set)
    for disc in a.disc or DISCS:
        try:
            row = measure(raw, disc, changes, a.seed)
        except config.ConfigError as exc:  # e.g. k3, k4 with another discretization
            row = {"discretization": disc, "error": str(exc)}
        print(json.dumps(row), flush=True)
    return 0
