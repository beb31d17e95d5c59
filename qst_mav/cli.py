"""The ``qst-mav`` command line: one program, a subcommand per job.

Each subcommand lives in the module that owns the feature, which exposes
``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the subcommand being run
is imported, so ``qst-mav --help`` stays fast and a job never pays for another job's imports.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from qst_mav import __version__
from qst_mav.cliargs import UsageError
from qst_mav.config import ConfigError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "config": ("qst_mav.config_cmd", "shipped configurations: list, show, copy"),
    "bench": ("qst_mav.bench", "run a benchmark and print its numbers"),
    "gains": ("qst_mav.control.gains", "super-twisting gain conditions, gamma, T_r (eq 38-43)"),
    "run": ("qst_mav.daemon", "the companion daemon: fly a vehicle over MAVLink"),
    "demo": ("qst_mav.demo", "SITL + daemon: the paper's stabilisation test, plotted"),
    "sitl": ("qst_mav.sitl.cli", "the bundled plant as a MAVLink vehicle (real time or lockstep)"),
    "experiment": ("qst_mav.experiments.cli", "the paper's four experiments, figures, metrics"),
    "compare": ("qst_mav.compare.cli", "controllers x scenarios x seeds: runs, summary, figures"),
    "bridge": ("qst_mav.bridge.cli", "the Quanser rig (or its simulation) on a serial line"),
    "monitor": ("qst_mav.monitor", "live MAVLink telemetry dashboard, snapshot or .tlog playback"),
    "plot": ("qst_mav.plot", "plot a cycles.csv or a .tlog to PNG (attitude, rates, torques, s)"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="qst-mav",
        description="Quaternion super-twisting attitude control as a MAVLink companion daemon.",
    )
    parser.add_argument("--version", action="version", version=f"qst-mav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == command:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in args_list if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(args_list)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (ConfigError, UsageError) as exc:
        print(f"qst-mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
