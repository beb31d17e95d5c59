"""The serial link budget: what the requested streams cost at a baud rate, and what fits.

A UART sends 10 bits per byte (8N1: start, 8 data, stop), so a line at ``baud`` carries
``baud / 10`` bytes per second in each direction. A MAVLink 2 frame is a 10-byte header, the
payload, a 2-byte CRC and, when signed, a 13-byte signature. Payload lengths come from
pymavlink's message definitions, including extension fields (ATTITUDE_QUATERNION 48 with its
``repr_offset_q``, HIGHRES_IMU 63, HEARTBEAT 9, SET_ACTUATOR_CONTROL_TARGET 43). MAVLink 2 drops
trailing zero bytes of a payload, so real frames can be shorter: the budget counts the full
length, the worst case.

The control loop is driven by the telemetry: the companion answers every attitude sample with
one SET_ACTUATOR_CONTROL_TARGET. So a stream can cost bytes in both directions: its own frames
down to the companion and the answering commands up to the rig. The uplink also carries the
companion's own traffic (:func:`companion_traffic`: heartbeat, TIMESYNC and the controller's
debug values at ``link.debug_rate_hz``, which alone cost 3.7 kB/s at 20 Hz, a third of a
115200 line). The plan keeps both directions
under ``usage`` of the line (the rest is for STATUSTEXT, COMMAND_ACK, TIMESYNC and jitter) and,
when the requested rates do not fit, scales every variable stream by the same factor so the
ratios between them stay what was asked. :meth:`StreamPlan.reductions` names what was reduced,
for STATUSTEXT and the log: nothing is dropped silently.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from qst_mav.errors import QstMavError

BITS_PER_BYTE = 10  # 8N1
HEADER_BYTES = 10
CRC_BYTES = 2
SIGNATURE_BYTES = 13

HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
SET_ACTUATOR_CONTROL_TARGET = mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
ACTUATOR_CONTROL_TARGET = mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
TIMESYNC = mavlink2.MAVLINK_MSG_ID_TIMESYNC
DEBUG_VECT = mavlink2.MAVLINK_MSG_ID_DEBUG_VECT
NAMED_VALUE_FLOAT = mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT

# The rig's streams: HEARTBEAT at 1 Hz both ways is fixed; each attitude sample is answered by
# one actuator command.
DEFAULT_FIXED_DOWN: Mapping[int, float] = {HEARTBEAT: 1.0}
DEFAULT_FIXED_UP: Mapping[int, float] = {HEARTBEAT: 1.0}
DEFAULT_ANSWERS: Mapping[int, int] = {ATTITUDE_QUATERNION: SET_ACTUATOR_CONTROL_TARGET}


def companion_traffic(debug_rate_hz: float) -> dict[int, float]:
    """What ``qst-mav run`` sends besides its commands (docs/ARCHITECTURE.md, the daemon's
    outputs): HEARTBEAT and TIMESYNC at 1 Hz, and per ``link.debug_rate_hz`` three DEBUG_VECT
    (st_s, st_int, st_z) and two NAMED_VALUE_FLOAT (st_sat, st_err_deg)."""
    return {
        HEARTBEAT: 1.0,
        TIMESYNC: 1.0,
        DEBUG_VECT: 3.0 * debug_rate_hz,
        NAMED_VALUE_FLOAT: 2.0 * debug_rate_hz,
    }


def bridge_fixed_traffic() -> dict[int, float]:
    """What the bridge sends besides its streams: HEARTBEAT and TIMESYNC replies at 1 Hz."""
    return {HEARTBEAT: 1.0, TIMESYNC: 1.0}


class BudgetError(QstMavError, ValueError):
    """A baud rate that cannot carry even the fixed traffic."""


def payload_bytes(msg_id: int) -> int:
    """Full MAVLink 2 payload length of a message id (extensions included)."""
    try:
        return int(mavlink2.mavlink_map[msg_id].unpacker.size)
    except KeyError:
        raise ValueError(f"unknown MAVLink message id {msg_id}") from None


def frame_bytes(msg_id: int, signed: bool = False) -> int:
    """Bytes of one MAVLink 2 frame on the wire: header + payload + CRC (+ signature)."""
    return HEADER_BYTES + payload_bytes(msg_id) + CRC_BYTES + (SIGNATURE_BYTES if signed else 0)


def message_name(msg_id: int) -> str:
    cls = mavlink2.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"MSG{msg_id}"


def line_bytes_per_s(baud: int) -> float:
    """What a UART at ``baud`` carries in one direction (8N1)."""
    return baud / BITS_PER_BYTE


def _floor_rate(hz: float) -> float:
    """Round a granted rate down to a whole Hz (to 0.1 Hz below 10 Hz) so it surely fits."""
    if hz >= 10.0:
        return float(math.floor(hz))
    return math.floor(hz * 10.0) / 10.0


@dataclass(frozen=True)
class StreamPlan:
    """Requested and granted rates (Hz) by message id, and what they cost (bytes/s)."""

    baud: int
    signed: bool
    usage: float
    requested_hz: Mapping[int, float]
    granted_hz: Mapping[int, float]
    down_bytes_s: float  # granted, bridge -> companion
    up_bytes_s: float  # granted, companion -> bridge
    requested_down_bytes_s: float
    requested_up_bytes_s: float
    fixed_down: Mapping[int, float] = field(default_factory=dict)
    fixed_up: Mapping[int, float] = field(default_factory=dict)
    limited_by: str = ""  # "down", "up" or "" (fits)

    @property
    def capacity_bytes_s(self) -> float:
        return line_bytes_per_s(self.baud)

    @property
    def usable_bytes_s(self) -> float:
        return self.usage * self.capacity_bytes_s

    @property
    def reduced(self) -> bool:
        return any(self.granted_hz.get(k, 0.0) < v for k, v in self.requested_hz.items() if v > 0.0)

    def reductions(self) -> list[tuple[int, float, float]]:
        """(message id, requested Hz, granted Hz) for each stream that was cut."""
        return [
            (k, v, self.granted_hz.get(k, 0.0))
            for k, v in sorted(self.requested_hz.items())
            if v > 0.0 and self.granted_hz.get(k, 0.0) < v
        ]

    def statustexts(self) -> list[str]:
        """One STATUSTEXT (<= 50 characters) per reduced stream."""
        return [
            f"link {self.baud}: {message_name(k)} {_fmt(r)}->{_fmt(g)} Hz"[:50]
            for k, r, g in self.reductions()
        ]

    def describe(self) -> str:
        """One log line: the line's capacity, what was asked, what was granted."""
        streams = ", ".join(
            f"{message_name(k)} {_fmt(self.requested_hz[k])}"
            + (f"->{_fmt(self.granted_hz.get(k, 0.0))}" if self.granted_hz.get(k, 0.0) < v else "")
            + " Hz"
            for k, v in sorted(self.requested_hz.items())
            if v > 0.0
        )
        verdict = "fits"
        if self.reduced:
            verdict = f"reduced to fit (the {'uplink' if self.limited_by == 'up' else 'downlink'})"
        fixed_up = sum(frame_bytes(m, self.signed) * r for m, r in self.fixed_up.items())
        return (
            f"link budget at {self.baud} baud ({self.capacity_bytes_s:.0f} B/s each way, "
            f"{self.usage:.0%} usable{', signed' if self.signed else ''}): "
            f"{streams or 'no streams'}"
            f"; down {self.requested_down_bytes_s:.0f}->{self.down_bytes_s:.0f} B/s, "
            f"up {self.requested_up_bytes_s:.0f}->{self.up_bytes_s:.0f} B/s "
            f"({fixed_up:.0f} of them the companion's own): {verdict}"
        )


