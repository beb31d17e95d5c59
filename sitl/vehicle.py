"""The SITL vehicle: the :class:`qst_mav.sitl.plant.Plant` behind a MAVLink 2 UDP server.

One non-blocking UDP socket. Every peer that sent a valid MAVLink packet in the last
:data:`PEER_TIMEOUT_S` seconds gets the streams, and so does each fixed ``--out`` address (for
tools that only listen, such as MAVSDK's ``udpin://``). pymavlink's generated ``MAVLink`` class
encodes (one encoder, fanned out to all destinations) and parses (one parser per peer, so a
truncated datagram from one peer cannot corrupt another's packets).

Time. Sensor streams (ATTITUDE_QUATERNION, ATTITUDE, HIGHRES_IMU, ACTUATOR_CONTROL_TARGET)
are scheduled on vehicle time, the plant's simulated time, and stamped with it
(``time_boot_ms``, ``time_usec``). In real-time mode vehicle time follows the wall clock. In
lockstep mode, while armed, the vehicle sends the sample for step k and waits for the
SET_ACTUATOR_CONTROL_TARGET whose ``time_usec`` is that sample's ``time_boot_ms * 1000``, then
advances exactly one attitude period; while disarmed it free-runs at the real-time pace.
HEARTBEAT and SYS_STATUS are link messages on the wall clock. At a step where several sensor
messages are due they go out as HIGHRES_IMU, ATTITUDE_QUATERNION, ATTITUDE,
ACTUATOR_CONTROL_TARGET, so a controller that cycles on the attitude has the gyro first.

Without a gyro (the rig) ATTITUDE_QUATERNION's rate fields are NaN ("unknown") and
HIGHRES_IMU is not offered. HIGHRES_IMU's fields_updated is 56 (gyro x, y, z); its other
fields are NaN.

Bad input never reaches the plant and is counted (:class:`Counters`); SYS_STATUS reports
``errors_comm`` = bad + truncated packets, ``errors_count1`` = rejected controls (NaN, out of
-1..1), ``errors_count2`` = messages for another system or component, ``errors_count3`` =
unsigned or badly signed packets rejected, ``errors_count4`` = lockstep commands that matched
no step.
"""

from __future__ import annotations

import math
import select
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, TextIO

from pymavlink.dialects.v20 import common as mavlink

from qst_mav import mavcmd, quat
from qst_mav.config import Config
from qst_mav.errors import QstMavError
from qst_mav.framing import DatagramParsers, StreamMAVLink
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.signing import Signing
from qst_mav.sitl.params import ParamServer, vehicle_params
from qst_mav.sitl.plant import LOG_COLUMNS, Plant

SYSTEM_ID = 1
COMPONENT_ID = 1
PEER_TIMEOUT_S = 5.0
MAX_PEERS = 64
MAX_DATAGRAMS_PER_POLL = 256
RESEND_S = 0.2  # lockstep: resend the awaited sample this often while waiting
GYRO_FIELDS = 8 | 16 | 32
PARAM_MESSAGES = frozenset(
    (
        mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
        mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
        mavlink.MAVLINK_MSG_ID_PARAM_SET,
    )
)

# MAV_SYS_STATUS_SENSOR bits this vehicle reports.
_SENSOR_GYRO = 1
_SENSOR_ATTITUDE = 1 << 11  # attitude stabilization (the offboard torque path)

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_ACTUATOR_CONTROL_TARGET = mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
MSG_AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION

# Streams in their send order within one step; clock "sim" (vehicle time) or "wall".
SIM_STREAMS = (MSG_HIGHRES_IMU, MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE, MSG_ACTUATOR_CONTROL_TARGET)
WALL_STREAMS = (MSG_HEARTBEAT, MSG_SYS_STATUS)


class LockstepTimeoutError(QstMavError, RuntimeError):
    """The controller stopped answering in lockstep mode."""


@dataclass
class Counters:
    """Everything the vehicle refused or noticed, for SYS_STATUS and the exit summary."""

    packets: int = 0
    bad_packets: int = 0
    truncated_packets: int = 0
    unsigned_rejected: int = 0
    wrong_target: int = 0
    rejected_controls: int = 0
    unsupported_group: int = 0
    lockstep_mismatch: int = 0
    commands_applied: int = 0
    offboard_losses: int = 0
    denied_commands: int = 0  # a parameter not finite, not whole, or out of range
    unknown_messages: int = 0
    handler_errors: int = 0  # a message whose handling raised (a bug; counted, not fatal)

    def summary(self) -> str:
        return " ".join(f"{f.name}={getattr(self, f.name)}" for f in fields(self))


