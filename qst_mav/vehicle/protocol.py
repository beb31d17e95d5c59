"""Who the vehicle is on the link, and the modes it knows.

Custom modes use PX4's encoding (``main_mode << 16``, PX4 ``px4_custom_mode.h``) so a ground
station that knows PX4 names them: MANUAL (1), where nothing but the companion's setpoints could
move the motors and so the torque is zero, and OFFBOARD (6), the companion in control.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

SYSTEM_ID = 1
COMPONENT_ID = 1

PX4_MAIN_MANUAL = 1
PX4_MAIN_OFFBOARD = 6
MODE_MANUAL = PX4_MAIN_MANUAL << 16
MODE_OFFBOARD = PX4_MAIN_OFFBOARD << 16
MODE_NAMES = {MODE_MANUAL: "MANUAL", MODE_OFFBOARD: "OFFBOARD"}

SEVERITY = {
    "emergency": mavlink.MAV_SEVERITY_EMERGENCY,
    "critical": mavlink.MAV_SEVERITY_CRITICAL,
    "error": mavlink.MAV_SEVERITY_ERROR,
    "warning": mavlink.MAV_SEVERITY_WARNING,
    "notice": mavlink.MAV_SEVERITY_NOTICE,
    "info": mavlink.MAV_SEVERITY_INFO,
}

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_ACTUATOR_CONTROL_TARGET = mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
MSG_AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_SIM_STATE = mavlink.MAVLINK_MSG_ID_SIM_STATE

PARAM_MESSAGES = frozenset(
    (
        mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
        mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
        mavlink.MAVLINK_MSG_ID_PARAM_SET,
    )
)


def u16(n: int) -> int:
    """A counter as a uint16 field (saturating)."""
    return n if n < 65535 else 65535


# MAVLink FTP (FILE_TRANSFER_PROTOCOL's payload: seq u16, session, opcode, size, req_opcode,
# burst_complete, padding, offset u32, then data). This vehicle has no file server; it says so
# at once, so a ground station that tries FTP first (MAVProxy's parameter download) falls back
# to the parameter protocol instead of waiting out its FTP timeouts.
FTP_OP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_HEADER_LEN = 12
FTP_PAYLOAD_LEN = 251


def ftp_nak(request: bytes | list[int], error: int = FTP_ERR_UNKNOWN_COMMAND) -> list[int]:
    """The NAK payload answering the FTP request payload ``request``: the request's seq + 1,
    its session, opcode NAK, size 1, the request's opcode, and the error code as data."""
    req = bytes(request[:FTP_HEADER_LEN]).ljust(FTP_HEADER_LEN, b"\0")
    seq = ((req[0] | (req[1] << 8)) + 1) & 0xFFFF
    head = [seq & 0xFF, seq >> 8, req[2], FTP_OP_NAK, 1, req[3], 0, 0, 0, 0, 0, 0]
    return head + [error] + [0] * (FTP_PAYLOAD_LEN - FTP_HEADER_LEN - 1)
