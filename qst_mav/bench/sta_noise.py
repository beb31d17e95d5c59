"""Where the super-twisting law's torque activity and its constant-disturbance error come from
(docs/STA_NOISE.md): the comparison's runs (``qst_mav.compare``) with one thing changed.

    qst-mav bench sta_noise [--controllers NAME,...] [--seeds N]
        [--scenario constant] [--set SECTION.KEY=JSON ...]

For each controller (``qst-mav compare`` names, variants ``KIND@CONFIG`` included) and seed,
flies SCENARIO as the comparison does, and again with each ``--set`` change applied to both
sides (e.g. ``disturbance.constant_nm=[0,0,0]``, ``sensors.encoder_counts_per_rev=1000000``),
and prints per run: the settling time and, with pulses, their peak and recovery (when
defined), the steady error (largest error over the last 2 s), the mean error over
the last 2 s, the torque total variation over the run and over its last 10 s per axis, and
the RMS of the sliding variable s over the last 10 s (rad/s), and on a plant with encoders how
often the true attitude crossed a count boundary in those 10 s (roll, pitch, yaw): at rest the
torque activity is about a fixed amount per crossing, so the crossings say how hard the rest
loop hunts (docs/COMPARISON.md, "What is behind"). A change goes on last, over the scenario's
and the controller's own keys, so ``controller.k3=[...]`` changes a variant too.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from qst_mav.compare import metrics, runs
from qst_mav.encoder_model import encoder_counts
from qst_mav.experiments import metrics as em


def fly(task: runs.Task, extra: dict[str, object]) -> dict[str, object]:
    tr, vehicle, spec = runs.fly(task, None, extra)
    row = metrics.row(tr, vehicle, spec)
    late = tr.t_s >= tr.t_s[-1] - 10.0
    extra_keys = ("settling_time_s", "pulse_peak_deg", "pulse_recovery_s")
    shown = {k: round(row[k], 4) for k in extra_keys if _finite(row.get(k))}
    return {
        **shown,
        "steady_error_deg": round(row["steady_error_deg"], 4),
        "final_error_deg": round(row["final_error_deg"], 4),
        "tv_nm": round(row["torque_tv_nm"], 1),
        "tv_last10s_nm": [round(x, 2) for x in em.total_variation(tr.tau_nm[late])],
        "s_rms_last10s": [round(float(x), 5) for x in np.sqrt(np.mean(tr.s[late] ** 2, axis=0))],
        **_crossings(tr.q[late], vehicle.sensors.encoder_counts_per_rev),
    }


def _crossings(q: np.ndarray, counts_per_rev: int | None) -> dict[str, list[int]]:
    """``count_crossings_last10s``: count changes of the true attitude per axis (roll, pitch,
    yaw), none without encoders."""
    if not counts_per_rev:
        return {}
    c = np.array([encoder_counts(tuple(row), counts_per_rev) for row in q])[:, ::-1]
    return {"count_crossings_last10s": [int(x) for x in np.count_nonzero(np.diff(c, axis=0), 0)]}


def _finite(x: object) -> bool:
    return isinstance(x, float) and math.isfinite(x)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controllers", default="sta-designed,px4-cascade,lqr")
    p.add_argument("--scenario", default="constant")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON")


def run(a: argparse.Namespace) -> int:
    variants: list[dict[str, object]] = [{}]
    for text in a.set:
        key, _, value = text.partition("=")
        variants.append({key: json.loads(value)})
    for name in a.controllers.split(","):
        for seed in range(a.seeds):
            task = runs.Task(name, a.scenario, seed, 20.0)
            for extra in variants:
                out = {"controller": name, "seed": seed, "change": extra, **fly(task, extra)}
                print(json.dumps(out), flush=True)
    return 0