def _fmt(hz: float) -> str:
    return f"{hz:.0f}" if hz >= 10.0 or hz == int(hz) else f"{hz:.1f}"


def plan_streams(
    requested_hz: Mapping[int, float],
    baud: int,
    *,
    signed: bool = False,
    usage: float = 0.8,
    fixed_down: Mapping[int, float] = DEFAULT_FIXED_DOWN,
    fixed_up: Mapping[int, float] = DEFAULT_FIXED_UP,
    answers: Mapping[int, int] = DEFAULT_ANSWERS,
) -> StreamPlan:
    """The rates that fit ``baud``: the requested ones if they fit, else all scaled down alike.

    ``requested_hz`` maps a message id the bridge streams to its rate (0 = off); ``answers``
    maps a stream to the message the companion sends back for each of its samples.
    """
    if baud <= 0:
        raise BudgetError(f"baud must be positive, got {baud}")
    if not 0.0 < usage <= 1.0:
        raise BudgetError(f"usage must be in (0, 1], got {usage}")
    usable = usage * line_bytes_per_s(baud)
    f_down = sum(frame_bytes(m, signed) * r for m, r in fixed_down.items())
    f_up = sum(frame_bytes(m, signed) * r for m, r in fixed_up.items())
    if f_down >= usable or f_up >= usable:
        raise BudgetError(
            f"{baud} baud ({usable:.0f} usable B/s) cannot carry even the fixed traffic "
            f"(heartbeats, TIMESYNC, the companion's debug values: {max(f_down, f_up):.0f} B/s); "
            "raise the baud rate or lower link.debug_rate_hz"
        )
    v_down = sum(frame_bytes(m, signed) * r for m, r in requested_hz.items() if r > 0.0)
    v_up = sum(
        frame_bytes(answers[m], signed) * r
        for m, r in requested_hz.items()
        if r > 0.0 and m in answers
    )
    s_down = (usable - f_down) / v_down if v_down > 0.0 else math.inf
    s_up = (usable - f_up) / v_up if v_up > 0.0 else math.inf
    scale = min(1.0, s_down, s_up)
    limited_by = "" if scale >= 1.0 else ("up" if s_up < s_down else "down")
    granted: dict[int, float] = {}
    for m, r in requested_hz.items():
        granted[m] = r if scale >= 1.0 or r <= 0.0 else _floor_rate(r * scale)
    g_down = f_down + sum(frame_bytes(m, signed) * r for m, r in granted.items())
    g_up = f_up + sum(
        frame_bytes(answers[m], signed) * r for m, r in granted.items() if m in answers
    )
    return StreamPlan(
        baud=baud,
        signed=signed,
        usage=usage,
        requested_hz=dict(requested_hz),
        granted_hz=granted,
        down_bytes_s=g_down,
        up_bytes_s=g_up,
        requested_down_bytes_s=f_down + v_down,
        requested_up_bytes_s=f_up + v_up,
        fixed_down=dict(fixed_down),
        fixed_up=dict(fixed_up),
        limited_by=limited_by,
    )
