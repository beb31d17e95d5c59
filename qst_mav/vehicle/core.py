"""The vehicle state machine every vehicle shares: target filtering, commands and ACKs, modes,
arming with pre-arm checks, the offboard failsafe, parameters, TIMESYNC, STATUSTEXT, signing
and counters.

Pure: it is handed parsed messages with the vehicle time ``t`` (seconds) and answers through
``send(msg, droppable)`` with pymavlink message objects, which the transport packs (the SITL's
UDP fan-out, the bridge's serial queue) or reads directly (the in-process transport). What
depends on the body (sensors, actuators, the stream schedule) is a hook a subclass fills:
:class:`~qst_mav.vehicle.plant_vehicle.PlantVehicle` (a simulated plant) and
:class:`qst_mav.bridge.vehicle.BridgeVehicle` (the rig).

Addressing, the same for every vehicle: a message with target fields is for us when it names
system :data:`SYSTEM_ID` or, for requests any vehicle may answer (REQUEST_MESSAGE, intervals,
parameters...), the broadcast system 0; component 0 or :data:`COMPONENT_ID`. Arming, modes and
setpoints must name this vehicle. Anything else is counted as ``wrong_target``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from qst_mav import mavcmd
from qst_mav.framing import StreamMAVLink
from qst_mav.signing import Signing
from qst_mav.vehicle import offboard as ob
from qst_mav.vehicle.commands import ACCEPTED, DENIED, CommandHandler
from qst_mav.vehicle.counters import Counters
from qst_mav.vehicle.params import Param, ParamServer
from qst_mav.vehicle.protocol import (
    COMPONENT_ID,
    MODE_OFFBOARD,
    MSG_ATTITUDE_QUATERNION,
    PARAM_MESSAGES,
    SEVERITY,
    SYSTEM_ID,
    ftp_nak,
)

Send = Callable[[Any, bool], object]  # (message, droppable)
Log = Callable[[str, str], None]  # (severity name, text)
Answer = Callable[[int], None]  # a command's COMMAND_ACK, given the result

_M = mavlink
_COMMANDS = (_M.MAVLINK_MSG_ID_COMMAND_LONG, _M.MAVLINK_MSG_ID_COMMAND_INT)


class VehicleCore:
    """One vehicle's protocol state. Subclasses implement the hooks below the line."""

    def __init__(
        self,
        send: Send,
        *,
        offboard_loss_s: float,
        loss_hi_s: float = 60.0,
        disarm_s: float = ob.DEFAULT_DISARM_S,
        auto_offboard: bool = True,
        signing_key: bytes | Signing | None = None,
        log: Log | None = None,
    ) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.signing = Signing.from_key(signing_key)
        if self.signing is not None:
            self.signing.install(self.mav)
        self._send = send
        self._log = log
        self.counters = Counters()
        self.armed = False
        self.offboard = ob.Offboard(offboard_loss_s, disarm_s, auto_offboard=auto_offboard)
        self._loss_hi_s = loss_hi_s
        self._held: list[tuple[str, str, str]] | None = None  # events held behind an ACK
        self._pending_mode: tuple[float, Answer] | None = None  # OFFBOARD awaiting a setpoint
        self.commands = CommandHandler(self)
        self.params = ParamServer(self.param_table(), self.mav, self.emit)

    # ---- out ----

    def emit(self, msg: Any, droppable: bool = False) -> None:
        self._send(msg, droppable)

    def event(self, severity: str, text: str, detail: str = "") -> None:
        """STATUSTEXT (50 characters) to the link; the same line, with ``detail``, to the log.
        While a command is handled the event waits for its COMMAND_ACK (:meth:`answering`)."""
        if self._held is not None:
            self._held.append((severity, text, detail))
            return
        if self._log is not None:
            self._log(severity, f"{text} ({detail})" if detail else text)
        self.emit(
            self.mav.statustext_encode(SEVERITY[severity], text[:50].encode("ascii", "replace"))
        )

    def answering(self, handle: Callable[[], None]) -> None:
        """Run ``handle`` (which sends one COMMAND_ACK), then the events it raised: the
        requester reads its answer first, whatever the outcome."""
        held: list[tuple[str, str, str]] = []
        self._held = held
        try:
            handle()
        finally:
            self._held = None
            for ev in held:
                self.event(*ev)

    def heartbeat_msg(self) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base,
            self.offboard.mode, self.mav_state(),
        )  # fmt: skip

    def autopilot_version_msg(self) -> Any:
        return self.mav.autopilot_version_encode(
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
            0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0,
        )  # fmt: skip

    # ---- in ----

    def new_parser(self) -> StreamMAVLink:
        """A parser for one peer, checking signatures with this vehicle's signing state."""
        p = StreamMAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        p.robust_parsing = True
        if self.signing is not None:
            self.signing.install(p, sign_outgoing=False)
        return p

    def on_messages(self, msgs: list[Any], t: float) -> None:
        """Parsed messages, bad frames included (counted, skipped)."""
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                if "signature" not in str(getattr(m, "reason", "")):
                    self.counters.bad_packets += 1
            elif isinstance(m, mavlink.MAVLink_unknown):
                self.counters.unknown_messages += 1
            else:
                self.on_message(m, t)

    def on_message(self, m: Any, t: float) -> None:
        """One good message; whatever it holds, it cannot end the vehicle."""
        self.counters.packets += 1
        try:
            self._dispatch(m, t)
        except Exception:  # a bug: counted, never fatal (the motors must stay safe)
            self.counters.handler_errors += 1

    def for_us(self, m: Any, *, broadcast: bool = False) -> bool:
        if mavcmd.addressed(m, SYSTEM_ID, COMPONENT_ID, broadcast=broadcast):
            return True
        self.counters.wrong_target += 1
        return False

    def _dispatch(self, m: Any, t: float) -> None:
        mid = m.get_msgId()
        if mid == _M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
            if self.for_us(m):
                self.on_setpoint(m, t)
        elif mid in _COMMANDS:
            # requests may be broadcast; arming and modes must name this vehicle
            named = m.command in (_M.MAV_CMD_COMPONENT_ARM_DISARM, _M.MAV_CMD_DO_SET_MODE)
            if self.for_us(m, broadcast=not named):
                self.commands.handle(m, t)
        elif mid == _M.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:
                self.emit(self.mav.timesync_encode(self.vehicle_time_ns(t), m.ts1))
        elif mid == _M.MAVLINK_MSG_ID_SET_MODE:
            if self.for_us(m):
                self._set_mode_message(m, t)
        elif mid in PARAM_MESSAGES:
            if self.for_us(m, broadcast=True):
                self.params.handle(m)
        elif mid == _M.MAVLINK_MSG_ID_HEARTBEAT:
            self.on_peer_heartbeat(m, t)
        elif mid == _M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL and self.for_us(m, broadcast=True):
            self._ftp_refused(m)

    def _ftp_refused(self, m: Any) -> None:
        """No MAVLink FTP here: every request gets its NAK (protocol.ftp_nak)."""
        self.counters.ftp_refused += 1
        nak = ftp_nak(m.payload)
        self.emit(
            self.mav.file_transfer_protocol_encode(0, m.get_srcSystem(), m.get_srcComponent(), nak)
        )

    def _set_mode_message(self, m: Any, t: float) -> None:
        # SET_MODE has no answer of its own; PX4 acknowledges it as MAV_CMD_DO_SET_MODE.
        def answer(result: int) -> None:
            ack = self.mav.command_ack_encode(
                _M.MAV_CMD_DO_SET_MODE, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
            self.emit(ack)

        self.answering(lambda: self.set_mode(int(m.custom_mode), t, answer))

    # ---- arming, modes, the failsafe ----

    def arm(self, t: float, answer: Callable[[int], None] | None = None) -> int:
        """Arm if every pre-arm check passes; else MAV_RESULT_DENIED with the reason in a
        STATUSTEXT. ``answer`` (the COMMAND_ACK) goes out first, the STATUSTEXT after it."""
        if self.armed:
            result = ACCEPTED
        elif failures := self.prearm_failures(t):
            self.counters.arming_refused += 1
            self.event("critical", f"Arming denied: {failures[0]}", "; ".join(failures))
            result = DENIED
        else:
            self.armed = True
            self.offboard.on_arm(t)
            self.on_armed(t)
            if answer is not None:
                answer(ACCEPTED)
                answer = None
            self.event("info", "armed")
            result = ACCEPTED
        if answer is not None:
            answer(result)
        return result

    def disarm_at(
        self, t: float, reason: str = "disarmed", answer: Callable[[int], None] | None = None
    ) -> None:
        """Disarm (always possible); ``answer`` (the COMMAND_ACK) goes out before the news."""
        was = self.armed
        self.armed = False
        self.offboard.on_disarm()
        self.on_disarmed(t)
        if answer is not None:
            answer(ACCEPTED)
        if was:
            self.event("info", reason)

    def set_mode(self, mode: int, t: float, answer: Answer) -> None:
        """Switch mode; ``answer`` gets the result. OFFBOARD asked for just before the first
        setpoint (MAVSDK sends ``Offboard.start`` right behind ``set_*``, and the two may
        cross) waits up to :data:`~.offboard.REQUEST_WAIT_S` of vehicle time for one."""
        why = self.offboard.request(mode, t)
        if why is None:
            answer(ACCEPTED)
        elif mode == MODE_OFFBOARD:
            if self._pending_mode is not None:
                self._refuse_mode(self._pending_mode[1], why)
            self._pending_mode = (t + ob.REQUEST_WAIT_S, answer)
        else:
            self._refuse_mode(answer, why)

    def _refuse_mode(self, answer: Answer, why: str) -> None:
        self.counters.mode_refused += 1
        answer(DENIED)
        self.event("warning", why)

    def setpoint_heard(self, t: float) -> None:
        """A well-formed setpoint arrived: the companion streams; a waiting OFFBOARD request
        is granted."""
        self.offboard.heard(t)
        pending = self._pending_mode
        if pending is not None and self.offboard.request(MODE_OFFBOARD, t) is None:
            self._pending_mode = None
            pending[1](ACCEPTED)

    def check_offboard(self, t: float) -> None:
        """Once per vehicle step: zero torque on offboard loss, disarm when it lasts; an
        OFFBOARD request that saw no setpoint in time is refused."""
        pending = self._pending_mode
        o = self.offboard
        # Most steps (disarmed, or setpoints flowing), where Offboard.check says None, without
        # the call: this runs at the plant's rate.
        if pending is None and (not self.armed or (not o.lost and not t - o.ref_t > o.loss_s)):
            return
        if pending is not None and t >= pending[0]:
            self._pending_mode = None
            self._refuse_mode(pending[1], "offboard refused: no setpoints")
        what = self.offboard.check(t, self.armed)
        if what == ob.LOST:
            self.counters.offboard_losses += 1
            self.on_offboard_lost(t)
        elif what == ob.DISARM:
            self.counters.failsafe_disarms += 1
            self.disarm_at(t, f"offboard lost {self.offboard.disarm_s:g}s: disarmed")

    def prearm_failures(self, t: float) -> list[str]:
        """Why arming would be refused now (empty: it is not). Checks every vehicle makes: the
        companion must get attitude samples, and a first one must have gone out."""
        us = self.interval_us(MSG_ATTITUDE_QUATERNION)
        if us <= 0:
            return ["attitude stream off"]
        if not self.attitude_valid():
            return ["attitude not valid yet"]
        return []

    def param_table(self) -> list[Param]:
        """COM_OF_LOSS_T and QST_OBL_DISARM (see :mod:`.offboard`), then the body's own."""
        o = self.offboard

        def set_loss(v: float) -> None:
            o.loss_s = v

        def set_disarm(v: float) -> None:
            o.disarm_s = v

        return [
            Param("COM_OF_LOSS_T", 0.0, self._loss_hi_s, lambda: o.loss_s, set_loss, True),
            *self.body_params(),
            Param("QST_OBL_DISARM", 0.0, ob.MAX_DISARM_S, lambda: o.disarm_s, set_disarm),
        ]

    # ---- hooks (the body) -------------------------------------------------------------------

    def on_setpoint(self, m: Any, t: float) -> None:
        raise NotImplementedError

    def on_armed(self, t: float) -> None:
        raise NotImplementedError

    def on_disarmed(self, t: float) -> None:
        raise NotImplementedError

    def on_offboard_lost(self, t: float) -> None:
        raise NotImplementedError

    def attitude_valid(self) -> bool:
        raise NotImplementedError

    def vehicle_time_ns(self, t: float) -> int:
        """TIMESYNC's tc1: the vehicle time of ``t``."""
        return int(t * 1e9)

    def mav_state(self) -> int:
        return int(mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY)

    def on_peer_heartbeat(self, m: Any, t: float) -> None:
        """A HEARTBEAT from a peer (the bridge greets a new companion)."""

    def body_params(self) -> list[Param]:
        return []

    def can_send(self, mid: int) -> bool:
        raise NotImplementedError

    def send_now(self, mid: int, t: float) -> None:
        raise NotImplementedError

    def interval_us(self, mid: int) -> int:
        raise NotImplementedError

    def set_interval(self, mid: int, interval_us: float, t: float) -> int:
        raise NotImplementedError