def _u16(n: int) -> int:
    return n if n < 65535 else 65535


class GroundTruthLog:
    """CSV of :data:`qst_mav.sitl.plant.LOG_COLUMNS`, one row per plant step, written in blocks."""

    def __init__(self, path: str, block_rows: int = 2000) -> None:
        self._f = open(path, "w", encoding="ascii", newline="")  # noqa: SIM115 (closed in close)
        self._f.write(",".join(LOG_COLUMNS) + "\n")
        self._rows: list[str] = []
        self._fmt = ",".join(["%r"] * len(LOG_COLUMNS))  # repr: exact, reproducible floats
        self._block = block_rows
        self.rows_written = 0

    def write(self, values: tuple[float | int, ...]) -> None:
        self._rows.append(self._fmt % values)
        if len(self._rows) >= self._block:
            self.flush()

    def flush(self) -> None:
        if self._rows:
            self._f.write("\n".join(self._rows) + "\n")
            self.rows_written += len(self._rows)
            self._rows.clear()
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()


class _Fanout:
    """The encoder's ``file``: each packet goes to every current destination."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.dests: list[tuple[str, int]] = []
        self.send_errors = 0

    def write(self, buf: bytes) -> None:
        for d in self.dests:
            try:
                self.sock.sendto(buf, d)
            except OSError:
                self.send_errors += 1


@dataclass
class _Stream:
    default_s: float | None  # None: off by default
    interval_s: float | None
    next_due: float = 0.0


class Vehicle:
    """The MAVLink vehicle around a plant. :meth:`run` serves until the duration ends,
    :attr:`stop_requested` is set (signal handlers), or lockstep times out."""

    def __init__(
        self,
        cfg: Config,
        plant: Plant,
        sock: socket.socket,
        *,
        outs: tuple[tuple[str, int], ...] = (),
        lockstep: bool = False,
        armed: bool = False,
        duration_s: float | None = None,
        log: GroundTruthLog | None = None,
        signing_key: bytes | Signing | None = None,
        lockstep_timeout_s: float = 10.0,
        events: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.plant = plant
        self.sock = sock
        sock.setblocking(False)
        self.outs = outs
        self.lockstep = lockstep
        self.armed = armed
        self.duration_s = duration_s
        self.log = log
        self.signing = Signing.from_key(signing_key)
        self.lockstep_timeout_s = lockstep_timeout_s
        self.events = events
        self.clock = clock
        self.counters = Counters()
        self.stop_requested = False

        self._fanout = _Fanout(sock)
        self.mav = mavlink.MAVLink(self._fanout, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        if self.signing is not None:
            self.signing.install(self.mav)
        self._parsers = DatagramParsers(self._new_parser)
        self._peers: dict[tuple[str, int], float] = {}
        self._update_dests()

        sc = cfg.sensors
        self._gyro = sc.gyro
        att_s = 1.0 / sc.attitude_rate_hz
        self.streams: dict[int, _Stream] = {
            MSG_HIGHRES_IMU: _Stream(1.0 / sc.imu_rate_hz if sc.gyro else None, None),
            MSG_ATTITUDE_QUATERNION: _Stream(att_s, None),
            MSG_ATTITUDE: _Stream(max(att_s, 0.02), None),
            MSG_ACTUATOR_CONTROL_TARGET: _Stream(max(att_s, 0.02), None),
            MSG_HEARTBEAT: _Stream(1.0, None),
            MSG_SYS_STATUS: _Stream(1.0, None),
        }
        for st in self.streams.values():
            st.interval_s = st.default_s

        self._offboard_timeout_s = cfg.failsafe.offboard_loss_timeout_s
        self.params = ParamServer(vehicle_params(self), self.mav)
        self._last_valid_cmd_t_s = 0.0
        self._offboard_lost = False
        self._controls = (0.0, 0.0, 0.0)
        self._att: AttitudeSample | None = None
        self._att_k = -1
        self._gyro_sample: GyroSample | None = None
        self._gyro_k = -1
        self._att_ms_sent = -1  # time_boot_ms of the last ATTITUDE_QUATERNION sent
        self._answered_ms = -2  # time of the last lockstep-matching command
        # The last step's sensor messages, for resending: re-packed each time, so a resend has
        # a fresh sequence number and, with signing, a fresh signature (not a replay).
        self._step_msgs: list[Any] = []
        self._custom_mode = 0
        self._wall0 = clock()
        self._sim_anchor = 0.0
        self._wall_anchor = self._wall0
        if armed:
            self._arm(True, announce=False)
        else:
            plant.motors_off()

    # ---- destinations and parsing ----

    def _update_dests(self) -> None:
        d = list(self.outs)
        for p in self._peers:
            if p not in d:
                d.append(p)
        self._fanout.dests = d

    def _prune_peers(self, now: float) -> None:
        old = [p for p, t in self._peers.items() if now - t > PEER_TIMEOUT_S]
        if old:
            for p in old:
                del self._peers[p]
                self._parsers.forget(p)
            self._update_dests()

    def _new_parser(self) -> mavlink.MAVLink:
        # Signing state is shared by every peer's parser (and persisted with a key file), so
        # a capture replayed from a new address meets the stream it was taken from.
        p = StreamMAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        p.robust_parsing = True
        if self.signing is not None:
            self.signing.install(p, sign_outgoing=False)
        return p

    def poll(self, timeout_s: float) -> int:
        """Wait up to timeout_s for datagrams; handle those queued (at most
        MAX_DATAGRAMS_PER_POLL). Returns how many reads were tried."""
        try:
            r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except InterruptedError:  # pragma: no cover (PEP 475 retries)
            return 0
        if not r:
            return 0
        n = 0
        while n < MAX_DATAGRAMS_PER_POLL:  # a flood must not starve the plant
            n += 1
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # e.g. an ICMP error reported on the socket
            self._datagram(data, (addr[0], addr[1]))
        return n

    def _datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        msgs = self._parsers.parse(data, addr)
        self.counters.truncated_packets = self._parsers.truncated
        if self.signing is not None:
            self.counters.unsigned_rejected = self.signing.counters.rejected
        good = []
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                if m.reason != "Invalid signature":
                    self.counters.bad_packets += 1
            elif isinstance(m, mavlink.MAVLink_unknown):
                self.counters.unknown_messages += 1
            else:
                good.append(m)
        if not good:
            return
        # Register the sender first, so that it gets the answers to its own commands.
        new = addr not in self._peers
        if new and len(self._peers) >= MAX_PEERS:
            self._prune_peers(self.clock())
        if not new or len(self._peers) < MAX_PEERS:
            self._peers[addr] = self.clock()
            if new:
                self._update_dests()
                # In lockstep a newcomer gets the awaited sample at once (else the loop would
                # wait for the next resend); in real time the next sample is due within a
                # period, and a replay would reach it with stale sequence numbers.
                for m in self._step_msgs if self.lockstep else ():
                    buf = m.pack(self.mav)
                    self.mav.seq = (self.mav.seq + 1) % 256
                    try:
                        self.sock.sendto(buf, addr)
                    except OSError:
                        self._fanout.send_errors += 1
        for m in good:
            self.counters.packets += 1
            try:
                self._handle(m, addr)
            except Exception:  # one message must never end the vehicle: count it
                self.counters.handler_errors += 1

    # ---- messages in ----

    def _for_us(self, m: Any, *, broadcast: bool = False) -> bool:
        if mavcmd.addressed(m, SYSTEM_ID, COMPONENT_ID, broadcast=broadcast):
            return True
        self.counters.wrong_target += 1
        return False

    def _handle(self, m: Any, addr: tuple[str, int]) -> None:
        mid = m.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
            if self._for_us(m):  # torque only when addressed to this vehicle
                self._on_controls(m)
        elif mid in (mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT):
            # requests may be broadcast; arming must name this vehicle
            if self._for_us(m, broadcast=m.command != mavlink.MAV_CMD_COMPONENT_ARM_DISARM):
                self._on_command(m)
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:
                self.mav.send(self.mav.timesync_encode(int(self.plant.t_s * 1e9), m.ts1))
        elif mid == mavlink.MAVLINK_MSG_ID_SET_MODE and self._for_us(m):
            self._custom_mode = m.custom_mode
        elif mid in PARAM_MESSAGES and self._for_us(m, broadcast=True):
            self.params.handle(m)

    def _on_controls(self, m: Any) -> None:
        if m.group_mlx != 0:
            self.counters.unsupported_group += 1
            return
        c = m.controls
        c3 = (c[0], c[1], c[2])
        ok = all(-1.0 <= v <= 1.0 for v in c3)  # False for NaN
        ms = m.time_usec // 1000
        if self.lockstep:
            if ms == self._att_ms_sent:
                self._answered_ms = ms  # even while disarmed: arming then proceeds at once
            elif self.armed:
                self.counters.lockstep_mismatch += 1
                return
        if not ok:
            self.counters.rejected_controls += 1
            return
        self._controls = c3
        self._last_valid_cmd_t_s = self.plant.t_s
        if self.armed:
            self.counters.commands_applied += 1
            self.plant.command_controls(c3)
            if self._offboard_lost:
                self._offboard_lost = False
                self._event(mavlink.MAV_SEVERITY_NOTICE, "offboard regained")

    def _ack(self, m: Any, result: int) -> None:
        self.mav.send(
            self.mav.command_ack_encode(
                m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
        )

    def _deny(self, m: Any) -> None:
        self.counters.denied_commands += 1
        self._ack(m, mavlink.MAV_RESULT_DENIED)

    def _on_command(self, m: Any) -> None:
        """Every parameter is checked (:mod:`qst_mav.mavcmd`) before anything changes; a bad
        one is answered MAV_RESULT_DENIED and counted."""
        cmd = m.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = mavcmd.arm_flag(m.param1)
            if arm is None:
                return self._deny(m)
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            self._arm(arm)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = mavcmd.message_id(m.param1), mavcmd.interval_us(m.param2)
            if mid is None or us is None:
                return self._deny(m)
            self._ack(m, self._set_interval(mid, us))
        elif cmd in (mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE):
            get = cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL
            mid = mavcmd.message_id(m.param1, 0xFFFF if get else mavcmd.MAX_MESSAGE_ID)
            if mid is None:
                return self._deny(m)
            self._on_message_query(m, cmd, mid)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            self._send_now(MSG_AUTOPILOT_VERSION)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            mode = mavcmd.custom_mode(m.param2)
            if mode is None or mavcmd.whole(m.param1, 0, 255) is None:
                return self._deny(m)
            self._custom_mode = mode
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)
        return None

    def _on_message_query(self, m: Any, cmd: int, mid: int) -> None:
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            st = self.streams.get(mid)
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            us = 0 if st is None else -1 if st.interval_s is None else round(st.interval_s * 1e6)
            self.mav.send(self.mav.message_interval_encode(mid, us))
        elif self._can_send(mid):
            self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
            self._send_now(mid)
        else:
            self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)

    def _can_send(self, mid: int) -> bool:
        if mid == MSG_HIGHRES_IMU:
            return self._gyro
        return mid in self.streams or mid == MSG_AUTOPILOT_VERSION

    def _set_interval(self, mid: int, interval_us: float) -> int:
        st = self.streams.get(mid)
        if st is None or (mid == MSG_HIGHRES_IMU and not self._gyro):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not math.isfinite(interval_us) or interval_us < -1:
            return mavlink.MAV_RESULT_DENIED
        if interval_us == -1:
            st.interval_s = None
        elif interval_us == 0:
            st.interval_s = st.default_s
        else:
            st.interval_s = max(interval_us * 1e-6, self.plant.step_s)
        if st.interval_s is not None:
            now = self.plant.t_s if mid in SIM_STREAMS else self.clock()
            st.next_due = min(st.next_due, now + st.interval_s) if st.next_due > now else now
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm(self, armed: bool, announce: bool = True) -> None:
        was = self.armed
        self.armed = armed
        self._last_valid_cmd_t_s = self.plant.t_s
        self._offboard_lost = False
        if armed:
            self.plant.command_controls((0.0, 0.0, 0.0))
        else:
            self.plant.motors_off()
            self._sim_anchor, self._wall_anchor = self.plant.t_s, self.clock()
        if announce and was != armed:
            self._event(mavlink.MAV_SEVERITY_INFO, "armed" if armed else "disarmed")

    def _event(self, severity: int, text: str) -> None:
        self.mav.send(self.mav.statustext_encode(severity, text[:50].encode("ascii", "replace")))
        if self.events is not None:
            print(f"t={self.plant.t_s:.3f} {text}", file=self.events, flush=True)

    # ---- messages out ----

    def _attitude(self) -> AttitudeSample:
        k = self.plant.steps
        if self._att is None or self._att_k != k:
            self._att = self.plant.measure_attitude()
            self._att_k = k
        return self._att

    def _gyro_now(self) -> GyroSample:
        k = self.plant.steps
        if self._gyro_sample is None or self._gyro_k != k:
            self._gyro_sample = self.plant.measure_gyro()
            self._gyro_k = k
        return self._gyro_sample

    def _encode(self, mid: int, fresh: bool) -> Any:
        """The message mid, for the current step (fresh) or from the last samples (requests,
        which must not draw new noise: lockstep runs stay reproducible)."""
        t_s = self.plant.t_s
        mav = self.mav
        if mid in (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE):
            att = self._attitude() if fresh or self._att is None else self._att
            if not self._gyro:
                w = (math.nan, math.nan, math.nan)
            elif fresh or self._gyro_sample is None:
                w = self._gyro_now().omega_rad_s
            else:
                w = self._gyro_sample.omega_rad_s
            ms = round(att.t_s * 1000.0)
            q = att.q
            if mid == MSG_ATTITUDE_QUATERNION:
                return mav.attitude_quaternion_encode(ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])
            r, p, y = quat.to_euler(q)
            return mav.attitude_encode(ms, r, p, y, w[0], w[1], w[2])
        if mid == MSG_HIGHRES_IMU:
            g = self._gyro_now() if fresh or self._gyro_sample is None else self._gyro_sample
            nan = math.nan
            w = g.omega_rad_s
            return mav.highres_imu_encode(
                round(g.t_s * 1e6), nan, nan, nan, w[0], w[1], w[2], nan, nan, nan,
                nan, nan, nan, nan, GYRO_FIELDS,
            )  # fmt: skip
        if mid == MSG_ACTUATOR_CONTROL_TARGET:
            lim = self.plant.authority_nm
            tau = self.plant.commanded_torque_nm
            c = [tau[0] / lim[0], tau[1] / lim[1], tau[2] / lim[2], 0.0, 0.0, 0.0, 0.0, 0.0]
            return mav.actuator_control_target_encode(round(t_s * 1e6), 0, c)
        if mid == MSG_HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
            return mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base,
                self._custom_mode, state,
            )  # fmt: skip
        if mid == MSG_SYS_STATUS:
            cnt = self.counters
            sensors = _SENSOR_ATTITUDE | (_SENSOR_GYRO if self._gyro else 0)
            health = sensors if not self._offboard_lost else sensors & ~_SENSOR_ATTITUDE
            bad = cnt.bad_packets + cnt.truncated_packets
            total = bad + cnt.packets
            drop = round(10000 * bad / total) if total else 0
            return mav.sys_status_encode(
                sensors, sensors, health, 0, 65535, -1, -1, _u16(drop), _u16(bad),
                _u16(cnt.rejected_controls), _u16(cnt.wrong_target),
                _u16(cnt.unsigned_rejected), _u16(cnt.lockstep_mismatch),
            )  # fmt: skip
        if mid == MSG_AUTOPILOT_VERSION:
            return mav.autopilot_version_encode(
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                0, 0, 0,
            )  # fmt: skip
        raise KeyError(mid)  # pragma: no cover

    def _send_now(self, mid: int) -> None:
        self.mav.send(self._encode(mid, fresh=False))

    def _emit_due(self) -> None:
        """Send the sensor messages due at the plant's current time."""
        t = self.plant.t_s
        eps = 0.5 * self.plant.step_s
        msgs: list[Any] | None = None
        for mid in SIM_STREAMS:
            st = self.streams[mid]
            if st.interval_s is None or t + eps < st.next_due:
                continue
            st.next_due += st.interval_s
            if st.next_due <= t + eps:
                st.next_due = t + st.interval_s
            msg = self._encode(mid, fresh=True)
            self.mav.send(msg)
            if mid in (MSG_ATTITUDE_QUATERNION, MSG_HIGHRES_IMU):
                if msgs is None:
                    msgs = []
                msgs.append(msg)
                if mid == MSG_ATTITUDE_QUATERNION:
                    self._att_ms_sent = msg.time_boot_ms
        if msgs is not None:
            self._step_msgs = msgs

    def _wall_tasks(self) -> float:
        """HEARTBEAT and SYS_STATUS on the wall clock; returns the wall time of the next."""
        now = self.clock()
        nxt = now + 1.0
        for mid in WALL_STREAMS:
            st = self.streams[mid]
            if st.interval_s is None:
                continue
            if now >= st.next_due:
                self._send_now(mid)
                st.next_due += st.interval_s
                if st.next_due <= now:
                    st.next_due = now + st.interval_s
                if mid == MSG_HEARTBEAT:
                    self._prune_peers(now)
                    if self.signing is not None:
                        self.signing.housekeeping()
            nxt = min(nxt, st.next_due)
        return nxt

    # ---- stepping ----

    def _step(self) -> None:
        self.plant.step()
        if self.log is not None:
            self.log.write(self.plant.log_values(self.armed))
        if (
            self.armed
            and not self._offboard_lost
            and self.plant.t_s - self._last_valid_cmd_t_s > self._offboard_timeout_s
        ):
            self._offboard_lost = True
            self.counters.offboard_losses += 1
            self.plant.command_controls((0.0, 0.0, 0.0))
            self._event(
                mavlink.MAV_SEVERITY_WARNING,
                f"offboard lost {self._offboard_timeout_s:g}s: torque zero",
            )
        self._emit_due()

    def _done(self) -> bool:
        if self.stop_requested:
            return True
        d = self.duration_s
        return d is not None and self.plant.t_s >= d - 0.5 * self.plant.step_s

    def _next_sim_due(self) -> float:
        due = [s.next_due for m in SIM_STREAMS if (s := self.streams[m]).interval_s is not None]
        return min(due) if due else self.plant.t_s + 0.01

    def _realtime_slice(self) -> None:
        """Catch the plant up with the wall clock, then wait for input or the next event."""
        target = self._sim_anchor + (self.clock() - self._wall_anchor)
        h = self.plant.step_s
        while self.plant.t_s + h <= target + 1e-9 and not self._done():
            self._step()
        wall_next = self._wall_tasks()
        now = self.clock()
        sim_wait = self._next_sim_due() - (self._sim_anchor + (now - self._wall_anchor))
        self.poll(min(sim_wait, wall_next - now, 0.05))

    def _lockstep_slice(self) -> None:
        """Wait for the command answering the last attitude sample, then advance one period."""
        start = last_resend = self.clock()
        while self._answered_ms != self._att_ms_sent:
            if self.stop_requested or not self.armed:
                return
            now = self.clock()
            if now - start > self.lockstep_timeout_s:
                raise LockstepTimeoutError(
                    f"lockstep: no SET_ACTUATOR_CONTROL_TARGET answered the sample at "
                    f"t={self._att_ms_sent / 1000:.3f} s within {self.lockstep_timeout_s:g} s "
                    "of wall time; the controller went silent"
                )
            if now - last_resend >= RESEND_S:
                last_resend = now
                for m in self._step_msgs:
                    self.mav.send(m)
            wall_next = self._wall_tasks()
            self.poll(min(wall_next - now, RESEND_S, 0.05))
        st = self.streams[MSG_ATTITUDE_QUATERNION]
        assert st.interval_s is not None
        while not self._done():
            self._step()
            if self._att_ms_sent != self._answered_ms:
                break
        if not self._done():
            self._wall_tasks()
            self.poll(0.0)

    def run(self) -> None:
        """Serve until the duration ends or a stop is requested; raises LockstepTimeoutError."""
        self._emit_due()  # the sample at t = 0
        while not self._done():
            if (
                self.lockstep
                and self.armed
                and self.streams[MSG_ATTITUDE_QUATERNION].interval_s is not None
            ):
                self._lockstep_slice()
                if not self.armed or self.streams[MSG_ATTITUDE_QUATERNION].interval_s is None:
                    self._sim_anchor, self._wall_anchor = self.plant.t_s, self.clock()
            else:
                self._realtime_slice()

    def close(self) -> None:
        if self.log is not None:
            self.log.close()
        if self.signing is not None:
            self.signing.close()

    def summary(self) -> str:
        return (
            f"summary: t={self.plant.t_s:.3f}s steps={self.plant.steps} "
            f"armed={int(self.armed)} {self.counters.summary()} "
            f"send_errors={self._fanout.send_errors}"
        )


def write_stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
