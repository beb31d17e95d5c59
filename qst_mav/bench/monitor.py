"""How fast ``qst-mav monitor`` takes in MAVLink, with its dashboard drawing at 4 Hz.

    qst-mav bench monitor [--rates 1000,2000,5000,10000,20000] [--duration 3]

Three numbers:

1. per message, in process: pymavlink's MAVLink 2 parser plus the monitor's accounting
   (``Telemetry.on_message``), on pre-encoded ATTITUDE_QUATERNION frames: the ceiling of one core;
2. per dashboard frame: building and rendering the rich dashboard (160 columns) of a populated
   telemetry into a string;
3. end to end: a sender process streams ATTITUDE_QUATERNION over UDP on 127.0.0.1 at each rate
   (one message per datagram, sequence numbers running) into the real receive loop with the
   real dashboard redrawing at 4 Hz into an off-screen terminal; lost = gaps in the sequence
   numbers the monitor saw, checked against what the sender says it sent.

The machine is shared: run it on a quiet machine, or read the ratios rather than the absolutes.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import multiprocessing as mp
import os
import socket
import time
from typing import Any

from qst_mav.cliargs import UsageError

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2
from rich.console import Console

from qst_mav.monitor import dashboard as run_dashboard
from qst_mav.monitor.dashboard import Status, render
from qst_mav.monitor.source import LiveSource, open_connection
from qst_mav.monitor.telemetry import Telemetry


class _Sink:
    def write(self, _buf: bytes) -> None:
        pass


def frames(n: int, system: int = 1, component: int = 1) -> list[bytes]:
    """n ATTITUDE_QUATERNION frames with sequence numbers 0, 1, ... (mod 256)."""
    mav = mavlink2.MAVLink(_Sink(), srcSystem=system, srcComponent=component)
    out = []
    for i in range(n):
        msg = mav.attitude_quaternion_encode(i, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0, 0, 0, 0])
        out.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def per_message_us(n: int = 50_000) -> dict[str, float]:
    bufs = frames(n)
    parser = mavlink2.MAVLink(_Sink())
    parser.robust_parsing = True
    t0 = time.perf_counter()
    msgs = [parser.parse_char(b) for b in bufs]
    t1 = time.perf_counter()
    telem = Telemetry()
    for i, m in enumerate(msgs):
        telem.on_message(m, i * 1e-3)
    t2 = time.perf_counter()
    parse_us = (t1 - t0) / n * 1e6
    account_us = (t2 - t1) / n * 1e6
    return {
        "parse_us": parse_us,
        "account_us": account_us,
        "ceiling_msgs_per_s": 1e6 / (parse_us + account_us),
    }


def frame_ms(repeat: int = 20) -> float:
    parser = mavlink2.MAVLink(_Sink())
    mav = mavlink2.MAVLink(_Sink(), srcSystem=1, srcComponent=1)
    telem = Telemetry()
    t = 0.0
    for i in range(2500):  # 10 s of a 250 Hz vehicle with the daemon's internals at 20 Hz
        t = i * 0.004
        msgs = [
            mav.attitude_quaternion_encode(i, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0, 0, 0, 0]),
            mav.actuator_control_target_encode(i, 0, [0.1, -0.2, 0.3, 0.5, 0, 0, 0, 0]),
        ]
        if i % 12 == 0:
            msgs.append(mav.named_value_float_encode(i, b"st_err_deg", 0.01 * i))
            msgs.append(mav.debug_vect_encode(b"st_s", i, 0.1, 0.2, 0.3))
        for m in msgs:
            telem.on_message(parser.parse_char(m.pack(mav)), t)
    console = Console(file=io.StringIO(), width=160, force_terminal=True)
    status = Status(conn="bench", source="live", elapsed_s=t, msgs_per_s=500.0)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        console.print(render(telem, t, status, 160))
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def _sender(port: int, rate_hz: float, duration_s: float, start: Any, sent: Any) -> None:
    bufs = frames(256)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start.wait()
    slot_s = 0.001
    per_slot = rate_hz * slot_s
    t0 = time.perf_counter()
    n = 0
    due = 0.0
    while True:
        now = time.perf_counter() - t0
        if now >= duration_s:
            break
        due += per_slot
        while n < due:
            sock.sendto(bufs[n & 255], ("127.0.0.1", port))
            n += 1
        sleep = (int(now / slot_s) + 1) * slot_s - (time.perf_counter() - t0)
        if sleep > 0:
            time.sleep(sleep)
    sent.value = n


def end_to_end(rate_hz: float, duration_s: float) -> dict[str, float]:
    link = open_connection("udpin:127.0.0.1:0", 115200)
    port = link.port.getsockname()[1]
    telem = Telemetry()
    src = LiveSource(link, telem, send_heartbeat=False)
    ctx = mp.get_context("fork")
    start, sent = ctx.Event(), ctx.Value("q", 0)
    proc = ctx.Process(target=_sender, args=(port, rate_hz, duration_s, start, sent))
    proc.start()
    console = Console(file=io.StringIO(), width=160, force_terminal=True)
    args = argparse.Namespace(conn="bench", speed=1.0, record=None, window=2.0)
    cpu0 = time.process_time()
    start.set()
    run_dashboard(args, src, telem, None, console=console, duration_s=duration_s + 0.3)
    cpu = time.process_time() - cpu0
    proc.join(5.0)
    link.close()
    received, lost, _ = telem.link_totals()
    n_sent = int(sent.value)
    return {
        "rate_hz": rate_hz,
        "sent_per_s": n_sent / duration_s,
        "sent": n_sent,
        "received": received,
        "lost_seq": lost,
        "missing": n_sent - received,
        "loss_percent": 100.0 * (n_sent - received) / n_sent if n_sent else float("nan"),
        "monitor_cpu_percent": 100.0 * cpu / (duration_s + 0.3),
    }


def _rates(text: str) -> list[float]:
    try:
        rates = [float(r) for r in text.split(",")]
    except ValueError:
        raise UsageError(f"--rates {text!r}: comma-separated numbers") from None
    if not all(math.isfinite(r) and r > 0 for r in rates):
        raise UsageError(f"--rates {text!r}: each rate must be > 0")
    return rates


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rates", default="1000,2000,5000,10000,20000", help="msgs/s, comma-separated")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per rate")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    rates = _rates(args.rates)
    result: dict[str, Any] = {
        "per_message": per_message_us(),
        "frame_ms": frame_ms(),
        "end_to_end": [end_to_end(r, args.duration) for r in rates],
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    pm = result["per_message"]
    print(
        f"per message: parse {pm['parse_us']:.2f} us + account {pm['account_us']:.2f} us "
        f"-> ceiling {pm['ceiling_msgs_per_s']:.0f} msgs/s on one core"
    )
    print(f"dashboard frame (160 columns): {result['frame_ms']:.1f} ms")
    print(
        f"{'asked/s':>8} {'sent/s':>8} {'sent':>8} {'received':>9} {'missing':>8} "
        f"{'loss %':>7} {'cpu %':>6}"
    )
    for r in result["end_to_end"]:
        print(
            f"{r['rate_hz']:>8.0f} {r['sent_per_s']:>8.0f} {r['sent']:>8} {r['received']:>9} "
            f"{r['missing']:>8} {r['loss_percent']:>7.2f} {r['monitor_cpu_percent']:>6.0f}"
        )
    return 0
