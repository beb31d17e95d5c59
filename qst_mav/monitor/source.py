"""Where the monitor's messages come from: a live pymavlink connection or a .tlog played back.

The receive path is a tight loop over pymavlink's ``recv_msg`` that hands every message to
:class:`~qst_mav.monitor.telemetry.Telemetry` and, with ``--record``, appends it to a .tlog;
nothing else happens per message. Rendering runs on a tick between batches, and a batch gives
way to the tick after at most ``batch_s``, so neither starves the other.
"""

from __future__ import annotations

import contextlib
import os
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

from qst_mav.cliargs import UsageError, translate_connection
from qst_mav.errors import LinkError
from qst_mav.monitor.telemetry import Telemetry

# The monitor speaks as a ground station (pymavlink's and QGroundControl's ids).
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
HEARTBEAT_PERIOD_S = 1.0

# Kernel receive buffer asked for on UDP: a slow frame (rendering, a busy core) must not
# overflow the socket at kilohertz rates. Linux caps it at net.core.rmem_max.
UDP_RCVBUF_BYTES = 4 << 20

# A jump in a log's timestamps longer than this is a gap (or corruption), not waited for.
LOG_GAP_S = 5.0

DATAFLASH_SUFFIXES = (".bin", ".px4log")

_TLOG_TIME = struct.Struct(">Q")


def mavutil_v2() -> Any:
    """pymavlink's mavutil with the MAVLink 2 parser (which also reads MAVLink 1 frames).

    mavutil picks the wire version from the ``MAVLINK20`` environment variable when a dialect
    is loaded, and itself sets it when it first sees a MAVLink 2 frame; setting it up front
    means a v2 frame is never misread by the v1-only parser.
    """
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    if ".v10." in mavutil.mavlink.__name__:
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


def is_log_path(conn: str) -> bool:
    """True if CONN names an existing file, which the monitor plays back."""
    return os.path.isfile(conn)


def open_connection(conn: str, baud: int) -> Any:
    """Open CONN as pymavlink would, or raise LinkError naming the problem."""
    mavutil = mavutil_v2()
    if is_log_path(conn):
        if conn.lower().endswith(DATAFLASH_SUFFIXES):
            raise LinkError(
                f"{conn}: a DataFlash log; the monitor plays MAVLink telemetry logs (.tlog)"
            )
        try:
            # The streaming reader (not mavutil's mmap one) reports bad data as it goes.
            return mavutil.mavlogfile(conn, robust_parsing=True)
        except OSError as exc:
            raise LinkError(f"cannot read {conn}: {exc.strerror or exc}") from exc
    if conn.lower().endswith((".tlog", ".log")) and ":" not in conn:
        raise LinkError(f"{conn}: no such file")
    if "://" in conn:  # a MAVSDK URL: the same endpoint in mavutil's form
        try:
            conn = translate_connection(conn, "pymavlink", baud=baud, what="CONN")
        except UsageError as exc:
            raise LinkError(str(exc)) from None
    try:
        link = mavutil.mavlink_connection(
            conn,
            baud=baud,
            source_system=GCS_SYSTEM_ID,
            source_component=GCS_COMPONENT_ID,
            autoreconnect=False,
            retries=1,
        )
    except (OSError, ValueError) as exc:
        raise LinkError(f"cannot open {conn}: {exc}") from exc
    port = getattr(link, "port", None)
    if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM:
        # If refused, the default buffer stays; an overflow would show as loss.
        with contextlib.suppress(OSError):
            port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
    return link


