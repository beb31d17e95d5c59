"""``qst-mav bridge``: the Quanser 3-DOF Hover (or its simulation) as a MAVLink 2 vehicle on a
serial line.

    qst-mav bridge --rig quanser|sim --serial DEVICE --baud N [--config FILE]

The first line on stdout is ``listening on DEVICE at N baud``; the link budget follows, then
events as ``t=SECONDS LEVEL text`` lines, and a ``bridge stats {...}`` JSON line at exit. Errors
go to stderr without a traceback: 2 for bad arguments or configuration, 1 when the rig or the
serial device fails (the motors are made safe first). SIGINT and SIGTERM put the motors in the
safe state (0 V, amplifiers off) and exit 0.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import signal
import sys
import time
from collections.abc import Callable
from types import FrameType

from qst_mav import cliargs, config
from qst_mav.bridge.budget import BudgetError
from qst_mav.bridge.rig import RIG_KINDS, Rig, RigError, open_rig
from qst_mav.bridge.serial_link import SerialLink
from qst_mav.bridge.vehicle import BridgeVehicle
from qst_mav.cliargs import UsageError
from qst_mav.errors import LinkError
from qst_mav.signing import Signing
from qst_mav.types import Quat

DEFAULT_CONFIG = "quanser_3dof"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", required=True, choices=RIG_KINDS, help="the real rig or the plant")
    p.add_argument(
        "--serial", required=True, metavar="DEVICE", help="serial device, e.g. /dev/ttyUSB0"
    )
    p.add_argument("--baud", required=True, type=int, metavar="N", help="baud rate, e.g. 921600")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML (default: the shipped quanser_3dof.toml, the rig with the paper's gains)",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing; key = SHA-256 of the file's stripped contents",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s")
    sim = p.add_argument_group("sim rig only")
    sim.add_argument("--seed", type=int, default=0, help="random seed of the plant (default 0)")
    g = sim.add_mutually_exclusive_group()
    g.add_argument("--initial-attitude", metavar="W,X,Y,Z", help="initial quaternion")
    g.add_argument("--initial-euler-deg", metavar="R,P,Y", help="initial ZYX Euler angles")
    sim.add_argument("--log", metavar="FILE", help="ground-truth CSV, one row per plant step")


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (UsageError, BudgetError) as exc:
        print(f"qst-mav bridge: error: {exc}", file=sys.stderr)
        return 2
    except (RigError, LinkError) as exc:
        print(f"qst-mav bridge: error: {exc}", file=sys.stderr)
        return 1


def _checked(args: argparse.Namespace) -> tuple[config.Config, Quat | None, Signing | None]:
    """The configuration, start attitude and signing, every argument checked before the
    serial port or the rig is touched."""
    if args.config is None:
        from qst_mav.configfile import shipped_config

        args.config = str(shipped_config(DEFAULT_CONFIG))
    cfg = config.load(args.config)
    if args.baud < 1200:
        raise UsageError(f"--baud must be at least 1200, got {args.baud}")
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UsageError(f"--duration must be a positive number of seconds, got {args.duration}")
    q0 = cliargs.initial_attitude(args)
    if args.rig != "sim" and (q0 is not None or args.log):
        raise UsageError("--initial-attitude, --initial-euler-deg and --log are for --rig sim")
    cliargs.seed(args.seed)
    if args.log:
        cliargs.output_file(args.log, "--log")
    key = cliargs.signing(args.signing_key, "bridge") if args.signing_key else None
    return cfg, q0, key


def _open(
    args: argparse.Namespace,
    cfg: config.Config,
    q0: Quat | None,
    key: Signing | None,
    clock: Callable[[], float],
) -> tuple[SerialLink, Rig, BridgeVehicle, float]:
    """The serial port, the rig and the vehicle on them; whatever opened is closed again if a
    later one fails."""
    link = SerialLink(args.serial, args.baud)
    opts: dict[str, object] = {}
    if args.rig == "sim":
        opts = {"seed": args.seed, "initial_attitude": q0, "log_path": args.log}
    try:
        rig = open_rig(args.rig, cfg, clock, **opts)
    except BaseException:
        link.close()
        raise
    # Vehicle time starts at the rig's time origin: for the sim rig that is the plant's t = 0,
    # so ATTITUDE_QUATERNION stamps and the ground-truth log share one time base.
    boot = float(getattr(rig, "t0_s", clock()))

    def log(level: str, text: str) -> None:
        print(f"t={clock() - boot:.3f} {level} {text}", flush=True)

    try:
        vehicle = BridgeVehicle(
            cfg, rig, link.queue, baud=args.baud, boot_s=boot, signing_key=key, log=log
        )
    except BaseException:
        rig.close()
        link.close()
        raise
    return link, rig, vehicle, boot


def _serve(
    vehicle: BridgeVehicle,
    link: SerialLink,
    clock: Callable[[], float],
    end: float | None,
    stop: list[str],
) -> None:
    """The vehicle's loop: step it, send what it queued, read what came, until ``end`` or a
    signal (``stop``)."""
    vehicle.start(clock())
    fd = link.fd
    stats = vehicle.stats
    deadline = math.inf
    while not stop:
        now = clock()
        if end is not None and now >= end:
            return
        if now > deadline:
            stats.wake_late_us_max = max(stats.wake_late_us_max, int((now - deadline) * 1e6))
        deadline = vehicle.step(now)
        link.flush()
        timeout = max(0.0, deadline - clock())
        wfds = [fd] if link.pending else []
        readable, _, _ = select.select([fd], wfds, [], timeout)
        if readable:
            data = link.read()
            if data:
                vehicle.on_bytes(data, clock())


def _shutdown(vehicle: BridgeVehicle, link: SerialLink, rig: Rig, reason: str) -> int:
    """Motors safe, queued frames out, ports closed, the stats line printed; 1 if stopping
    itself failed."""
    rc = 0
    try:
        vehicle.shutdown(reason)
        vehicle.stats.tx_dropped += link.tx_dropped_frames
        _drain(link, 0.2)
    except (RigError, LinkError) as exc:
        print(f"qst-mav bridge: error while stopping: {exc}", file=sys.stderr, flush=True)
        rc = 1
    finally:
        rig.close()
        link.close()
    stats: dict[str, object] = {**vehicle.stats.as_dict(), **vehicle.latency_summary()}
    stats["tx_bytes"] = link.tx_bytes
    stats["rx_bytes"] = link.rx_bytes
    print("bridge stats " + json.dumps(stats, sort_keys=True), flush=True)
    return rc


def _run(args: argparse.Namespace) -> int:
    cfg, q0, key = _checked(args)
    clock = time.monotonic
    link, rig, vehicle, boot = _open(args, cfg, q0, key, clock)
    stop: list[str] = []

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"listening on {args.serial} at {args.baud} baud", flush=True)
    end = None if args.duration is None else boot + args.duration
    rc = 0
    reason = "end of --duration"
    try:
        _serve(vehicle, link, clock, end, stop)
        if stop:
            reason = stop[0]
    except (RigError, LinkError) as exc:
        reason = "error"
        print(f"qst-mav bridge: error: {exc}", file=sys.stderr, flush=True)
        rc = 1
    finally:
        try:
            rc = _shutdown(vehicle, link, rig, reason) or rc
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    return rc


def _drain(link: SerialLink, timeout_s: float) -> None:
    """Send what is queued (the last STATUSTEXT), for at most ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while link.pending and time.monotonic() < end:
        link.flush()
        if link.pending:
            select.select([], [link.fd], [], max(0.0, end - time.monotonic()))
