"""``qst-mav bench NAME``: rerunnable benchmarks; each writes numbers, never asserts timings.

Every benchmark is a module of this package (the one place for them) exposing
``add_arguments(parser)`` and ``run(args) -> int``; results are written down in BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import importlib

# name -> one-line help; the benchmark is the module ``qst_mav.bench.NAME``
BENCHMARKS: dict[str, str] = {
    "quat": "plain floats against numpy for single-quaternion math",
    "controller": "controller update cost, explicit vs implicit chatter",
    "plant": "SITL plant steps/s in-process and lockstep over UDP",
    "latency": "daemon vs SITL: processing/end-to-end latency, CPU",
    "bridge": "rig bridge cost per cycle; serial read-to-apply latency",
    "loop": "in-process closed loop x real time (rig, 250 Hz / 1 kHz); --campaign: pool vs Dask",
    "estimator": "rate estimators on the SITL plant: RMS error, lag, cost, with and without gyro",
    "monitor": "qst-mav monitor: msgs/s taken in with the dashboard drawing",
    "discretizations": "explicit, implicit, proper STA on the rig: settling, TV, saturation",
    "sta_noise": "comparison runs with one change each: steady error, torque TV, s RMS",
    "relay_link": "real-time SITL and daemon through a UDP relay holding each datagram: error",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, help_ in BENCHMARKS.items():
        module = f"{__name__}.{name}"
        bp = sub.add_parser(name, help=help_, description=help_)
        bp.set_defaults(_bench_module=module)
        # Each benchmark's options are added here: argparse cannot defer them (a REMAINDER
        # positional rejects a leading "--option", CPython issue 61252 / bpo-17050), so the
        # benchmark modules are imported when ``qst-mav bench`` runs, and only then.
        importlib.import_module(module).add_arguments(bp)


def run(args: argparse.Namespace) -> int:
    mod = importlib.import_module(args._bench_module)
    return int(mod.run(args) or 0)