class Recorder:
    """Appends messages to a .tlog: 8-byte big-endian microseconds, then the raw frame.

    The format of pymavlink's ``mavlogfile``; the two low bits of the timestamp carry the
    link number (0), as mavutil writes them.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self._f: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LinkError(f"cannot record to {path}: {exc.strerror or exc}") from exc
        self.count = 0

    def write(self, msg: Any, t_unix_s: float) -> None:
        self._f.write(_TLOG_TIME.pack(int(t_unix_s * 1e6) & ~3) + bytes(msg.get_msgbuf()))
        self.count += 1

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


@dataclass
class LiveSource:
    """A live link: receive until nothing is waiting or the batch time is up."""

    link: Any
    telemetry: Telemetry
    recorder: Recorder | None = None
    clock: Callable[[], float] = time.monotonic
    wall: Callable[[], float] = time.time
    send_heartbeat: bool = True
    heartbeats_sent: int = 0
    started_s: float = 0.0
    _next_heartbeat_s: float = 0.0

    def __post_init__(self) -> None:
        self.started_s = self.clock()

    def now(self) -> float:
        return self.clock()

    def heartbeat(self, now_s: float) -> None:
        """Send a GCS HEARTBEAT at 1 Hz: vehicles that stream to peers need to hear one."""
        if not self.send_heartbeat or now_s < self._next_heartbeat_s:
            return
        self._next_heartbeat_s = now_s + HEARTBEAT_PERIOD_S
        try:
            self.link.mav.heartbeat_send(
                MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
            )
            self.heartbeats_sent += 1
        except OSError:
            pass  # nobody listening yet (udpin before a peer, refused); retried next second

    def pump(self, until_s: float) -> int:
        """Account every message waiting; returns how many (0: the link is idle)."""
        recv = self.link.recv_msg
        on_message = self.telemetry.on_message
        clock = self.clock
        rec = self.recorder
        n = 0
        while True:
            try:
                msg = recv()
            except OSError as exc:
                raise LinkError(f"link failed: {exc}") from exc
            if msg is None:
                return n
            on_message(msg, clock())
            if rec is not None and msg._type != "BAD_DATA":
                rec.write(msg, self.wall())
            n += 1
            if not n & 63 and clock() >= until_s:
                return n

    def wait(self, timeout_s: float) -> None:
        """Block until data arrives or the timeout passes."""
        if timeout_s > 0.0:
            self.link.select(timeout_s)


@dataclass
class LogSource:
    """A .tlog played back at ``speed`` times real time (0: as fast as it can be read).

    The log's own timestamps are the telemetry's clock, so rates and ages read as they did
    when the log was recorded, at any speed. Gaps longer than LOG_GAP_S and backwards steps are
    not waited for. At the end, bytes after the last whole frame are reported as truncation.
    Junk inside a .tlog is partly read as timestamps (the format has no frame marker for them),
    so its junk-byte count is a lower bound.
    """

    link: Any
    telemetry: Telemetry
    speed: float = 1.0
    recorder: Recorder | None = None
    wall_clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    end_after_s: float | None = None  # stop this far into the log (``--once --window``)
    eof: bool = False
    window_done: bool = False
    log_now_s: float | None = None
    first_log_s: float | None = None
    _anchor: tuple[float, float] | None = None  # (log time, wall time) pacing anchor
    _pos: int = 0
    _pending: Any = None

    def now(self) -> float:
        return 0.0 if self.log_now_s is None else self.log_now_s

    def elapsed_s(self) -> float:
        if self.log_now_s is None or self.first_log_s is None:
            return 0.0
        return self.log_now_s - self.first_log_s

    def progress_percent(self) -> float:
        size = getattr(self.link, "filesize", 0)
        return 100.0 if self.eof or not size else 100.0 * self._pos / size

    def heartbeat(self, now_s: float) -> None:
        """A log has no one to greet."""

    def pump(self, until_wall_s: float) -> int:
        """Play messages until the pacing wants to wait past ``until_wall_s``; returns how many."""
        n = 0
        while not self.eof and not self.window_done:
            msg = self._pending
            self._pending = None
            if msg is None:
                msg = self.link.recv_msg()
                if msg is None:
                    self._end()
                    break
                self._pos = self.link.f.tell()
            if msg._type == "BAD_DATA":
                self.telemetry.on_message(msg, self.now())
                n += 1
                continue
            t_log = self._log_time(float(msg._timestamp))
            if (
                self.end_after_s is not None
                and self.first_log_s is not None
                and t_log - self.first_log_s > self.end_after_s
            ):
                self._pending = msg  # the first message past the window stays unread
                self.window_done = True
                break
            if self.speed > 0.0 and self._anchor is not None:
                due = self._anchor[1] + (t_log - self._anchor[0]) / self.speed
                now_wall = self.wall_clock()
                if due > until_wall_s:
                    self._pending = msg  # not yet: give the tick its turn
                    if until_wall_s > now_wall:
                        self.sleep(until_wall_s - now_wall)
                    break
                if due > now_wall:
                    self.sleep(due - now_wall)
            self.log_now_s = t_log
            self.telemetry.on_message(msg, t_log)
            if self.recorder is not None:
                self.recorder.write(msg, t_log)
            n += 1
            if not n & 255 and self.wall_clock() >= until_wall_s:
                break
        return n

    def _log_time(self, t_log: float) -> float:
        """The log's clock for this message: held on small backward steps; a jump of more than
        LOG_GAP_S either way (a pause, or a corrupt timestamp) starts a new pacing segment."""
        prev = self.log_now_s
        if prev is None or abs(t_log - prev) > LOG_GAP_S:
            self._anchor = (t_log, self.wall_clock())
            if self.first_log_s is None:
                self.first_log_s = t_log
            return t_log
        return max(t_log, prev)

    def _end(self) -> None:
        self.eof = True
        size = int(getattr(self.link, "filesize", 0))
        self.telemetry.on_truncated(size - self._pos)
        self._pos = size

    def wait(self, timeout_s: float) -> None:
        """Nothing to wait for: the pacing sleeps inside pump()."""
