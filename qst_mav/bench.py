"""``qst-mav bench NAME``: rerunnable benchmarks; each writes numbers, never asserts timings.

Each benchmark lives beside the code it measures and exposes ``add_arguments(parser)`` and
``run(args) -> int``; only the one being run is imported.
"""

from __future__ import annotations

import argparse
import importlib

# name -> (module, one-line help)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "quat": ("qst_mav.quat_bench", "plain floats against numpy for single-quaternion math"),
    "controller": ("qst_mav.control.bench", "controller update cost, explicit vs implicit chatter"),
    "plant": ("qst_mav.sitl.bench", "SITL plant steps/s in-process and lockstep over UDP"),
    "latency": ("qst_mav.latency_bench", "daemon vs SITL: processing/end-to-end latency, CPU"),
    "bridge": ("qst_mav.bridge.bench", "rig bridge cost per cycle; serial read-to-apply latency"),
    "loop": (
        "qst_mav.compare.bench",
        "in-process closed loop x real time (rig, 250 Hz / 1 kHz); --campaign: pool vs Dask",
    ),
    "estimator": (
        "qst_mav.estimation.bench",
        "rate estimators on the SITL plant: RMS error, lag and cost, with and without gyro",
    ),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (module, help_) in BENCHMARKS.items():
        bp = sub.add_parser(name, help=help_, description=help_)
        bp.set_defaults(_bench_module=module)
        # Each benchmark's options are added here: argparse cannot defer them (a REMAINDER
        # positional rejects a leading "--option", CPython issue 61252 / bpo-17050), so the
        # benchmark modules are imported when ``qst-mav bench`` runs, and only then.
        importlib.import_module(module).add_arguments(bp)


def run(args: argparse.Namespace) -> int:
    mod = importlib.import_module(args._bench_module)
    return int(mod.run(args) or 0)
