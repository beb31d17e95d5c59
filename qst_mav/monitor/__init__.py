"""``qst-mav monitor CONN``: watch a vehicle's MAVLink telemetry in the terminal.

CONN is any pymavlink connection string (``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:``,
a serial device with ``--baud``) or a .tlog file, played back at ``--speed``. On a live link
the monitor sends a GCS HEARTBEAT at 1 Hz, as ground stations do, because vehicles such as
this project's SITL stream only to peers they have heard from.

Modes: a live rich dashboard (default); ``--once`` one snapshot after ``--window`` seconds, as
text or with ``--json`` as the JSON document of :meth:`Telemetry.snapshot`, exit status 1 when
no valid message arrived (junk, bad CRCs and frames of unknown ids, which pymavlink cannot
CRC-check, are counted as bad input, never as messages); ``--json`` alone
prints one JSON line per window. ``--record FILE.tlog`` writes everything received to a .tlog.

The receive loop (:mod:`qst_mav.monitor.source`) only counts and stores references per message;
decoding for display happens on the refresh tick, four times a second between receive batches,
while the socket's 4 MB buffer holds what arrives meanwhile (`qst-mav bench monitor`: no
loss up to 37,000 msgs/s with the dashboard drawing, against the 1 kHz it has to sustain).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

from rich.console import Console

from qst_mav import cliargs
from qst_mav.monitor.dashboard import Status
from qst_mav.monitor.source import (
    LinkError,
    LiveSource,
    LogSource,
    Recorder,
    is_log_path,
    open_connection,
)
from qst_mav.monitor.telemetry import Telemetry

REFRESH_S = 0.25  # dashboard refresh, about 4 Hz
ONCE_TICK_S = 0.05  # how often --once checks its deadline
MAX_WINDOW_S = 3600.0

Source = LiveSource | LogSource


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "conn",
        metavar="CONN",
        help="pymavlink connection (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "/dev/ttyUSB0) or a .tlog file to play back",
    )
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    p.add_argument(
        "--once", action="store_true", help="print one snapshot after --window seconds and exit"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="JSON instead of the dashboard (with --once: one document; alone: a line per window)",
    )
    p.add_argument("--record", metavar="FILE.tlog", help="write all traffic received to a .tlog")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="playback speed for a .tlog, times real time; 0 = as fast as possible (default 1)",
    )
    p.add_argument(
        "--window",
        type=float,
        default=2.0,
        metavar="S",
        help="snapshot window of --once and averaging window of the rates, s (default 2)",
    )
    p.add_argument(
        "--no-heartbeat",
        action="store_true",
        help="listen only: do not send the 1 Hz GCS HEARTBEAT",
    )


def _fail(msg: str, code: int) -> int:
    print(f"qst-mav monitor: error: {msg}", file=sys.stderr)
    return code


def json_safe(obj: Any) -> Any:
    """The same document with NaN and infinities as null (strict JSON has neither)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


class StopRequest:
    """Ctrl-C and SIGTERM as a flag the loop reads between batches.

    Stopping there, rather than by an exception wherever the signal lands, never tears a
    dashboard frame on the terminal nor a record in the .tlog being written. A second signal
    while the first is pending raises KeyboardInterrupt, for a loop that is stuck.
    """

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, _signum: int, _frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True


def run_loop(
    src: Source,
    tick_s: float,
    on_tick: Callable[[float], bool],
    stop: StopRequest | None = None,
    wall: Callable[[], float] = time.monotonic,
) -> bool:
    """Receive between ticks; call ``on_tick(wall_s)`` every tick_s until it returns True.

    At the end of a log ``on_tick`` is called once more and the loop ends. Returns True if
    it ended because a stop was requested.
    """
    next_tick = wall()
    while True:
        if stop is not None and stop.requested:
            return True
        now = wall()
        src.heartbeat(now)
        if now >= next_tick:
            if on_tick(now):
                return False
            next_tick += tick_s
            if next_tick < now:
                next_tick = now + tick_s  # fell behind (a slow frame): do not burst
        if isinstance(src, LogSource) and src.eof:
            on_tick(wall())
            return False
        if src.pump(next_tick) == 0:
            src.wait(min(next_tick, now + 1.0) - wall())


def _status(
    args: argparse.Namespace, src: Source, recorder: Recorder | None, rate: float
) -> Status:
    """The dashboard's header line for this run."""
    if isinstance(src, LogSource):
        return Status(
            conn=args.conn,
            source=f"playback x{args.speed:g}" if args.speed > 0 else "playback, full speed",
            elapsed_s=src.elapsed_s(),
            msgs_per_s=rate,
            progress_percent=src.progress_percent(),
            recording=args.record,
            recorded=recorder.count if recorder else 0,
            note="end of log" if src.eof else "",
        )
    return Status(
        conn=args.conn,
        source="live",
        elapsed_s=src.now() - src.started_s,
        msgs_per_s=rate,
        recording=args.record,
        recorded=recorder.count if recorder else 0,
        note="" if src.telemetry.total else "waiting for MAVLink...",
    )


