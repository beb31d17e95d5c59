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
