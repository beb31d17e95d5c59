"""The default link: pymavlink, MAVLink 2, on any mavutil connection string.

mavutil opens the transport (``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:``, a serial device with
``baud``); the protocol object is the MAVLink 2 ``common`` dialect (so signing works whatever
mavutil's global dialect is). The hot path bypasses mavutil's ``recv_msg`` bookkeeping: one
``recv`` per datagram, ``parse_buffer``, and a dispatch on the message class. Parsing costs about
10 us per message and encoding about 7 us in pure Python (pymavlink has no C parser), which is
most of the per-cycle cost at 1 kHz.

The raw traffic, both directions, goes to a ``.tlog`` (8-byte big-endian microseconds since the
Unix epoch, then the packet, as MAVProxy and mavutil write it), buffered, so pymavlink's
``mavlogdump.py`` reads it.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from qst_mav.cliargs import UsageError, translate_connection
from qst_mav.framing import DatagramParsers, StreamMAVLink
from qst_mav.link import (
    ATT_IGNORE_ATTITUDE,
    ATT_IGNORE_PITCH_RATE,
    ATT_IGNORE_ROLL_RATE,
    ATT_IGNORE_YAW_RATE,
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_NAMES,
    MAV_STATE_BOOT,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    MSG_ID_ATTITUDE_QUATERNION,
    MSG_ID_HIGHRES_IMU,
    AttitudeTarget,
    CommandAck,
    LinkError,
    LinkStats,
    TimesyncReply,
    VehicleHeartbeat,
    VehicleTruth,
)
from qst_mav.quat import Vec3
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.signing import Signing

_TLOG_STAMP = struct.Struct(">Q")
_GYRO_FIELDS = 8 | 16 | 32  # HIGHRES_IMU fields_updated: xgyro, ygyro, zgyro
_MAX_DATAGRAMS_PER_POLL = 64
_TLOG_BUFFER = 1 << 16  # a 64 kB write costs ~15 us here; 1 MB ~0.3 ms
_MAX_BACKLOG = 512
_HANDSHAKE_GRACE_S = 1.0  # an autopilot that streams nothing yet is taken after this
_SO_TIMESTAMPNS: int = getattr(socket, "SO_TIMESTAMPNS", 0)
_TIMESPEC = struct.Struct("@qq")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def _mavlink2() -> Any:
    from pymavlink.dialects.v20 import common

    return common


def _open_transport(connect: str, baud: int, source_system: int, source_component: int) -> Any:
    """mavutil's connection for ``connect`` (a MAVSDK URL is translated first), its string
    kept as ``qst_connect``; LinkError for anything that cannot be opened or is not live."""
    from pymavlink import mavutil

    if "://" in connect:  # a MAVSDK URL: the same endpoint in mavutil's form
        try:
            connect = translate_connection(connect, "pymavlink", baud=baud)
        except UsageError as exc:
            raise LinkError(str(exc)) from None
    try:
        conn = mavutil.mavlink_connection(
            connect,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            autoreconnect=False,
        )
    except (OSError, ValueError) as exc:
        raise LinkError(f"cannot open {connect!r}: {exc}") from None
    except Exception as exc:  # pyserial raises its own SerialException
        raise LinkError(f"cannot open {connect!r}: {type(exc).__name__}: {exc}") from None
    if isinstance(conn, mavutil.mavlogfile) or not hasattr(conn, "fd"):
        raise LinkError(
            f"{connect!r} is not a live connection (udpout:, udpin:, tcp:, tcpin: or a "
            "serial device)"
        )
    conn.qst_connect = connect
    return conn


def _is_udp(conn: Any) -> bool:
    from pymavlink import mavutil

    return isinstance(conn, mavutil.mavudp)


def _kernel_stamps(conn: Any) -> bool:
    """Kernel receive timestamps on a UDP socket, so latency counts from arrival at the host
    (time queued in the socket included), not from when the loop got round to reading."""
    if not _SO_TIMESTAMPNS:
        return False
    try:
        conn.port.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


class PymavlinkLink:
    """A :class:`qst_mav.link.Link` over pymavlink."""

    name = "pymavlink"

    def __init__(
        self,
        connect: str,
        *,
        baud: int = 921600,
        source_system: int = 1,
        source_component: int = 191,
        target_system: int = 0,
        signing_key: bytes | Signing | None = None,
        tlog_path: str | Path | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        gcs_systems: tuple[int, ...] = (255,),
    ) -> None:
        self.mavlink = _mavlink2()
        conn = _open_transport(connect, baud, source_system, source_component)
        self.connect = conn.qst_connect
        self.conn = conn
        self.source_system = source_system
        self.source_component = source_component
        self.gcs_systems = frozenset(gcs_systems)
        # A stream parser that resynchronises at once after a false frame; on UDP one such
        # parser per source, emptied after every datagram (see qst_mav.framing).
        self.mav = StreamMAVLink(conn, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True  # a bad packet (or a rejected signature) is BAD_DATA
        conn.mav = self.mav
        conn.first_byte = False  # no protocol auto-switch: this is MAVLink 2
        self._is_udp = _is_udp(conn)
        self._kernel_ts = self._is_udp and clock_ns is time.monotonic_ns and _kernel_stamps(conn)
        self._fd: int = conn.fd if conn.fd is not None else conn.port.fileno()
        self._fds = [self._fd]
        self._wake_fd: int | None = None
        self.clock_ns = clock_ns
        self.wanted_target_system = target_system
        self.target_system = target_system
        self.target_component = 0
        self.last_heartbeat: VehicleHeartbeat | None = None
        self.signing = Signing.from_key(signing_key)
        self.signed = self.signing is not None
        if self.signing is not None:
            self.signing.install(self.mav)
        self._parsers = DatagramParsers(self._new_parser)
        self.wrong_target = 0
        self._tlog: BinaryIO | None = None
        if tlog_path is not None:
            self._tlog = open(tlog_path, "wb", buffering=_TLOG_BUFFER)  # noqa: SIM115
        self.received = 0
        self.sent = 0
        self.bad_data = 0
        self.unknown = 0
        self.handler_errors = 0
        self.handshake_warnings: list[str] = []
        self._attitude_sources: set[tuple[int, int]] = set()
        self._backlog: list[tuple[int, object]] = []
        self.handoff_ns = 0
        self._setup_dispatch()

    def _new_parser(self) -> Any:
        p = StreamMAVLink(None, srcSystem=self.source_system, srcComponent=self.source_component)
        p.robust_parsing = True
        if self.signing is not None:
            self.signing.install(p, sign_outgoing=False)
        return p

    # ---- sending ---------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        self.mav.send(msg)
        self.sent += 1
        if self._tlog is not None:
            self._tlog.write(_TLOG_STAMP.pack(time.time_ns() // 1000) + msg.get_msgbuf())

    def send_controls(self, time_usec: int, controls: Vec3) -> None:
        """SET_ACTUATOR_CONTROL_TARGET, group 0: roll, pitch, yaw; throttle and the rest 0.
        ``handoff_ns`` is taken with the packet encoded, just before it is written: on a busy
        machine the write may return only after the woken receiver has run."""
        mav = self.mav
        msg = mav.set_actuator_control_target_encode(
            time_usec,
            0,
            self.target_system,
            self.target_component,
            (controls[0], controls[1], controls[2], 0.0, 0.0, 0.0, 0.0, 0.0),
        )
        buf = msg.pack(mav)
        self.handoff_ns = self.clock_ns()
        self.conn.write(buf)
        # what MAVLink.send does after packing
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        self.sent += 1
        if self._tlog is not None:
            self._tlog.write(_TLOG_STAMP.pack(time.time_ns() // 1000) + msg.get_msgbuf())

    def send_heartbeat(self, system_status: int) -> None:
        m = self.mavlink
        self._send(
            self.mav.heartbeat_encode(
                m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, system_status
            )
        )

    def send_timesync(self, ts1_ns: int) -> None:
        self._send(self.mav.timesync_encode(0, ts1_ns))

    def send_command(self, command: int, *params: float, confirmation: int = 0) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self._send(
            self.mav.command_long_encode(
                self.target_system, self.target_component, command, confirmation, *p
            )
        )

    def send_debug(
        self,
        time_usec: int,
        s: Vec3,
        integral: Vec3,
        z: Vec3,
        sat_mask: int,
        error_deg: float,
    ) -> None:
        """The controller's internals as DEBUG_VECT ``st_s``, ``st_int``, ``st_z`` and
        NAMED_VALUE_FLOAT ``st_sat`` (bitmask roll 1, pitch 2, yaw 4) and ``st_err_deg``."""
        mav = self.mav
        t_ms = (time_usec // 1000) & 0xFFFFFFFF
        self._send(mav.debug_vect_encode(b"st_s", time_usec, s[0], s[1], s[2]))
        self._send(mav.debug_vect_encode(b"st_int", time_usec, *integral))
        self._send(mav.debug_vect_encode(b"st_z", time_usec, z[0], z[1], z[2]))
        self._send(mav.named_value_float_encode(t_ms, b"st_sat", float(sat_mask)))
        self._send(mav.named_value_float_encode(t_ms, b"st_err_deg", error_deg))

    # ---- receiving -------------------------------------------------------------------------

    def _setup_dispatch(self) -> None:
        m = self.mavlink
        self._dispatch: dict[type, Callable[[Any, int, list[tuple[int, object]]], None]] = {
            m.MAVLink_attitude_quaternion_message: self._on_attitude,
            m.MAVLink_highres_imu_message: self._on_imu,
            m.MAVLink_heartbeat_message: self._on_heartbeat,
            m.MAVLink_command_ack_message: self._on_ack,
            m.MAVLink_timesync_message: self._on_timesync,
            m.MAVLink_set_attitude_target_message: self._on_attitude_target,
            m.MAVLink_sim_state_message: self._on_sim_state,
        }

    def _from_target(self, msg: Any) -> bool:
        h = msg._header
        return bool(h.srcSystem == self.target_system and h.srcComponent == self.target_component)

    def _on_attitude(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        if self.target_system < 0:  # the handshake: who streams attitude?
            h = msg._header
            self._attitude_sources.add((h.srcSystem, h.srcComponent))
        elif self._from_target(msg):
            out.append(
                (rx_ns, AttitudeSample(msg.time_boot_ms * 1e-3, (msg.q1, msg.q2, msg.q3, msg.q4)))
            )

    def _on_imu(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        fu = msg.fields_updated
        if self._from_target(msg) and (fu == 0 or fu & _GYRO_FIELDS == _GYRO_FIELDS):
            out.append((rx_ns, GyroSample(msg.time_usec * 1e-6, (msg.xgyro, msg.ygyro, msg.zgyro))))

    def _on_sim_state(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        if self._from_target(msg):
            q = (msg.q1, msg.q2, msg.q3, msg.q4)
            out.append((rx_ns, VehicleTruth(q, (msg.xgyro, msg.ygyro, msg.zgyro))))

    def _on_heartbeat(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        h = msg._header
        hb = VehicleHeartbeat(
            h.srcSystem,
            h.srcComponent,
            msg.type,
            msg.autopilot,
            bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
        )
        if self.target_component and self._from_target(msg):
            self.last_heartbeat = hb
        out.append((rx_ns, hb))

    def _on_ack(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        if self._from_target(msg):
            out.append((rx_ns, CommandAck(msg.command, msg.result)))

    def _on_timesync(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        if not self._from_target(msg):
            return
        if msg.tc1 == 0:
            # The vehicle asks for our clock: answer, as a good citizen of the link.
            self._send(self.mav.timesync_encode(self.clock_ns(), msg.ts1))
        else:
            out.append((rx_ns, TimesyncReply(msg.tc1, msg.ts1)))

    def _on_attitude_target(self, msg: Any, rx_ns: int, out: list[tuple[int, object]]) -> None:
        # A reference only from a configured ground station, addressed to this companion.
        # (addressed to us or to the vehicle we fly: we are its attitude controller)
        if (
            msg.target_system not in (self.source_system, self.target_system)
            or msg.target_component not in (0, self.source_component, self.target_component)
            or msg._header.srcSystem not in self.gcs_systems
        ):
            self.wrong_target += 1
            return
        tm = msg.type_mask
        if tm & ATT_IGNORE_ATTITUDE:
            return  # rates-only targets are not an attitude reference
        q = msg.q
        w = (
            0.0 if tm & ATT_IGNORE_ROLL_RATE else msg.body_roll_rate,
            0.0 if tm & ATT_IGNORE_PITCH_RATE else msg.body_pitch_rate,
            0.0 if tm & ATT_IGNORE_YAW_RATE else msg.body_yaw_rate,
        )
        out.append((rx_ns, AttitudeTarget((q[0], q[1], q[2], q[3]), w, tm)))

    def set_wakeup_fd(self, fd: int) -> None:
        """Also wake :meth:`poll` when ``fd`` becomes readable (the signal wakeup pipe)."""
        self._wake_fd = fd
        self._fds = [self._fd, fd]

    def poll(self, timeout_s: float) -> list[tuple[int, object]]:
        """Wait up to ``timeout_s`` for traffic and return the events read, in order."""
        if self._backlog:
            # what arrived during the handshake: the daemon answers the newest sample at once
            # instead of waiting for the vehicle to send another
            out, self._backlog = self._backlog, []
            return out
        return self._poll_socket(timeout_s)

    def _poll_socket(self, timeout_s: float) -> list[tuple[int, object]]:
        out: list[tuple[int, object]] = []
        try:
            ready = select.select(self._fds, [], [], max(timeout_s, 0.0))[0]
        except InterruptedError:  # pragma: no cover - PEP 475 retries; kept for safety
            return out
        if not ready:
            return out
        if self._wake_fd is not None and self._wake_fd in ready:
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake_fd, 512)
            if self._fd not in ready:
                return out
        if self._is_udp:
            self._read_datagrams(out)
        else:
            self._read_stream(out)
        return out

    def _read_stream(self, out: list[tuple[int, object]]) -> None:
        """One read of what a stream (serial, TCP) holds; the parser keeps partial frames."""
        try:
            data = self.conn.recv(4096)
        except OSError as exc:
            raise LinkError(f"{self.connect}: read failed: {exc}") from None
        if data:
            self._dispatch_all(self.mav.parse_buffer(data), self.clock_ns(), out)

    def _read_datagrams(self, out: list[tuple[int, object]]) -> None:
        """Up to ``_MAX_DATAGRAMS_PER_POLL`` datagrams, each parsed alone by its source's
        parser (a false length in one cannot swallow the next)."""
        clock = self.clock_ns
        now_ns = clock()
        rt_to_mono = time.time_ns() - now_ns
        conn = self.conn
        for _ in range(_MAX_DATAGRAMS_PER_POLL):
            got = self._recv_datagram()
            if got is None:
                break
            data, rt_ns, addr = got
            # arrival at the host (the kernel's stamp), on our monotonic clock
            rx_ns = min(rt_ns - rt_to_mono, now_ns) if rt_ns else clock()
            if self._dispatch_all(self._parsers.parse(data, addr), rx_ns, out) and (
                conn.udp_server
            ):
                # mavutil answers every client it knows: only peers that sent a valid frame
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()

    def _dispatch_all(
        self, msgs: list[Any] | None, rx_ns: int, out: list[tuple[int, object]]
    ) -> bool:
        """Hand each message to its handler; True if any was a valid (known, checked) one."""
        if not msgs:
            return False
        tlog = self._tlog
        stamp = _TLOG_STAMP.pack(time.time_ns() // 1000) if tlog is not None else b""
        dispatch = self._dispatch
        bad_cls = self.mavlink.MAVLink_bad_data
        unknown_cls = self.mavlink.MAVLink_unknown
        valid = False
        for msg in msgs:
            self.received += 1
            cls = type(msg)
            if cls is bad_cls:
                self.bad_data += 1
                continue
            if cls is unknown_cls:
                self.unknown += 1
                continue
            valid = True
            if tlog is not None:
                tlog.write(stamp + msg.get_msgbuf())
            h = dispatch.get(cls)
            if h is not None:
                try:
                    h(msg, rx_ns, out)
                except Exception:  # one odd message must not end the daemon: count it
                    self.handler_errors += 1
        return valid

    def _recv_datagram(self) -> tuple[bytes, int, tuple[str, int]] | None:
        """One datagram, the kernel's receive time (SO_TIMESTAMPNS, CLOCK_REALTIME ns; 0 if
        absent) and its source; ``None`` when drained."""
        try:
            data, anc, _flags, addr = self.conn.port.recvmsg(65535, _ANC_SIZE)
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return None
        except OSError as exc:
            raise LinkError(f"{self.connect}: read failed: {exc}") from None
        rt = 0
        if self._kernel_ts:
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    rt = sec * 1_000_000_000 + nsec
        return data, rt, (addr[0], addr[1])

    # ---- handshake -------------------------------------------------------------------------

    def wait_vehicle(self, timeout_s: float) -> VehicleHeartbeat:
        """Wait for the vehicle and take it as the target. With ``target_system`` configured,
        the first autopilot HEARTBEAT of that system; otherwise the first autopilot that also
        streams ATTITUDE_QUATERNION (a HEARTBEAT alone can come from anything on the link), or,
        if none streams within ``_HANDSHAKE_GRACE_S`` of the first HEARTBEAT, the only one
        heard. Several candidates give a loud warning (``handshake_warnings``). Sends our
        own HEARTBEAT (MAV_STATE_BOOT) once a second meanwhile, since a vehicle on UDP streams
        only to peers it has heard from."""
        deadline = time.monotonic() + timeout_s
        next_hb = 0.0
        heard: dict[tuple[int, int], VehicleHeartbeat] = {}
        streaming: set[tuple[int, int]] = set()
        first_hb = math.inf
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise LinkError(self._no_vehicle_message(timeout_s, heard))
            if now >= next_hb:
                self.send_heartbeat(MAV_STATE_BOOT)
                next_hb = now + 1.0
            for _, ev in self._poll_raw(min(0.1, deadline - now), streaming):
                if isinstance(ev, VehicleHeartbeat) and self._candidate(ev):
                    heard.setdefault((ev.system, ev.component), ev)
                    first_hb = min(first_hb, time.monotonic())
            chosen = self._choose(heard, streaming, time.monotonic() - first_hb)
            if chosen is not None:
                self.target_system = chosen.system
                self.target_component = chosen.component
                self.last_heartbeat = chosen
                return chosen

    def _candidate(self, ev: VehicleHeartbeat) -> bool:
        if ev.autopilot == MAV_AUTOPILOT_INVALID or ev.type in (
            MAV_TYPE_GCS,
            MAV_TYPE_ONBOARD_CONTROLLER,
        ):
            return False
        return not self.wanted_target_system or ev.system == self.wanted_target_system

    def _choose(
        self,
        heard: dict[tuple[int, int], VehicleHeartbeat],
        streaming: set[tuple[int, int]],
        since_first_s: float,
    ) -> VehicleHeartbeat | None:
        if not heard:
            return None
        if self.wanted_target_system:
            return next(iter(heard.values()))
        live = [hb for key, hb in heard.items() if key in streaming]
        if live:
            chosen = live[0]
        elif since_first_s >= _HANDSHAKE_GRACE_S:
            chosen = next(iter(heard.values()))
        else:
            return None
        if len(heard) > 1:
            others = ", ".join(
                f"{s}/{c}" for s, c in heard if (s, c) != (chosen.system, chosen.component)
            )
            self.handshake_warnings.append(
                f"several vehicles on {self.connect!r}: took {chosen.system}/{chosen.component}"
                f" ({'streaming attitude' if live else 'heard first'}), also heard {others}; "
                "set link.target_system to choose"
            )
        return chosen

    def _poll_raw(
        self, timeout_s: float, streaming: set[tuple[int, int]]
    ) -> list[tuple[int, object]]:
        """Poll with no target yet: note who streams attitude, keep nothing else."""
        self.target_system, self.target_component = -1, -1  # match no source
        events = self._poll_socket(timeout_s)
        streaming.update(self._attitude_sources)
        self._attitude_sources.clear()
        return events

    def _no_vehicle_message(
        self, timeout_s: float, heard: dict[tuple[int, int], VehicleHeartbeat]
    ) -> str:
        if heard:
            return (
                f"no vehicle on {self.connect!r} within {timeout_s:g} s: heard HEARTBEATs "
                f"from {', '.join(f'{s}/{c}' for s, c in heard)}"
                + (
                    f" (link.target_system = {self.wanted_target_system})"
                    if self.wanted_target_system
                    else ""
                )
            )
        return (
            f"no HEARTBEAT from a vehicle on {self.connect!r} within {timeout_s:g} s: "
            "is the vehicle (or SITL) running, and does this connection string reach "
            "it? (udpout:HOST:PORT sends to a vehicle listening there; udpin:HOST:PORT "
            "waits for one to send here)"
        )

    def _command(self, command: int, params: tuple[float, ...], tries: int, wait_s: float) -> int:
        """COMMAND_LONG with retries (confirmation counts up); the ACK's result, or -1."""
        for attempt in range(tries):
            self.send_command(command, *params, confirmation=attempt)
            deadline = time.monotonic() + wait_s
            while (left := deadline - time.monotonic()) > 0:
                for rx, ev in self._poll_socket(left):
                    if isinstance(ev, CommandAck) and ev.command == command:
                        return ev.result
                    self._keep(rx, ev)
        return -1

    def _keep(self, rx_ns: int, ev: object) -> None:
        """Keep an event that arrived during the handshake for the first :meth:`poll`."""
        self._backlog.append((rx_ns, ev))
        if len(self._backlog) > _MAX_BACKLOG:
            del self._backlog[: -_MAX_BACKLOG // 2]

    def request_streams(self, attitude_rate_hz: float, imu_rate_hz: float) -> list[str]:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ATTITUDE_QUATERNION and (if the rate is not 0)
        HIGHRES_IMU, each ACK checked; returns warnings for refusals and silences."""
        warnings = []
        for name, msg_id, hz in (
            ("ATTITUDE_QUATERNION", MSG_ID_ATTITUDE_QUATERNION, attitude_rate_hz),
            ("HIGHRES_IMU", MSG_ID_HIGHRES_IMU, imu_rate_hz),
        ):
            if hz <= 0.0:
                continue
            result = self._command(
                MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / hz), tries=3, wait_s=0.5
            )
            if result == -1:
                warnings.append(
                    f"no COMMAND_ACK for SET_MESSAGE_INTERVAL {name} at {hz:g} Hz after 3 tries: "
                    "the vehicle streams at whatever rate it was set to"
                )
            elif result != MAV_RESULT_ACCEPTED:
                warnings.append(
                    f"the vehicle refused SET_MESSAGE_INTERVAL {name} at {hz:g} Hz "
                    f"(MAV_RESULT_{MAV_RESULT_NAMES.get(result, str(result))}): it streams at "
                    "whatever rate it was set to"
                )
        return warnings

    def arm(self, timeout_s: float) -> bool:
        """MAV_CMD_COMPONENT_ARM_DISARM (arm); True once the vehicle ACCEPTED it."""
        tries = max(1, math.ceil(timeout_s / 0.5))
        return self._command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), tries, 0.5) == 0

    def begin_control(self, time_usec: int) -> None:
        """Nothing to hand-shake: the vehicle takes SET_ACTUATOR_CONTROL_TARGET as it comes."""

    # ---- housekeeping ----------------------------------------------------------------------

    def stats(self) -> LinkStats:
        sc = self.signing.counters if self.signing is not None else None
        return LinkStats(
            self.received,
            self.sent,
            self.bad_data,
            sc.rejected if sc is not None else 0,
            truncated=self._parsers.truncated,
            unknown=self.unknown,
            wrong_target=self.wrong_target,
            replayed=sc.replayed + sc.stale_stream if sc is not None else 0,
            handler_errors=self.handler_errors,
        )

    def flush(self) -> None:
        if self._tlog is not None:
            self._tlog.flush()
        if self.signing is not None:
            self.signing.housekeeping()

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self.signing is not None:
            self.signing.close()
        self.conn.close()
