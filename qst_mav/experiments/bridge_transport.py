"""The ``serial`` transport of ``qst-mav experiment``: the real daemon flies the ``sim`` rig
through the bridge over a baud-paced pseudo-terminal serial line, in real time.

    qst-mav experiment stabilize --transport serial

:class:`qst_mav.testing.bridge_pty.SimBridgePty` starts the relay and ``qst-mav bridge --rig sim``
(at the configuration's ``link.baud``, 921600 by default); ``qst-mav run --arm --log DIR
--summary`` connects to the companion's end as ``DEVICE,BAUD``, exactly as on the real rig with
a USB-serial cable. The trace joins the daemon's ``cycles.csv`` with the sim rig's ground-truth
log on vehicle time, as the MAVLink (UDP) transport does; the bridge's vehicle time is the
plant's time, so the two logs share one time base.

Differences from the UDP lockstep transport, by design: the loop runs on the wall clock, so a
run takes its duration in real time and is not bit-for-bit repeatable; the trace starts when the
daemon arms (a second or two after the plant started), not at 0, and disturbance pulses stay at
their plant times. Only the rig can be flown this way: the bridge drives four Quanser motors, so
the singularity experiment (a free body) needs ``--transport mavlink`` or ``inprocess``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from qst_mav.testing.bridge_pty import BridgeHarnessError, SimBridgePty

if TYPE_CHECKING:
    from qst_mav.experiments.inprocess import RunResult
    from qst_mav.experiments.runner import RunRequest

START_TIMEOUT_S = 30.0


def _error(msg: str) -> Exception:
    from qst_mav.experiments.runner import TransportError

    return TransportError(msg)


class _BridgeAlive:
    """What the daemon runner polls to notice a vehicle that died under it."""

    def __init__(self, bridge: SimBridgePty) -> None:
        self.bridge = bridge

    def poll(self) -> int | None:
        b = self.bridge._bridge
        return None if b is None or b.proc is None else b.proc.poll()


def run(req: RunRequest, progress: Callable[[float], None]) -> RunResult:
    """Fly one run over the serial line; raw logs in ``work_dir/serial-CONTROLLER/``."""
    from qst_mav.experiments.inprocess import RunResult
    from qst_mav.experiments.mavlink import _daemon_subprocess, join_logs

    cfg = req.cfg
    if cfg.actuators.kind != "quanser" or cfg.sensors.encoder_counts_per_rev <= 0:
        raise _error(
            f"the serial transport flies the Quanser rig through its bridge; {req.cfg_path} has "
            f"actuators.kind = {cfg.actuators.kind!r} and sensors.encoder_counts_per_rev = "
            f"{cfg.sensors.encoder_counts_per_rev}: use --transport mavlink or inprocess"
        )
    work = req.work_dir / f"serial-{req.controller}"
    work.mkdir(parents=True, exist_ok=True)
    truth = work / "truth.csv"
    args = [
        "--seed",
        str(req.seed),
        "--log",
        str(truth),
        "--initial-attitude",
        ",".join(repr(float(x)) for x in req.initial_q),
    ]
    first: list[float] = []

    def plant_progress(t_s: float) -> None:
        # The plant runs from the bridge's start; the flight from the daemon's.
        if not first:
            first.append(t_s)
        progress(max(0.0, t_s - first[0]))

    try:
        with SimBridgePty(
            req.cfg_path, cfg.link.baud, bridge_args=args, timeout_s=START_TIMEOUT_S
        ) as bridge:
            (work / "bridge.cmd").write_text(
                f"relay at {cfg.link.baud} baud: {bridge.rig_device} <-> {bridge.device}\n"
            )
            summary = _daemon_subprocess(
                req, bridge.connection_string, work, plant_progress, _BridgeAlive(bridge)
            )
        (work / "bridge.log").write_text("\n".join(bridge.lines) + "\n")
    except BridgeHarnessError as exc:
        raise _error(str(exc)) from None
    progress(req.duration_s)
    trace = join_logs(
        work / "cycles.csv",
        truth,
        cfg,
        initial_q=req.initial_q,
        seed=req.seed,
        duration_s=math.inf,
    )
    rejected: dict[str, int] = dict(summary.get("rejected_by_reason") or {})
    if not rejected and summary.get("rejected_samples"):
        rejected = {"samples": int(summary["rejected_samples"])}
    return RunResult(trace, rejected, None)
