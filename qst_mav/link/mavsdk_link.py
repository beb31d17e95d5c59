"""The MAVSDK backend: the same loop over MAVSDK-Python 4.x (a ctypes binding of libcmavsdk).

For users whose autopilot expects MAVSDK's offboard handshake. What it uses:

* samples: ``Telemetry.subscribe_attitude_quaternion`` (``timestamp_us`` is the message's
  ``time_boot_ms * 1000``) and ``Telemetry.subscribe_imu``; the armed state from
  ``Telemetry.subscribe_armed``; rates with ``Telemetry.set_rate_*`` (MAV_CMD_SET_MESSAGE_INTERVAL);
  ``Action.arm`` for ``--arm``;
* commands: the offboard handshake (a setpoint first, then ``Offboard.start``), then on every
  cycle ``Offboard.set_actuator_control`` (MAVSDK's copy of the setpoint, which it re-sends at
  20 Hz if the daemon stalls) *and* the same controls as a SET_ACTUATOR_CONTROL_TARGET through
  ``MavlinkDirect.send_message``, stamped with the sample's ``time_boot_ms * 1000``.

Why both (measured with mavsdk 4.1.0, see docs/DEPLOY.md and tests/test_link_mavsdk.py):
``Offboard.set_actuator_control`` does not transmit when called. It stores the setpoint and
restarts MAVSDK's 20 Hz resend timer, so a new setpoint first goes out about 50 ms later, and
while it is called faster than 20 Hz nothing goes out at all; and what goes out carries MAVSDK's
own clock in ``time_usec``, not the sample's, so a lockstep vehicle cannot match it. Offboard
alone cannot carry a 250 Hz torque loop. ``MavlinkDirect`` sends at once, with our time stamp.

Not available through MAVSDK-Python 4.1 (each documented): MAVLink signing (no API: the backend
refuses ``--signing-key``), the raw-traffic ``.tlog`` (MAVSDK owns the socket), our own
HEARTBEAT (MAVSDK sends one at 1 Hz whatever our health, so the stale failsafe cannot stop it),
our own TIMESYNC (MAVSDK runs its own; the daemon extrapolates the vehicle clock from samples).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from qst_mav.cliargs import UsageError, translate_connection
from qst_mav.link import (
    ATT_IGNORE_ATTITUDE,
    ATT_IGNORE_PITCH_RATE,
    ATT_IGNORE_ROLL_RATE,
    ATT_IGNORE_YAW_RATE,
    AttitudeTarget,
    LinkError,
    LinkStats,
    VehicleHeartbeat,
    VehicleTruth,
)
from qst_mav.quat import Vec3
from qst_mav.samples import AttitudeSample, GyroSample

log = logging.getLogger("qst_mav.link.mavsdk")

_SAC = (
    '{"time_usec": %d, "group_mlx": 0, "target_system": %d, "target_component": %d, '
    '"controls": [%.9g, %.9g, %.9g, 0, 0, 0, 0, 0]}'
)


def mavsdk_url(connect: str, baud: int) -> str:
    """A MAVSDK connection URL from either form (:func:`qst_mav.cliargs.translate_connection`):
    MAVSDK's own (``udpin://H:P``, ``serial:///dev/ttyUSB0:921600``) normalized, pymavlink's
    ``udpin:H:P``, ``udp:H:P``, ``udpout:H:P``, ``tcp:H:P``, ``tcpin:H:P`` and serial devices
    (``/dev/ttyACM0`` with the config's baud, or ``DEVICE,BAUD``) translated. A malformed one
    is a LinkError that lists the accepted forms."""
    try:
        return translate_connection(connect, "mavsdk", baud=baud)
    except UsageError as exc:
        raise LinkError(str(exc)) from None


class MavsdkLink:
    """A :class:`qst_mav.link.Link` over MAVSDK-Python (see the module docstring)."""

    name = "mavsdk"

    def __init__(
        self,
        connect: str,
        *,
        baud: int = 921600,
        source_system: int = 1,
        source_component: int = 191,
        target_system: int = 0,
        signing_key: object | None = None,
        tlog_path: str | Path | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if signing_key is not None:
            raise LinkError(
                "--signing-key is not available with --backend mavsdk: MAVSDK-Python 4.1 "
                "exposes no MAVLink signing API; use --backend pymavlink"
            )
        import mavsdk

        _route_mavsdk_logs(mavsdk)
        self.url = mavsdk_url(connect, baud)
        self.clock_ns = clock_ns
        self.source_system = source_system
        self.source_component = source_component
        self.wanted_target_system = target_system
        self.target_system = target_system
        self.target_component = 1
        if tlog_path is not None:
            log.warning(
                "no traffic.tlog with --backend mavsdk: MAVSDK owns the socket (cycles.csv is "
                "written as usual)"
            )
        self.sdk = mavsdk.Mavsdk(
            mavsdk.Configuration.create_manual(source_system, source_component, True)
        )
        result = self.sdk.add_any_connection(self.url)
        if result != mavsdk.ConnectionResult.SUCCESS:
            self.sdk.destroy()
            raise LinkError(f"MAVSDK cannot open {self.url!r}: {result.name}")
        self.system: Any = None
        self.telemetry: Any = None
        self.offboard: Any = None
        self.action: Any = None
        self.direct: Any = None
        self._events: deque[tuple[int, object]] = deque()
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)
        self._fds = [self._r]
        self._wake_fd: int | None = None
        self._lock = threading.Lock()
        self.received = 0
        self.sent = 0
        self.handoff_ns = 0
        self.offboard_started = False

    # ---- callbacks (MAVSDK's threads) ----

    def _push(self, ev: object) -> None:
        self._events.append((self.clock_ns(), ev))
        self.received += 1
        with contextlib.suppress(BlockingIOError):
            os.write(self._w, b"x")

    def _on_quaternion(self, q: Any, _ud: Any) -> None:
        self._push(AttitudeSample(q.timestamp_us * 1e-6, (q.w, q.x, q.y, q.z)))

    def _on_imu(self, imu: Any, _ud: Any) -> None:
        w = imu.angular_velocity_frd
        self._push(
            GyroSample(imu.timestamp_us * 1e-6, (w.forward_rad_s, w.right_rad_s, w.down_rad_s))
        )

    def _on_armed(self, armed: Any, _ud: Any) -> None:
        self._push(VehicleHeartbeat(self.target_system, self.target_component, 0, 0, bool(armed)))

    def _on_attitude_target(self, m: Any, _ud: Any) -> None:
        try:
            f = json.loads(m.fields_json)
            tm = int(f["type_mask"])
            if tm & ATT_IGNORE_ATTITUDE:
                return
            q = f["q"]
            w = (
                0.0 if tm & ATT_IGNORE_ROLL_RATE else float(f["body_roll_rate"]),
                0.0 if tm & ATT_IGNORE_PITCH_RATE else float(f["body_pitch_rate"]),
                0.0 if tm & ATT_IGNORE_YAW_RATE else float(f["body_yaw_rate"]),
            )
            self._push(AttitudeTarget((float(q[0]), float(q[1]), float(q[2]), float(q[3])), w, tm))
        except (KeyError, ValueError, TypeError, IndexError):
            return

    def _on_sim_state(self, m: Any, _ud: Any) -> None:
        # (parsed on MAVSDK's thread: the JSON costs the daemon's loop nothing)
        try:
            f = json.loads(m.fields_json)
            q = (float(f["q1"]), float(f["q2"]), float(f["q3"]), float(f["q4"]))
            w = (float(f["xgyro"]), float(f["ygyro"]), float(f["zgyro"]))
        except (KeyError, ValueError, TypeError):
            return
        self._push(VehicleTruth(q, w))

    # ---- handshake ----

    def wait_vehicle(self, timeout_s: float) -> VehicleHeartbeat:
        from mavsdk.plugins.action.action import Action
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.offboard.offboard import Offboard
        from mavsdk.plugins.telemetry.telemetry import Telemetry

        system = self.sdk.first_autopilot(timeout_s)
        if system is None:
            raise LinkError(
                f"no autopilot found by MAVSDK on {self.url!r} within {timeout_s:g} s: is the "
                "vehicle sending to this address? (udpin://HOST:PORT waits for a vehicle that "
                "sends there, e.g. qst-mav sitl --out HOST:PORT)"
            )
        sid = system.get_system_id()
        if self.wanted_target_system and sid != self.wanted_target_system:
            raise LinkError(f"MAVSDK found system {sid}, not link.target_system {sid}")
        self.system = system
        self.target_system = sid
        comps = [c for c in system.component_ids() if c]
        self.target_component = 1 if 1 in comps or not comps else comps[0]
        self.telemetry = Telemetry(system)
        self.offboard = Offboard(system)
        self.action = Action(system)
        self.direct = MavlinkDirect(system)
        t = self.telemetry
        # The armed state comes with the vehicle's next HEARTBEAT; until then MAVSDK says
        # "disarmed", so wait for the first report (1 Hz) rather than guess.
        first: list[bool] = []
        got = threading.Event()

        def on_armed(armed: Any, ud: Any) -> None:
            if not got.is_set():
                first.append(bool(armed))
                got.set()
            else:
                self._on_armed(armed, ud)

        t.subscribe_armed(on_armed)
        got.wait(min(timeout_s, 2.5))
        armed = first[0] if first else bool(t.armed())
        t.subscribe_attitude_quaternion(self._on_quaternion)
        t.subscribe_imu(self._on_imu)
        self.direct.subscribe_message("SET_ATTITUDE_TARGET", self._on_attitude_target)
        self.direct.subscribe_message("SIM_STATE", self._on_sim_state)  # a simulator's truth
        return VehicleHeartbeat(sid, self.target_component, 0, 0, armed)

    def request_streams(self, attitude_rate_hz: float, imu_rate_hz: float) -> list[str]:
        warnings = []
        for what, fn, hz in (
            ("ATTITUDE_QUATERNION", self.telemetry.set_rate_attitude_quaternion, attitude_rate_hz),
            ("HIGHRES_IMU", self.telemetry.set_rate_imu, imu_rate_hz),
        ):
            if hz <= 0.0:
                continue
            try:
                fn(hz)
            except Exception as exc:  # mavsdk raises TelemetryError with the result
                warnings.append(
                    f"the vehicle refused the rate {hz:g} Hz for {what} (MAVSDK: {exc}): it "
                    "streams at whatever rate it was set to"
                )
        return warnings

    def arm(self, timeout_s: float) -> bool:
        try:
            self.action.arm()
        except Exception as exc:  # ActionError
            log.warning("MAVSDK Action.arm failed: %s", exc)
            return False
        return True

    def begin_control(self, time_usec: int) -> None:
        """The offboard handshake: a (zero) setpoint first, then ``Offboard.start``."""
        from mavsdk.plugins.offboard.offboard import ActuatorControl, ActuatorControlGroup

        self.offboard.set_actuator_control(ActuatorControl([ActuatorControlGroup([0.0] * 8)]))
        try:
            self.offboard.start()
            self.offboard_started = True
        except Exception as exc:  # OffboardError
            log.warning(
                "MAVSDK Offboard.start failed (%s): the vehicle is not in offboard mode; "
                "commands are sent anyway",
                exc,
            )

    # ---- loop ----

    def set_wakeup_fd(self, fd: int) -> None:
        self._wake_fd = fd
        self._fds = [self._r, fd]

    def poll(self, timeout_s: float) -> list[tuple[int, object]]:
        ev = self._events
        if not ev:
            try:
                ready = select.select(self._fds, [], [], max(timeout_s, 0.0))[0]
            except InterruptedError:  # pragma: no cover
                return []
            if self._wake_fd is not None and self._wake_fd in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_fd, 512)
        with contextlib.suppress(BlockingIOError):
            os.read(self._r, 4096)
        out = []
        while ev:
            out.append(ev.popleft())
        return out

    def send_controls(self, time_usec: int, controls: Vec3) -> None:
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkMessage
        from mavsdk.plugins.offboard.offboard import ActuatorControl, ActuatorControlGroup

        c0, c1, c2 = controls
        self.handoff_ns = self.clock_ns()
        self.direct.send_message(
            MavlinkMessage(
                "SET_ACTUATOR_CONTROL_TARGET",
                self.source_system,
                self.source_component,
                self.target_system,
                self.target_component,
                _SAC % (time_usec, self.target_system, self.target_component, c0, c1, c2),
            )
        )
        self.offboard.set_actuator_control(
            ActuatorControl([ActuatorControlGroup([c0, c1, c2, 0.0, 0.0, 0.0, 0.0, 0.0])])
        )
        self.sent += 1

    def send_heartbeat(self, system_status: int) -> None:
        """MAVSDK sends its own HEARTBEAT at 1 Hz; it cannot be withheld (documented)."""

    def send_timesync(self, ts1_ns: int) -> None:
        """MAVSDK runs its own TIMESYNC; nothing to do."""

    def send_debug(
        self,
        time_usec: int,
        s: Vec3,
        integral: Vec3,
        z: Vec3,
        sat_mask: int,
        error_deg: float,
    ) -> None:
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkMessage

        def send(name: str, fields: dict[str, Any]) -> None:
            self.direct.send_message(
                MavlinkMessage(
                    name, self.source_system, self.source_component, 0, 0, json.dumps(fields)
                )
            )

        for n, v in (("st_s", s), ("st_int", integral), ("st_z", z)):
            send("DEBUG_VECT", {"name": n, "time_usec": time_usec, "x": v[0], "y": v[1], "z": v[2]})
        t_ms = (time_usec // 1000) & 0xFFFFFFFF
        send(
            "NAMED_VALUE_FLOAT", {"time_boot_ms": t_ms, "name": "st_sat", "value": float(sat_mask)}
        )
        send("NAMED_VALUE_FLOAT", {"time_boot_ms": t_ms, "name": "st_err_deg", "value": error_deg})

    def stats(self) -> LinkStats:
        return LinkStats(self.received, self.sent, 0, 0)

    def flush(self) -> None:
        """Nothing buffered here."""

    def close(self) -> None:
        if self.offboard_started:
            try:
                self.offboard.stop()
            except Exception as exc:  # OffboardError: the vehicle may be gone
                log.info("MAVSDK Offboard.stop: %s", exc)
        self.sdk.destroy()
        for fd in (self._r, self._w):
            with contextlib.suppress(OSError):
                os.close(fd)


_LOGS_ROUTED = False


def _route_mavsdk_logs(mavsdk: Any) -> None:
    """MAVSDK's own log lines (ANSI-coloured, on stdout) go to our logger instead, so stdout
    stays one plain line per event for journald."""
    global _LOGS_ROUTED
    if _LOGS_ROUTED:
        return
    levels = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        log.log(levels.get(int(level), logging.INFO), "MAVSDK: %s", message)
        return True

    mavsdk.log_subscribe(handler)
    _LOGS_ROUTED = True
