"""The bridge's vehicle side: the rig as a MAVLink 2 vehicle, and the rig-side safety logic.

No socket and no clock here: the caller passes the time (``now_s``, the bridge's monotonic
clock) to every call and hands the bytes it receives to :meth:`BridgeVehicle.on_bytes`; outgoing
frames go to a ``send(frame, droppable)`` callable. So the safety logic is tested with a fake
clock and a fake rig (tests/test_bridge_vehicle.py) and run for real by :mod:`.cli`.

The MAVLink protocol (addressing, commands and their ACKs, COMMAND_INT, GET_MESSAGE_INTERVAL,
modes, pre-arm checks, the offboard failsafe's disarm, parameters, TIMESYNC) is the vehicle
core's (:class:`qst_mav.vehicle.core.VehicleCore`), the same as the SITL's; this module is the
rig behind it. To the companion it is system 1, component 1: HEARTBEAT at 1 Hz
(MAV_TYPE_QUADROTOR, armed flag, the mode), ATTITUDE_QUATERNION time-stamped at the encoder
read, ACTUATOR_CONTROL_TARGET (what is applied) when asked for, STATUSTEXT for events.
SET_ACTUATOR_CONTROL_TARGET (group 0: roll, pitch, yaw in -1..1) becomes torques
(:func:`qst_mav.allocation.from_controls`) and then four voltages
(:class:`qst_mav.allocation.QuanserMixer`), limited to the amplifier's +/-V_max.

Safety, whatever the companion does:

* no motor output before an explicit arm command, refused (MAV_RESULT_DENIED and a STATUSTEXT
  reason) while an encoder is beyond its range or the attitude stream is off; disarm = 0 V and
  amplifiers off;
* a command is valid only if it is addressed to this system, group 0, three finite controls in
  -1..1, and answers a sample no older than ``watchdog_s`` (its ``time_usec`` is the vehicle time
  of the attitude sample it answers); anything else is rejected, counted and never applied;
* watchdog: armed with the motors driven and no valid command for ``failsafe.watchdog_s`` ->
  the safe state (0 V) at exactly that deadline; the next valid command resumes; lost for a
  further QST_OBL_DISARM (2 s; a parameter) -> disarmed, as PX4's offboard failsafe does;
* an encoder beyond the mechanical range (hard stop + ``bridge.range_margin_deg``) -> 0 V and
  disarmed, latched until the encoders are back in range and the companion arms again;
* :meth:`shutdown` (SIGINT/SIGTERM in the CLI) -> 0 V and amplifiers off.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable
from dataclasses import dataclass, field, fields

from pymavlink.dialects.v20 import common as mavlink2

from qst_mav.allocation import QuanserMixer, from_controls
from qst_mav.bridge import budget
from qst_mav.bridge.encoders import EncoderGeometry, GimbalRateFilter
from qst_mav.bridge.rig import SAFE_VOLTAGES, EncoderReading, Rig, Volts4
from qst_mav.config import Config, ConfigError, actuator_torque_authority
from qst_mav.signing import Signing
from qst_mav.vehicle.commands import ACCEPTED, UNSUPPORTED
from qst_mav.vehicle.core import Answer, VehicleCore
from qst_mav.vehicle.counters import Counters
from qst_mav.vehicle.protocol import COMPONENT_ID, MSG_AUTOPILOT_VERSION, SYSTEM_ID
from qst_mav.vehicle.streams import Stream, StreamSchedule

__all__ = ["COMPONENT_ID", "SYSTEM_ID", "BridgeStats", "BridgeVehicle"]

ATTITUDE_QUATERNION = budget.ATTITUDE_QUATERNION
ACTUATOR_CONTROL_TARGET = budget.ACTUATOR_CONTROL_TARGET
HEARTBEAT = budget.HEARTBEAT
STREAMABLE = (ATTITUDE_QUATERNION, ACTUATOR_CONTROL_TARGET)
MAX_STREAM_HZ = 1000.0
RETRY_S = 0.0002  # wait for a newer encoder time stamp
MAX_AGES = 1 << 20  # latency samples kept (8 MiB; over an hour at 250 Hz)

Send = Callable[[bytes, bool], object]
Log = Callable[[str, str], None]  # (level, text)


@dataclass
class BridgeStats:
    """Counters, printed by the CLI at exit. What the vehicle core counts (foreign and denied
    commands, handler errors) is read from its :class:`Counters`, not copied."""

    core: Counters = field(default_factory=Counters, repr=False)
    rx_frames: int = 0
    rx_bad: int = 0  # CRC errors, bad prefixes, truncated frames
    rx_unsigned_rejected: int = 0
    commands_applied: int = 0
    commands_ignored_disarmed: int = 0
    commands_rejected: int = 0
    watchdog_trips: int = 0
    range_faults: int = 0
    attitude_sent: int = 0
    encoder_reads: int = 0
    statustexts: int = 0
    tx_frames: int = 0
    tx_dropped: int = 0
    rx_unknown: int = 0
    # How late the loop ran past the time it last asked to wake at (the host's scheduling,
    # not the bridge's logic): every deadline, the watchdog's among them, is kept this late.
    wake_late_us_max: int = 0

    @property
    def commands_foreign(self) -> int:
        """Addressed to another system / component."""
        return self.core.wrong_target

    @property
    def commands_denied(self) -> int:
        """A parameter not finite, not whole, or out of range."""
        return self.core.denied_commands

    @property
    def handler_errors(self) -> int:
        """A message whose handling raised (counted, never fatal)."""
        return self.core.handler_errors

    def as_dict(self) -> dict[str, int]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "core"}
        for name in ("commands_foreign", "commands_denied", "handler_errors"):
            out[name] = getattr(self, name)
        return out


class BridgeVehicle(VehicleCore):
    """One rig, one serial peer. Call :meth:`step` from the loop and :meth:`on_bytes` with what
    arrives; both return nothing the caller must act on except :meth:`step`'s next deadline.
    The core's times are the bridge clock (``now_s``)."""

    def __init__(
        self,
        cfg: Config,
        rig: Rig,
        send: Send,
        *,
        baud: int,
        boot_s: float,
        signing_key: bytes | Signing | None = None,
        log: Log | None = None,
    ) -> None:
        if cfg.actuators.kind != "quanser":
            raise ConfigError(
                f"{cfg.source}: [actuators.kind] the bridge drives the Quanser rig's four motors; "
                f"it needs kind = 'quanser', got {cfg.actuators.kind!r}"
            )
        self.cfg = cfg
        self.rig = rig
        self._send_bytes = send
        self.boot_s = boot_s
        self.baud = baud
        self.geometry = EncoderGeometry.from_config(cfg)
        self.rates = GimbalRateFilter()
        self.mixer = QuanserMixer(cfg.actuators)
        self.authority_nm = actuator_torque_authority(cfg.actuators)
        self.stats = BridgeStats()
        # Encoder read -> voltages applied, per applied command (the loop's real latency).
        self.command_age_s = array("d")
        super().__init__(
            self._emit, offboard_loss_s=cfg.failsafe.watchdog_s, loss_hi_s=10.0,
            signing_key=signing_key, log=log or (lambda level, text: None),
        )  # fmt: skip
        self.stats.core = self.counters
        # A stream parser that resynchronises right after a false frame (qst_mav.framing).
        self.parser = self.new_parser()
        self.signed = self.signing is not None
        self._init_state(cfg)

    def _init_state(self, cfg: Config) -> None:
        self.fault: str | None = None  # latched range fault
        self.voltages: Volts4 = SAFE_VOLTAGES
        self.controls: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.last_valid_cmd_s: float | None = None
        self.watchdog_tripped = False
        self.last_reading: EncoderReading | None = None
        self.last_rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.stopped = False
        # Streams: requested rates, the budget plan that grants them, and their schedules.
        self.default_hz: dict[int, float] = {
            ATTITUDE_QUATERNION: cfg.sensors.attitude_rate_hz,
            ACTUATOR_CONTROL_TARGET: 0.0,
        }
        self.requested_hz = dict(self.default_hz)
        self._fixed_down = budget.bridge_fixed_traffic()
        self._fixed_up = budget.companion_traffic(cfg.link.debug_rate_hz)
        self.plan = self._plan()
        # The vehicle core's schedule on the bridge clock, at the rates the budget grants; no
        # tolerance (eps 0): a real-time loop wakes at the due time, not on a step grid.
        self.schedule = StreamSchedule(
            {mid: Stream.of(None) for mid in (ATTITUDE_QUATERNION, ACTUATOR_CONTROL_TARGET)},
            step_s=0.0,
            eps=0.0,
        )
        self._read_period = 1.0 / cfg.bridge.read_rate_hz
        self._next_read = self.boot_s
        self._next_heartbeat = self.boot_s
        self._peers: set[tuple[int, int]] = set()
        self._last_att_ms = -1

    @property
    def watchdog_s(self) -> float:
        """COM_OF_LOSS_T: the watchdog and the oldest sample a command may answer."""
        return self.offboard.loss_s

    # ---- time ----

    def time_boot_ms(self, t_s: float) -> int:
        return max(0, round((t_s - self.boot_s) * 1000.0))

    def vehicle_time_ns(self, t: float) -> int:
        return int((t - self.boot_s) * 1e9)

    # ---- outgoing ----

    def _emit(self, msg: mavlink2.MAVLink_message, droppable: bool = False) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats.tx_frames += 1
        if self._send_bytes(bytes(buf), droppable) is False:
            self.stats.tx_dropped += 1

    def event(self, severity: str, text: str, detail: str = "") -> None:
        self.stats.statustexts += 1
        super().event(severity, text, detail)

    def statustext(self, severity: str, text: str, detail: str = "") -> None:
        """STATUSTEXT (50 characters) to the companion; the same line, with ``detail``, to the
        log."""
        self.event(severity, text, detail)

    def mav_state(self) -> int:
        if self.fault is not None:
            return int(mavlink2.MAV_STATE_EMERGENCY)
        if self.watchdog_tripped:
            return int(mavlink2.MAV_STATE_CRITICAL)
        return super().mav_state()

    def _heartbeat(self) -> None:
        if self.signing is not None:
            self.signing.housekeeping()  # 1 Hz: stream timestamps saved next to the key
        self.emit(self.heartbeat_msg())

    def _attitude(self, r: EncoderReading, droppable: bool = True) -> None:
        q = self.geometry.attitude(r.counts)
        p, qr, rr = self.last_rates
        self.emit(
            self.mav.attitude_quaternion_encode(
                self.time_boot_ms(r.t_s), q[0], q[1], q[2], q[3], p, qr, rr, [0.0] * 4
            ),
            droppable,
        )
        self._last_att_ms = self.time_boot_ms(r.t_s)
        self.stats.attitude_sent += 1

    def _actuator_target(self, now_s: float, droppable: bool = True) -> None:
        c = self.controls
        self.emit(
            self.mav.actuator_control_target_encode(
                int((now_s - self.boot_s) * 1e6), 0, [c[0], c[1], c[2], 0.0, 0.0, 0.0, 0.0, 0.0]
            ),
            droppable,
        )

    # ---- the motors ----

    def _output(self, v: Volts4) -> None:
        self.voltages = v
        self.rig.write_voltages(v)

    def _safe(self) -> None:
        self.controls = (0.0, 0.0, 0.0)
        if self.voltages != SAFE_VOLTAGES:
            self._output(SAFE_VOLTAGES)

    def prearm_failures(self, t: float) -> list[str]:
        """An encoder beyond its range (the latched fault, while it lasts), then the core's."""
        if self.last_reading is None:
            self._read(t)
        if self.fault is not None:
            r = self.last_reading
            if r is not None and self.geometry.range_fault(r.counts) is not None:
                return ["encoder out of range"]
        return super().prearm_failures(t)

    def attitude_valid(self) -> bool:
        return self.last_reading is not None

    def on_armed(self, t: float) -> None:
        """Motors stay at 0 V until the first valid command."""
        self.fault = None
        self.rig.enable()
        self.watchdog_tripped = False
        self.last_valid_cmd_s = None
        self.rates.reset()

    def on_disarmed(self, t: float) -> None:
        self._safe()
        self.rig.disable()

    def on_offboard_lost(self, t: float) -> None:
        """The watchdog (:meth:`_check_watchdog`) has made the motors safe and said so."""

    def disarm_at(self, t: float, reason: str = "disarmed", answer: Answer | None = None) -> None:
        self.disarm(reason)
        if answer is not None:
            answer(ACCEPTED)

    def disarm(self, reason: str = "disarmed") -> None:
        self._safe()
        self.offboard.on_disarm()
        if self.armed:
            self.armed = False
            self.rig.disable()
            self.statustext("info", reason)

    # ---- incoming ----

    def on_bytes(self, data: bytes, now_s: float) -> None:
        """Parse what arrived; bad frames (CRC, framing) are counted and skipped."""
        msgs = self.parser.parse_buffer(data)
        if not msgs:
            return
        for m in msgs:
            self.on_message(m, now_s)

    def on_message(self, m: mavlink2.MAVLink_message, now_s: float) -> None:
        """One received message; whatever it holds, it cannot end the bridge."""
        t = m.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            if "signature" in reason:
                self.stats.rx_unsigned_rejected += 1
            else:
                self.stats.rx_bad += 1
            return
        if isinstance(m, mavlink2.MAVLink_unknown):
            self.stats.rx_unknown += 1
            return
        self.stats.rx_frames += 1
        super().on_message(m, now_s)

    def on_peer_heartbeat(self, m: mavlink2.MAVLink_message, t: float) -> None:
        peer = (m.get_srcSystem(), m.get_srcComponent())
        if peer not in self._peers:
            # A new companion: it did not hear what was said before it opened the line.
            self._peers.add(peer)
            if self._log is not None:
                self._log("info", f"companion {peer[0]}/{peer[1]} on the line")
            self._announce_reductions()

    def _command_age_s(self, m: mavlink2.MAVLink_message, now_s: float) -> float | None:
        """Seconds since the encoder read the command answers, or None if it is not valid."""
        if m.group_mlx != 0:
            return None
        for c in m.controls[:3]:
            if not (-1.0 <= c <= 1.0):  # false for NaN too
                return None
        # The command answers the sample stamped time_usec: it must be recent and not ahead
        # (by more than the millisecond rounding of the stamp).
        age_s: float = (now_s - self.boot_s) - m.time_usec * 1e-6
        return age_s if -0.002 <= age_s <= self.watchdog_s else None

    def on_setpoint(self, m: mavlink2.MAVLink_message, now_s: float) -> None:
        if m.group_mlx == 0 and all(-1.0 <= c <= 1.0 for c in m.controls[:3]):
            self.setpoint_heard(now_s)  # streaming, even if too old to apply
        age_s = self._command_age_s(m, now_s)
        if age_s is None:
            self.stats.commands_rejected += 1
            return
        apply, _ = self.offboard.setpoint(now_s, self.armed)
        if not apply:
            self.stats.commands_ignored_disarmed += 1
            return
        if len(self.command_age_s) < MAX_AGES:
            self.command_age_s.append(age_s)
        self.last_valid_cmd_s = now_s
        if self.watchdog_tripped:
            self.watchdog_tripped = False
            self.statustext("notice", "commands back: motors driven again")
        c = (float(m.controls[0]), float(m.controls[1]), float(m.controls[2]))
        tau = from_controls(c, self.authority_nm)
        v = self.mixer.clip(self.mixer.allocate(tau).commands)
        self.controls = c
        self._output(v)
        self.stats.commands_applied += 1
        self.counters.commands_applied += 1

    # ---- streams (the link budget) ----

    def can_send(self, mid: int) -> bool:
        return mid in (HEARTBEAT, *STREAMABLE, MSG_AUTOPILOT_VERSION)

    def send_now(self, mid: int, t: float) -> None:
        if mid == HEARTBEAT:
            self._heartbeat()
        elif mid == ATTITUDE_QUATERNION:
            self._attitude(self._read(t), droppable=False)
        elif mid == ACTUATOR_CONTROL_TARGET:
            self._actuator_target(t, droppable=False)
        elif mid == MSG_AUTOPILOT_VERSION:
            self.emit(self.autopilot_version_msg())

    def interval_us(self, mid: int) -> int:
        """What the budget granted: 0 not available, -1 off."""
        if mid == HEARTBEAT:
            return 1_000_000
        if mid not in STREAMABLE:
            return 0
        hz = self.plan.granted_hz.get(mid, 0.0)
        return round(1e6 / hz) if hz > 0.0 else -1

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: -1 off, 0 default, else the period in us; the granted
        rate is what the link budget allows, and a cut is said in STATUSTEXT."""
        if msg_id not in STREAMABLE:
            return UNSUPPORTED
        if interval_us == -1.0:
            hz = 0.0
        elif interval_us == 0.0:
            hz = self.default_hz[msg_id]
        else:
            hz = min(1e6 / interval_us, MAX_STREAM_HZ)
        self.requested_hz[msg_id] = hz
        self._replan(now_s)
        return ACCEPTED

    def _plan(self) -> budget.StreamPlan:
        return budget.plan_streams(
            self.requested_hz,
            self.baud,
            signed=self.signed,
            usage=self.cfg.bridge.link_usage,
            fixed_down=self._fixed_down,
            fixed_up=self._fixed_up,
        )

    def _replan(self, now_s: float) -> None:
        plan = self._plan()
        self.plan = plan
        if self._log is not None:
            self._log("info", plan.describe())
        self._announce_reductions()
        self._apply_plan(now_s)

    def _apply_plan(self, now_s: float) -> None:
        for mid in self.schedule.streams:
            hz = self.plan.granted_hz.get(mid, 0.0)
            self.schedule.set_period(mid, 1.0 / hz if hz > 0.0 else None, now_s)

    # ---- the loop ----

    def _read(self, now_s: float) -> EncoderReading:
        r = self.rig.read_encoders()
        self.stats.encoder_reads += 1
        self.last_reading = r
        yaw, pitch, roll = self.geometry.angles(r.counts)
        self.last_rates = self.rates.update(r.t_s, yaw, pitch, roll)
        self._next_read = now_s + self._read_period
        fault = self.geometry.range_fault(r.counts)
        if fault is not None and self.fault is None:
            self.fault = fault
            self.stats.range_faults += 1
            self._safe()
            self.statustext("critical", f"{fault}: motors off"[:50])
            self.disarm("disarmed: encoder out of range")
        return r

    def start(self, now_s: float) -> None:
        """First call: schedule the streams and say what the budget granted."""
        self._apply_plan(now_s)
        self._next_read = now_s
        self._next_heartbeat = now_s
        if self._log is not None:
            self._log("info", self.plan.describe())
        self._announce_reductions()

    def _announce_reductions(self) -> None:
        for text in self.plan.statustexts():
            self.statustext("warning", text)

    def step(self, now_s: float) -> float:
        """Do what is due at ``now_s``: encoder read and range check, streams, heartbeat, the
        watchdog. Returns the time of the next thing due."""
        sched = self.schedule
        att_slot = sched.streams[ATTITUDE_QUATERNION].next_due
        due = sched.due(now_s)  # in its order: the attitude before the actuator target
        retry: float | None = None
        att_due = ATTITUDE_QUATERNION in due
        if att_due or now_s >= self._next_read:
            r = self._read(now_s)
            if att_due and self.time_boot_ms(r.t_s) > self._last_att_ms:
                self._attitude(r)
            elif att_due:
                # The encoders have no newer time stamp yet (the companion rejects repeated
                # times): keep the slot and look again shortly.
                sched.hold(ATTITUDE_QUATERNION, att_slot)
                retry = now_s + RETRY_S
        if ACTUATOR_CONTROL_TARGET in due:
            self._actuator_target(now_s)
        if now_s >= self._next_heartbeat:
            self._heartbeat()
            self._next_heartbeat = now_s + 1.0
        deadline = self._check_watchdog(now_s)
        self.check_offboard(now_s)  # the mode falls back; a long loss disarms
        times = [self._next_read, self._next_heartbeat, *sched.due_times()]
        if retry is not None:
            times = [t if t > now_s else retry for t in times]
        if deadline is not None:
            times.append(deadline)
        return min(times)

    def _check_watchdog(self, now_s: float) -> float | None:
        """Safe state once ``watchdog_s`` has passed since the last valid command while the
        motors are driven; returns the watchdog's deadline while it runs."""
        if not self.armed or self.voltages == SAFE_VOLTAGES:
            return None
        last = self.last_valid_cmd_s
        if last is None:
            return None
        deadline = last + self.watchdog_s
        if now_s >= deadline:
            self._safe()
            self.watchdog_tripped = True
            self.stats.watchdog_trips += 1
            self.statustext(
                "warning",
                f"watchdog: no command for {self.watchdog_s * 1e3:.0f} ms, motors 0 V",
                f"last valid command at t={last - self.boot_s:.4f} s, "
                f"motors safe at t={now_s - self.boot_s:.4f} s",
            )
            return None
        return deadline

    def latency_summary(self) -> dict[str, float | None]:
        """Encoder read -> voltages applied (ms), median and 99th percentile, over the applied
        commands: the whole loop (sample out, companion, command back) as the rig sees it."""
        a = sorted(self.command_age_s)
        if not a:
            return {"read_to_apply_ms_p50": None, "read_to_apply_ms_p99": None}

        def pct(p: float) -> float:
            return 1e3 * a[min(len(a) - 1, int(p * len(a)))]

        return {"read_to_apply_ms_p50": pct(0.5), "read_to_apply_ms_p99": pct(0.99)}

    def shutdown(self, reason: str) -> None:
        """Motors to the safe state and amplifiers off, with a last STATUSTEXT."""
        if self.stopped:
            return
        self.stopped = True
        self._safe()
        self.armed = False
        self.rig.disable()
        if self.signing is not None:
            self.signing.close()
        self.statustext("notice", f"bridge stopping ({reason}): motors off"[:50])
