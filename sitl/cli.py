"""``qst-mav sitl``: the bundled plant as a MAVLink 2 vehicle on UDP (real time or lockstep).

Like PX4 SITL it also streams to 127.0.0.1:14550 (ground station) and 127.0.0.1:14540
(offboard API) unless ``--no-px4-ports``, and answers the parameter protocol
(:mod:`qst_mav.sitl.params`). The first line on stdout is ``listening on HOST:PORT`` (the real port
when ``--listen`` asks for port 0); events follow as ``t=SECONDS text`` lines and a counter
summary at exit. Errors go to stderr: 2 for bad arguments, 3 when lockstep times out.
"""

from __future__ import annotations

import argparse
import math
import signal
import socket
import sys
from types import FrameType

import numpy as np

from qst_mav import cliargs, config
from qst_mav.cliargs import UsageError
from qst_mav.sitl.plant import Plant
from qst_mav.sitl.plant.truth_log import GroundTruthLog
from qst_mav.sitl.vehicle import LockstepTimeoutError, Vehicle

DEFAULT_LISTEN = "127.0.0.1:14560"
# Where PX4 SITL streams without being asked: a ground station (QGroundControl, MAVProxy) on
# 14550 and an offboard API (MAVSDK's udpin://0.0.0.0:14540) on 14540. Sending needs no bind,
# so any number of SITLs can stream there side by side.
PX4_OUTS = (("127.0.0.1", 14550), ("127.0.0.1", 14540))


def stream_outs(outs: list[tuple[str, int]], px4_ports: bool) -> tuple[tuple[str, int], ...]:
    """The fixed destinations: PX4's two (unless switched off), then each ``--out``, once."""
    dests: list[tuple[str, int]] = list(PX4_OUTS) if px4_ports else []
    for o in outs:
        if o not in dests:
            dests.append(o)
    return tuple(dests)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", required=True, metavar="CONFIG", help="shipped name (quanser_3dof) or TOML file"
    )
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help=f"UDP address to listen on (default {DEFAULT_LISTEN}; port 0 = any free port)",
    )
    p.add_argument(
        "--out",
        action="append",
        default=[],
        metavar="HOST:PORT",
        help="also stream to this address (repeatable), e.g. for MAVSDK's udpin://",
    )
    p.add_argument(
        "--no-px4-ports",
        dest="px4_ports",
        action="store_false",
        help="do not stream to 127.0.0.1:14550 (ground station) and 127.0.0.1:14540 (offboard "
        "API), as PX4 SITL does by default",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="while armed, advance one attitude period per matching actuator command",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s of vehicle time")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--initial-attitude", metavar="W,X,Y,Z", help="initial quaternion")
    g.add_argument("--initial-euler-deg", metavar="R,P,Y", help="initial ZYX Euler angles")
    p.add_argument("--log", metavar="FILE", help="ground-truth CSV, one row per plant step")
    p.add_argument("--armed", action="store_true", help="start armed")
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing; key = SHA-256 of the file's stripped contents",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="lockstep: give up after S s of wall time without an answer (default 10)",
    )


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except UsageError as exc:
        print(f"qst-mav sitl: error: {exc}", file=sys.stderr)
        return 2


def _bind(listen: tuple[str, int], text: str) -> tuple[socket.socket, str, int]:
    """The vehicle's UDP socket bound to ``listen`` (``text`` as the user wrote it)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind(listen)
    except OSError as exc:
        sock.close()
        raise UsageError(f"cannot listen on {text}: {exc.strerror or exc}") from None
    host, port = sock.getsockname()[:2]
    return sock, host, port


def _run(args: argparse.Namespace) -> int:
    cfg = config.load(args.config)
    listen = cliargs.resolve(args.listen, bind=True, what="--listen")
    outs = stream_outs([cliargs.resolve(o, what="--out") for o in args.out], args.px4_ports)
    cliargs.seed(args.seed)
    q0 = cliargs.initial_attitude(args)
    key = cliargs.signing(args.signing_key, "sitl") if args.signing_key else None
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UsageError(f"--duration must be a positive number of seconds, got {args.duration}")
    if not (args.lockstep_timeout > 0 and math.isfinite(args.lockstep_timeout)):
        raise UsageError(f"--lockstep-timeout must be positive, got {args.lockstep_timeout}")

    plant = Plant.from_config(cfg, np.random.default_rng(args.seed))
    if q0 is not None:
        plant.set_state(q0, plant.omega_rad_s)

    sock, host, port = _bind(listen, args.listen)
    try:
        log = GroundTruthLog(args.log) if args.log else None
    except OSError as exc:
        sock.close()
        raise UsageError(f"--log: cannot write {args.log}: {exc.strerror or exc}") from None

    vehicle = Vehicle(
        cfg,
        plant,
        sock,
        outs=outs,
        lockstep=args.lockstep,
        armed=args.armed,
        duration_s=args.duration,
        log=log,
        signing_key=key,
        lockstep_timeout_s=args.lockstep_timeout,
        events=sys.stdout,
    )

    def _stop(signum: int, frame: FrameType | None) -> None:
        vehicle.stop_requested = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"listening on {host}:{port}", flush=True)
    rc = 0
    try:
        vehicle.run()
    except LockstepTimeoutError as exc:
        print(f"qst-mav sitl: error: {exc}", file=sys.stderr, flush=True)
        rc = 3
    finally:
        vehicle.close()
        sock.close()
        for s, h in old.items():
            signal.signal(s, h)
        print(vehicle.summary(), flush=True)
    return rc
