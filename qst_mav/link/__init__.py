"""MAVLink links between the daemon and a vehicle: what goes over the wire, typed.

A link turns the vehicle's bytes into typed events (``qst_mav.samples`` samples and the small
records below), and the daemon's commands into bytes. Two backends implement :class:`Link`:

* :mod:`.pymavlink_link` (default): pymavlink on any connection string mavutil understands
  (``udpout:``, ``udpin:``, ``tcp:``, a serial device with a baud rate).
* :mod:`.mavsdk_link`: MAVSDK-Python 4.x (Telemetry for the samples,
  Offboard.set_actuator_control for the commands, with its offboard handshake).

Every event comes with ``rx_ns``, the daemon's monotonic clock (``time.monotonic_ns``) when it
was read, so the daemon can measure telemetry-to-command latency.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from qst_mav.errors import LinkError
from qst_mav.quat import Quat, Vec3

if TYPE_CHECKING:
    from qst_mav.signing import Signing

# MAVLink constants used here (common.xml / minimal.xml), spelled out so that this module does
# not need pymavlink imported.
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_BOOT = 1
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MSG_ID_ATTITUDE_QUATERNION = 31
MSG_ID_HIGHRES_IMU = 105
MSG_ID_SIM_STATE = 108
MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
# SET_ATTITUDE_TARGET type_mask bits
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_IGNORE_ATTITUDE = 128


@dataclass(frozen=True, slots=True)
class VehicleHeartbeat:
    """A HEARTBEAT from the target vehicle."""

    system: int
    component: int
    type: int
    autopilot: int
    armed: bool


@dataclass(frozen=True, slots=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True, slots=True)
class TimesyncReply:
    """The vehicle's answer to our TIMESYNC: ``tc1_ns`` its clock, ``ts1_ns`` ours echoed."""

    tc1_ns: int
    ts1_ns: int


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """A SET_ATTITUDE_TARGET from a ground station or script on the link."""

    q: Quat
    omega_rad_s: Vec3
    type_mask: int


@dataclass(frozen=True, slots=True)
class VehicleTruth:
    """A simulator's ground truth (SIM_STATE: ``q1..q4`` = w, x, y, z, ``xgyro..zgyro``), when
    the vehicle sends it: reported (``final_error_true_deg``), never used for control."""

    q: Quat
    omega_rad_s: Vec3


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters a link keeps (for the summary and the log)."""

    received: int
    sent: int
    bad_data: int
    rejected_unsigned: int  # unsigned, badly signed, replayed or stale-stream packets
    truncated: int = 0  # datagrams that ended inside a frame
    unknown: int = 0  # frames of no known message (their CRC cannot be checked)
    wrong_target: int = 0  # addressed elsewhere, or a reference from no configured GCS
    replayed: int = 0  # signed, but not newer than their stream (or a stale new stream)
    handler_errors: int = 0


class Link(Protocol):
    """What the daemon needs from a backend."""

    name: str
    target_system: int
    target_component: int
    handoff_ns: int
    """When the last command was handed to the transport (the daemon's clock)."""

    def wait_vehicle(self, timeout_s: float) -> VehicleHeartbeat: ...

    def request_streams(self, attitude_rate_hz: float, imu_rate_hz: float) -> list[str]: ...

    def arm(self, timeout_s: float) -> bool: ...

    def begin_control(self, time_usec: int) -> None: ...

    def poll(self, timeout_s: float) -> list[tuple[int, object]]: ...

    def send_controls(self, time_usec: int, controls: Vec3) -> None: ...

    def send_heartbeat(self, system_status: int) -> None: ...

    def send_timesync(self, ts1_ns: int) -> None: ...

    def send_debug(
        self,
        time_usec: int,
        s: Vec3,
        integral: Vec3,
        z: Vec3,
        sat_mask: int,
        error_deg: float,
    ) -> None: ...

    def set_wakeup_fd(self, fd: int) -> None: ...

    def stats(self) -> LinkStats: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


def open_link(
    backend: str,
    connect: str,
    *,
    baud: int,
    source_system: int,
    source_component: int,
    target_system: int,
    signing_key: bytes | Signing | None = None,
    tlog_path: str | Path | None = None,
    gcs_systems: tuple[int, ...] = (255,),
) -> Link:
    """A link of the named backend (``pymavlink`` or ``mavsdk``)."""
    if backend == "pymavlink":
        from qst_mav.link.pymavlink_link import PymavlinkLink

        return PymavlinkLink(
            connect,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            target_system=target_system,
            signing_key=signing_key,
            tlog_path=tlog_path,
            gcs_systems=gcs_systems,
        )
    if backend == "mavsdk":
        from qst_mav.link.mavsdk_link import MavsdkLink

        return MavsdkLink(
            connect,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            target_system=target_system,
            signing_key=signing_key,
            tlog_path=tlog_path,
        )
    raise LinkError(f"unknown backend {backend!r}: expected pymavlink or mavsdk")
