"""The SITL vehicle: the :class:`qst_mav.sitl.plant.Plant` behind a MAVLink 2 UDP server.

The vehicle itself (commands, streams, lockstep matching, modes, the failsafe, parameters)
is :class:`qst_mav.vehicle.plant_vehicle.PlantVehicle`, which has no I/O; this module is its
socket, its peers and its two loops (real time, lockstep) on the wall clock.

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

import select
import socket
import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

from pymavlink.dialects.v20 import common as mavlink

from qst_mav.config import Config
from qst_mav.errors import QstMavError
from qst_mav.framing import DatagramParsers
from qst_mav.signing import Signing
from qst_mav.sitl.params import plant_params
from qst_mav.sitl.plant import Plant
from qst_mav.sitl.plant.truth_log import GroundTruthLog
from qst_mav.vehicle.counters import Counters
from qst_mav.vehicle.plant_vehicle import PlantVehicle

__all__ = ["Counters", "GroundTruthLog", "LockstepTimeoutError", "Vehicle"]

PEER_TIMEOUT_S = 5.0
MAX_PEERS = 64
MAX_DATAGRAMS_PER_POLL = 256
RESEND_S = 0.2  # lockstep: resend the awaited sample this often while waiting


class LockstepTimeoutError(QstMavError, RuntimeError):
    """The controller stopped answering in lockstep mode."""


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


class Vehicle:
    """The UDP server around a :class:`~qst_mav.vehicle.plant_vehicle.PlantVehicle`.
    :meth:`run` serves until the duration ends, :attr:`stop_requested` is set (signal
    handlers), or lockstep times out."""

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
        self.plant = plant
        self.sock = sock
        sock.setblocking(False)
        self.outs = outs
        self.lockstep = lockstep
        self.duration_s = duration_s
        self.log = log
        self.lockstep_timeout_s = lockstep_timeout_s
        self.events = events
        self.clock = clock
        self.stop_requested = False
        self._fanout = _Fanout(sock)
        self.core = PlantVehicle(
            plant, self._send, gyro=cfg.sensors.gyro,
            attitude_rate_hz=cfg.sensors.attitude_rate_hz, imu_rate_hz=cfg.sensors.imu_rate_hz,
            offboard_loss_s=cfg.failsafe.offboard_loss_timeout_s, lockstep=lockstep,
            body_params=plant_params(plant), signing_key=signing_key, log=self._event,
        )  # fmt: skip
        if log is not None:
            self.core.after_step = lambda: log.write(plant.log_values(self.core.armed))
        self.core.wall_clock = clock
        self.mav = self.core.mav
        self.mav.file = self._fanout
        self.signing = self.core.signing
        self.counters = self.core.counters
        self._parsers = DatagramParsers(self.core.new_parser)
        self._peers: dict[tuple[str, int], float] = {}
        self._update_dests()
        self._sim_anchor = 0.0
        self._wall_anchor = clock()
        self.core.on_disarmed = self._on_disarmed  # type: ignore[method-assign]
        if armed:
            self.core.arm_at_start()

    @property
    def armed(self) -> bool:
        return self.core.armed

    def _send(self, msg: Any, droppable: bool) -> None:
        self.mav.send(msg)

    def _event(self, severity: str, text: str) -> None:
        if self.events is not None:
            print(f"t={self.plant.t_s:.3f} {text}", file=self.events, flush=True)

    def _on_disarmed(self, t: float) -> None:
        PlantVehicle.on_disarmed(self.core, t)
        self._sim_anchor, self._wall_anchor = self.plant.t_s, self.clock()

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
        bad = (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown)
        if any(not isinstance(m, bad) for m in msgs):
            # Register the sender first, so that it gets the answers to its own commands.
            self._register(addr)
        self.core.on_messages(msgs, self.plant.t_s)

    def _register(self, addr: tuple[str, int]) -> None:
        new = addr not in self._peers
        if new and len(self._peers) >= MAX_PEERS:
            self._prune_peers(self.clock())
        if new and len(self._peers) >= MAX_PEERS:
            return
        self._peers[addr] = self.clock()
        if not new:
            return
        self._update_dests()
        # In lockstep a newcomer gets the awaited sample at once (else the loop would wait for
        # the next resend); in real time the next sample is due within a period, and a replay
        # would reach it with stale sequence numbers.
        for m in self.core.step_msgs if self.lockstep else ():
            buf = m.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self._fanout.send_errors += 1

    # ---- stepping ----

    def _wall_tasks(self) -> float:
        """HEARTBEAT and SYS_STATUS on the wall clock; returns the wall time of the next."""
        now = self.clock()
        nxt, beat = self.core.wall_tasks(now)
        if beat:
            self._prune_peers(now)
            if self.signing is not None:
                self.signing.housekeeping()
        return nxt

    def _done(self) -> bool:
        if self.stop_requested:
            return True
        d = self.duration_s
        return d is not None and self.plant.t_s >= d - 0.5 * self.plant.step_s

    def _realtime_slice(self) -> None:
        """Catch the plant up with the wall clock, then wait for input or the next event."""
        target = self._sim_anchor + (self.clock() - self._wall_anchor)
        h = self.plant.step_s
        while self.plant.t_s + h <= target + 1e-9 and not self._done():
            self.core.step()
        wall_next = self._wall_tasks()
        now = self.clock()
        sim_next = self.core.schedule.next_due(self.plant.t_s + 0.01)
        sim_wait = sim_next - (self._sim_anchor + (now - self._wall_anchor))
        self.poll(min(sim_wait, wall_next - now, 0.05))

    def _await_answer(self) -> None:
        """Lockstep: wait for the command answering the last attitude sample."""
        core = self.core
        start = last_resend = self.clock()
        while core.awaiting_answer():
            if self.stop_requested or not core.armed:
                return
            now = self.clock()
            if now - start > self.lockstep_timeout_s:
                raise LockstepTimeoutError(
                    f"lockstep: no SET_ACTUATOR_CONTROL_TARGET answered the sample at "
                    f"t={core.att_ms_sent / 1000:.3f} s within {self.lockstep_timeout_s:g} s "
                    "of wall time; the controller went silent"
                )
            if now - last_resend >= RESEND_S:
                last_resend = now
                for m in core.step_msgs:
                    self.mav.send(m)
            wall_next = self._wall_tasks()
            self.poll(min(wall_next - now, RESEND_S, 0.05))

    def _lockstep_slice(self) -> None:
        """Wait for the answer, then advance to the next attitude sample."""
        self._await_answer()
        if self.stop_requested or not self.core.armed:
            return
        while not self._done():
            self.core.step()
            if self.core.awaiting_answer():
                break
        if not self._done():
            self._wall_tasks()
            self.poll(0.0)

    def run(self) -> None:
        """Serve until the duration ends or a stop is requested; raises LockstepTimeoutError."""
        core = self.core
        core.emit_due()  # the sample at t = 0
        while not self._done():
            if self.lockstep and core.armed and core.attitude_streaming():
                self._lockstep_slice()
                if not core.armed or not core.attitude_streaming():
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
            f"armed={int(self.core.armed)} {self.counters.summary()} "
            f"send_errors={self._fanout.send_errors}"
        )


def write_stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