def _once(
    args: argparse.Namespace,
    src: Source,
    telem: Telemetry,
    recorder: Recorder | None,
    stop: StopRequest,
) -> int:
    t_end = src.now() + args.window
    if isinstance(src, LogSource):
        src.end_after_s = args.window  # exact in log time, whatever the speed

    def done(_wall: float) -> bool:
        if isinstance(src, LogSource):
            return src.eof or src.window_done
        return src.now() >= t_end

    if run_loop(src, ONCE_TICK_S, done, stop):
        return 130  # interrupted before the window was complete: no snapshot
    now = src.now()
    if args.json:
        print(json.dumps(json_safe(telem.snapshot(now)), indent=2), flush=True)
    else:
        from qst_mav.monitor.dashboard import render

        console = Console()
        rate = telem.total / args.window
        status = _status(args, src, recorder, rate)
        console.print(render(telem, now, status, console.size.width))
    if telem.total == 0:
        what = "read from" if isinstance(src, LogSource) else "received on"
        extra = ""
        t = telem
        if t.junk_bytes or t.bad_crc or t.bad_frames or t.truncated_bytes or t.unknown:
            extra = (
                f" (bad input only: {t.junk_bytes} junk bytes, {t.bad_crc} bad CRC, "
                f"{t.bad_frames} bad frames, {t.unknown} unknown ids, "
                f"{t.truncated_bytes} truncated bytes)"
            )
        return _fail(f"no MAVLink message {what} {args.conn} in {args.window:g} s{extra}", 1)
    return 0


def _json_lines(args: argparse.Namespace, src: Source, telem: Telemetry, stop: StopRequest) -> int:
    def tick(_wall: float) -> bool:
        if telem.total:
            print(json.dumps(json_safe(telem.snapshot(src.now()))), flush=True)
        return False

    run_loop(src, args.window, tick, stop)  # Ctrl-C is how a stream ends: exit 0
    return 0


def dashboard(
    args: argparse.Namespace,
    src: Source,
    telem: Telemetry,
    recorder: Recorder | None,
    console: Console | None = None,
    duration_s: float | None = None,
    stop: StopRequest | None = None,
) -> int:
    """The live dashboard until Ctrl-C, the end of a log, or ``duration_s`` (benchmarks)."""
    from rich.live import Live

    from qst_mav.monitor.dashboard import render

    console = console or Console()
    t_stop = None if duration_s is None else time.monotonic() + duration_s
    last = {"wall": time.monotonic(), "total": 0.0, "rate": 0.0}

    def frame(wall_s: float) -> Any:
        dt = wall_s - last["wall"]
        if dt >= 0.5 * REFRESH_S:
            last["rate"] = (telem.total - last["total"]) / dt
            last["wall"], last["total"] = wall_s, telem.total
        if recorder is not None:
            recorder.flush()
        status = _status(args, src, recorder, last["rate"])
        return render(telem, src.now(), status, console.size.width)

    def expired(wall_s: float) -> bool:
        return t_stop is not None and wall_s >= t_stop

    if not console.is_terminal:
        # No cursor control: print a frame per window instead of redrawing.
        def plain(wall_s: float) -> bool:
            console.print(frame(wall_s))
            return expired(wall_s)

        run_loop(src, args.window, plain, stop)
        return 0

    with Live(console=console, auto_refresh=False, screen=False, transient=False) as live:

        def tick(wall_s: float) -> bool:
            live.update(frame(wall_s), refresh=True)
            return expired(wall_s)

        if run_loop(src, REFRESH_S, tick, stop):
            live.update(frame(time.monotonic()), refresh=True)
    _, lost, _ = telem.link_totals()
    console.print(
        f"{telem.total} messages, {lost} lost, {telem.bad_crc} bad CRC, "
        f"{telem.junk_bytes} junk bytes, {telem.unknown} unknown ids"
        + (f", {recorder.count} recorded to {recorder.path}" if recorder else "")
    )
    return 0


def run(args: argparse.Namespace) -> int:
    if not 0.0 < args.window <= MAX_WINDOW_S:
        return _fail(f"--window must be in (0, {MAX_WINDOW_S:g}] s, got {args.window:g}", 2)
    if not (math.isfinite(args.speed) and args.speed >= 0.0):
        return _fail(f"--speed must be >= 0 (0 = as fast as possible), got {args.speed:g}", 2)
    if args.baud <= 0:
        return _fail(f"--baud must be positive, got {args.baud}", 2)
    if not is_log_path(args.conn):
        cliargs.check_connection(args.conn, "CONN")
    try:
        link = open_connection(args.conn, args.baud)
    except LinkError as exc:
        return _fail(str(exc), 2)
    recorder: Recorder | None = None
    if args.record:
        try:
            recorder = Recorder(args.record)
        except LinkError as exc:
            link.close()
            return _fail(str(exc), 2)
    # Ctrl-C and SIGTERM end the loop cleanly: the recording is flushed and closed. Signal
    # handlers can only be set from the main thread; elsewhere KeyboardInterrupt still works.
    stop = StopRequest()
    in_main = threading.current_thread() is threading.main_thread()
    old = (
        {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        if in_main
        else {}
    )
    try:
        telem = Telemetry(rate_window_s=args.window)
        src: Source
        if is_log_path(args.conn):
            src = LogSource(link, telem, speed=args.speed, recorder=recorder)
        else:
            src = LiveSource(link, telem, recorder=recorder, send_heartbeat=not args.no_heartbeat)
        try:
            if args.once:
                return _once(args, src, telem, recorder, stop)
            if args.json:
                return _json_lines(args, src, telem, stop)
            return dashboard(args, src, telem, recorder, stop=stop)
        except KeyboardInterrupt:
            return 130
    except LinkError as exc:
        return _fail(str(exc), 1)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if recorder is not None:
            recorder.close()
        link.close()
