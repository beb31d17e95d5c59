"""COMMAND_LONG and COMMAND_INT, each answered with a COMMAND_ACK naming the requester.

Every parameter is checked (:mod:`qst_mav.mavcmd`) before anything changes; a bad one is
answered MAV_RESULT_DENIED and counted. COMMAND_INT carries the same first four parameters
as floats, so both go through one table. What a command does to the vehicle is the vehicle's
(:class:`~qst_mav.vehicle.core.VehicleCore`'s hooks); which commands exist and how they are
answered is here, once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from qst_mav import mavcmd
from qst_mav.vehicle.protocol import MSG_AUTOPILOT_VERSION

if TYPE_CHECKING:
    from qst_mav.vehicle.core import VehicleCore

ACCEPTED = int(mavlink.MAV_RESULT_ACCEPTED)
DENIED = int(mavlink.MAV_RESULT_DENIED)
UNSUPPORTED = int(mavlink.MAV_RESULT_UNSUPPORTED)


class CommandHandler:
    """Dispatches one vehicle's commands."""

    def __init__(self, core: VehicleCore) -> None:
        self.core = core
        self._table = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._capabilities,
            mavlink.MAV_CMD_DO_SET_MODE: self._set_mode,
        }

    def ack(self, m: Any, result: int) -> None:
        c = self.core
        c.emit(
            c.mav.command_ack_encode(
                m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
        )

    def deny(self, m: Any) -> None:
        self.core.counters.denied_commands += 1
        self.ack(m, DENIED)

    def handle(self, m: Any, t: float) -> None:
        fn = self._table.get(m.command)
        if fn is None:
            self.ack(m, UNSUPPORTED)
        else:
            self.core.answering(lambda: fn(m, t))

    def _arm_disarm(self, m: Any, t: float) -> None:
        arm = mavcmd.arm_flag(m.param1)
        if arm is None:
            self.deny(m)
        elif arm:
            self.core.arm(t, lambda r: self.ack(m, r))
        else:
            self.core.disarm_at(t, answer=lambda r: self.ack(m, r))

    def _set_interval(self, m: Any, t: float) -> None:
        mid, us = mavcmd.message_id(m.param1), mavcmd.interval_us(m.param2)
        if mid is None or us is None:
            self.deny(m)
        else:
            self.ack(m, self.core.set_interval(mid, us, t))

    def _get_interval(self, m: Any, t: float) -> None:
        mid = mavcmd.message_id(m.param1, 0xFFFF)  # MESSAGE_INTERVAL's id field is 16 bits
        if mid is None:
            self.deny(m)
            return
        self.ack(m, ACCEPTED)
        c = self.core
        c.emit(c.mav.message_interval_encode(mid, c.interval_us(mid)))

    def _request_message(self, m: Any, t: float) -> None:
        mid = mavcmd.message_id(m.param1)
        if mid is None:
            self.deny(m)
        elif self.core.can_send(mid):
            self.ack(m, ACCEPTED)
            self.core.send_now(mid, t)
        else:
            self.ack(m, UNSUPPORTED)

    def _capabilities(self, m: Any, t: float) -> None:
        self.ack(m, ACCEPTED)
        self.core.send_now(MSG_AUTOPILOT_VERSION, t)

    def _set_mode(self, m: Any, t: float) -> None:
        """MAV_CMD_DO_SET_MODE as PX4 reads it: param2 the main mode (6 = OFFBOARD), param3 the
        sub mode; a param2 of 256 or more is taken as the whole custom mode (HEARTBEAT's)."""
        main = mavcmd.custom_mode(m.param2)
        sub = mavcmd.whole(m.param3, 0, 255)
        if main is None or sub is None or mavcmd.whole(m.param1, 0, 255) is None:
            self.deny(m)
            return
        mode = main if main > 255 else (main << 16) | (sub << 24)
        self.core.set_mode(mode, t, lambda r: self.ack(m, r))
