"""``qst-mav run``: the command line of the companion daemon (exit status:
:mod:`qst_mav.daemon.lifetime`)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from qst_mav import blas
from qst_mav.control.factory import reference_from_config
from qst_mav.daemon.lifetime import (
    DEFAULT_GIVE_UP_S,
    EXIT_ERROR,
    EXIT_VEHICLE_LOST,
    exit_status,
    lost_message,
)
from qst_mav.daemon.process import set_realtime, setup_logging
from qst_mav.daemon.wiring import run_daemon
from qst_mav.link import LinkError

if TYPE_CHECKING:
    from qst_mav.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = (
        "exit status: 0 the run ended as asked (signal, --duration, --vehicle-time, --timeout); "
        "1 an error (no vehicle, the link, a file); 2 a bad argument or configuration; "
        f"{EXIT_VEHICLE_LOST} the vehicle was lost (no valid attitude for --give-up S, or "
        "still silent when --duration or --timeout ended the run)"
    )
    p.add_argument(
        "--config", required=True, metavar="CONFIG", help="shipped name (quanser_3dof) or TOML file"
    )
    p.add_argument(
        "--connect",
        metavar="CONN",
        help="pymavlink connection string (udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, "
        "/dev/ttyACM0 with the config's link.baud, or DEVICE,BAUD) or MAVSDK URL "
        "(udpin://HOST:PORT, tcpout://HOST:PORT, serial:///dev/ttyUSB0:921600), with either "
        "backend. Default: link.connect",
    )
    p.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink")
    _add_flight_arguments(p)
    _add_output_arguments(p)
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="run under SCHED_FIFO at priority N (1-99; needs CAP_SYS_NICE)",
    )
    p.add_argument("--cpu", type=int, metavar="N", help="pin the daemon to CPU N")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def _add_flight_arguments(p: argparse.ArgumentParser) -> None:
    """What to fly and when the run ends."""
    p.add_argument(
        "--reference",
        default="hold",
        metavar="SPEC",
        help="hold | hold:r,p,y | step:r,p,y[,t_s] | sine:AXIS,AMP_DEG,FREQ_HZ | sine | "
        "file:PATH (deg; default hold)",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop S s (the daemon's clock) after the first valid sample, even if the "
        "vehicle has gone (default: run)",
    )
    p.add_argument(
        "--vehicle-time",
        type=float,
        metavar="S",
        help="stop after S s of vehicle time flown (lockstep runs, where the vehicle's clock "
        "is not ours; combine with --timeout to bound the wall time too)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="stop after S s of wall time from the start, handshake included, whatever the "
        "vehicle does (default: none)",
    )
    p.add_argument(
        "--give-up",
        type=float,
        default=DEFAULT_GIVE_UP_S,
        metavar="S",
        help="end with exit status 3 when no valid attitude has come for S s (the vehicle "
        f"stopped and did not come back); 0: never (default {DEFAULT_GIVE_UP_S:g})",
    )
    p.add_argument(
        "--arm",
        action="store_true",
        help="send MAV_CMD_COMPONENT_ARM_DISARM (arm) after the handshake",
    )


def _add_output_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--log", metavar="DIR", help="write DIR/cycles.csv (every cycle) and DIR/traffic.tlog"
    )
    p.add_argument("--summary", metavar="FILE.json", help="also write the summary here")
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing; key = SHA-256 of the file's stripped contents; unsigned "
        "incoming packets are rejected and counted",
    )


def check_args(args: argparse.Namespace, cfg: Config) -> str:
    """Every option of ``qst-mav run`` checked before the link opens (UsageError naming the
    option: exit 2); returns the connection string."""
    from qst_mav import cliargs
    from qst_mav.signing import load_key

    given = args.connect is not None
    connect: str = args.connect if given else cfg.link.connect
    cliargs.check_connection(connect, "--connect" if given else f"{cfg.source}: link.connect")
    if args.duration is not None:
        cliargs.positive(args.duration, "--duration")
    if args.vehicle_time is not None:
        cliargs.positive(args.vehicle_time, "--vehicle-time")
    if args.timeout is not None:
        cliargs.positive(args.timeout, "--timeout")
    if args.give_up != 0 and not (math.isfinite(args.give_up) and args.give_up > 0):
        raise cliargs.UsageError(
            f"--give-up must be seconds > 0, or 0 for never; got {args.give_up}"
        )
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise cliargs.UsageError(f"--rt-priority must be 1..99, got {args.rt_priority}")
    if args.signing_key:
        try:
            load_key(args.signing_key)
        except LinkError as exc:
            raise cliargs.UsageError(f"--signing-key: {exc}") from None
    if args.summary:
        cliargs.output_file(args.summary, "--summary")
    if args.log:
        cliargs.output_dir(args.log, "--log")
    try:
        reference_from_config(args.reference, cfg)
    except ValueError as exc:
        raise cliargs.UsageError(f"--reference: {exc}") from None
    return connect


def run(args: argparse.Namespace) -> int:
    from qst_mav import config

    setup_logging(logging.DEBUG if args.verbose else logging.INFO)
    cfg = config.load(args.config)
    connect = check_args(args, cfg)
    try:
        set_realtime(args.rt_priority, args.cpu)
        blas.single_thread()  # no BLAS threads spinning on the autopilot's cores
        summary = run_daemon(
            cfg,
            connect=connect,
            backend=args.backend,
            reference_spec=args.reference,
            duration_s=args.duration,
            vehicle_time_s=args.vehicle_time,
            log_dir=Path(args.log) if args.log else None,
            signing_key_path=args.signing_key,
            arm=args.arm,
            wall_timeout_s=args.timeout,
            give_up_s=args.give_up or None,
        )
    except (LinkError, ValueError, OSError) as exc:
        print(f"qst-mav run: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    text = json.dumps(summary)
    print(text, flush=True)
    if args.summary:
        try:
            Path(args.summary).write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            print(f"qst-mav run: error: --summary {args.summary}: {exc}", file=sys.stderr)
            return EXIT_ERROR
    lost = lost_message(summary)
    if lost is not None:
        print(f"qst-mav run: {lost}", file=sys.stderr)
    return exit_status(summary)
