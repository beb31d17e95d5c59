"""``qst-mav experiment stabilize|track|robust|singularity``: the paper's experiments.

Writes ``DIR/metrics.json``, ``DIR/*.png``, ``DIR/trace*.csv``, ``DIR/config.toml`` (the
configuration the run used) and ``DIR/run.json`` (options, wall time, verdicts); prints the
verdicts. Exit status 0 when every threshold of the experiment is met, 1 when one is not (the
files are written either way), 2 for bad input.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from qst_mav import cliargs
from qst_mav.config import MAX_RUN_S, ConfigError
from qst_mav.experiments import runner


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", choices=runner.EXPERIMENTS, help="which experiment")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration (default: the shipped quanser_3dof_designed.toml, the gain "
        "designer's rig config; free_body.toml for singularity; the paper's own gains on the "
        "rig: configs/quanser_3dof.toml; the earlier default, k1 retuned and implicit: "
        "configs/quanser_3dof_tuned.toml)",
    )
    p.add_argument("--out", metavar="DIR", help="output directory (default results/EXPERIMENT)")
    p.add_argument(
        "--transport",
        choices=tuple(runner.TRANSPORTS),
        default="mavlink",
        help="mavlink (default): the SITL in lockstep over UDP and the qst-mav run daemon; "
        "inprocess: the same stages in one process, no sockets; serial: the sim rig through "
        "qst-mav bridge over a baud-paced pseudo-terminal, in real time",
    )
    p.add_argument(
        "--discretization",
        choices=runner.DISCRETIZATIONS,
        help="super-twisting discretization (default: the config's)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the plant (default 0)")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated seconds (default: the config's experiment.*duration_s)",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="also fly the explicit discretization (implicit when flying explicit) into "
        "DIR/compare-OTHER and draw "
        "DIR/chattering.png comparing their torques",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change one setting of the configuration for this run (repeatable; VALUE in TOML "
        "syntax or a bare word), e.g. --set controller.error=paper; written to DIR/config.toml",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


@contextmanager
def _progress(quiet: bool) -> Iterator[runner.ProgressFactory]:
    """rich progress bars in simulated seconds, one per flight."""
    if quiet:
        yield runner._no_progress
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.1f} s simulated"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as bar:

        def factory(label: str, total_s: float) -> Callable[[float], None]:
            task = bar.add_task(label, total=total_s)

            def update(t_s: float) -> None:
                bar.update(task, completed=min(t_s, total_s))

            return update

        yield factory


def run(args: argparse.Namespace) -> int:
    if args.duration is not None:
        cliargs.positive(args.duration, "--duration", hi=MAX_RUN_S)
    config_path = cliargs.config_file(args.config) if args.config else None
    cliargs.seed(args.seed)
    cliargs.output_dir(args.out or Path("results") / args.experiment, "--out")
    try:
        overrides = tuple(runner.parse_override(x) for x in args.set)
    except ValueError as exc:
        print(f"qst-mav experiment: error: {exc}", file=sys.stderr)
        return 2
    opts = runner.Options(
        experiment=args.experiment,
        config_path=config_path,
        out_dir=Path(args.out) if args.out else None,
        transport=args.transport,
        discretization=args.discretization,
        seed=args.seed,
        duration_s=args.duration,
        compare=args.compare,
        overrides=overrides,
    )
    try:
        with _progress(args.quiet) as progress:
            outcome = runner.run_experiment(opts, progress)
    except ConfigError:
        raise  # cli.main prints it
    except (ValueError, OSError, runner.TransportError) as exc:
        print(f"qst-mav experiment: error: {exc}", file=sys.stderr)
        return 2
    m = outcome.metrics
    print(f"{args.experiment}: wrote {outcome.out_dir}/metrics.json and the figures")
    for key in (
        "converged",
        "settling_time_s",
        "final_error_deg",
        "rmse_deg",
        "max_error_deg_after_settle",
        "saturation_fraction",
    ):
        print(f"  {key}: {_fmt(m[key])}")
    print(f"  torque_total_variation_nm: {_fmt(m['torque_total_variation_nm'])}")
    if "euler" in m:
        print(f"  euler controller failed: {m['euler']['failed']}: {m['euler']['failure']}")
    if outcome.compare_metrics is not None:
        c = outcome.compare_metrics
        print(
            f"  {c['discretization']}: final_error_deg {_fmt(c['final_error_deg'])}, "
            f"torque_total_variation_nm {_fmt(c['torque_total_variation_nm'])}"
        )
    for check in outcome.checks:
        print(f"  {'PASS' if check.ok else 'FAIL'} {check.what}")
    return 0 if outcome.passed else 1


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return "null" if v is None else str(v)
