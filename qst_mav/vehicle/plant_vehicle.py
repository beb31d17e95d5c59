"""The simulated vehicle: a plant behind :class:`~qst_mav.vehicle.core.VehicleCore`, with no I/O.

The SITL (:mod:`qst_mav.sitl.vehicle`, UDP) and the in-process transport
(:mod:`qst_mav.experiments.inprocess`, no sockets) both drive this one object, so they make the
same random draws in the same order and the same decisions at the same steps by construction.

Time. Sensor streams (HIGHRES_IMU, ATTITUDE_QUATERNION, ATTITUDE, ACTUATOR_CONTROL_TARGET,
SIM_STATE, in that order within a step, so a controller that cycles on the attitude has the
gyro first) are scheduled on vehicle time, the plant's simulated time, and stamped with it.
HEARTBEAT and SYS_STATUS are link messages on the caller's wall clock (:meth:`wall_tasks`).
Samples are drawn once per step and cached: a REQUEST_MESSAGE re-sends the last sample and
draws no new noise, so lockstep runs stay reproducible.

Lockstep: a SET_ACTUATOR_CONTROL_TARGET whose ``time_usec`` is the last ATTITUDE_QUATERNION's
``time_boot_ms * 1000`` answers it (:attr:`answered`); while armed, any other is a mismatch,
counted and dropped. Without a gyro (the rig) ATTITUDE_QUATERNION's rate fields are NaN
("unknown") and HIGHRES_IMU is not offered; HIGHRES_IMU's fields_updated is 56 (gyro x, y, z).

SIM_STATE (id 108, what PX4's and ArduPilot's SITLs send) carries the plant's true attitude
(q1..q4 = w, x, y, z; roll, pitch, yaw) and true body rates (xgyro, ygyro, zgyro, rad/s) so a
client can report its true error; its position fields are 0 (a rig on a stand).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.vehicle.core import Log, Send, VehicleCore
from qst_mav.vehicle.params import Param
from qst_mav.vehicle.plant_messages import PlantMessages
from qst_mav.vehicle.protocol import (
    MSG_ACTUATOR_CONTROL_TARGET,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_AUTOPILOT_VERSION,
    MSG_HEARTBEAT,
    MSG_HIGHRES_IMU,
    MSG_SIM_STATE,
    MSG_SYS_STATUS,
)
from qst_mav.vehicle.streams import Stream, StreamSchedule

SIM_STATE_DEFAULT_S = 0.02  # 50 Hz, as ATTITUDE


class Plant(Protocol):
    """What the vehicle needs of ``qst_mav.sitl.plant.Plant``."""

    step_s: float

    @property
    def authority_nm(self) -> tuple[float, float, float]: ...
    @property
    def t_s(self) -> float: ...
    @property
    def steps(self) -> int: ...
    @property
    def q(self) -> tuple[float, float, float, float]: ...
    @property
    def omega_rad_s(self) -> tuple[float, float, float]: ...
    @property
    def commanded_torque_nm(self) -> tuple[float, float, float]: ...
    def step(self) -> None: ...
    def measure_attitude(self) -> AttitudeSample: ...
    def measure_gyro(self) -> GyroSample: ...
    def command_controls(self, c: Any) -> None: ...
    def motors_off(self) -> None: ...


class PlantVehicle(VehicleCore):
    """One plant as a MAVLink vehicle. Call :meth:`emit_due` once at t = 0, then :meth:`step`
    per plant step; hand received messages to :meth:`on_message`."""

    def __init__(
        self,
        plant: Plant,
        send: Send,
        *,
        gyro: bool,
        attitude_rate_hz: float,
        imu_rate_hz: float,
        offboard_loss_s: float,
        lockstep: bool = False,
        body_params: list[Param] | None = None,
        log: Log | None = None,
        **core: Any,
    ) -> None:
        self.plant = plant
        self.gyro = gyro
        self.lockstep = lockstep
        self._body_params = body_params or []
        self.sensors = PlantMessages(plant, gyro)
        att_s = 1.0 / attitude_rate_hz
        self.schedule = StreamSchedule(
            {
                MSG_HIGHRES_IMU: Stream.of(1.0 / imu_rate_hz if gyro else None),
                MSG_ATTITUDE_QUATERNION: Stream.of(att_s),
                MSG_ATTITUDE: Stream.of(max(att_s, 0.02)),
                MSG_ACTUATOR_CONTROL_TARGET: Stream.of(max(att_s, 0.02)),
                MSG_SIM_STATE: Stream.of(SIM_STATE_DEFAULT_S),
            },
            plant.step_s,
        )
        self.wall = StreamSchedule(
            {MSG_HEARTBEAT: Stream.of(1.0), MSG_SYS_STATUS: Stream.of(1.0)}, plant.step_s, eps=0.0
        )
        self.att_ms_sent = -1  # time_boot_ms of the last ATTITUDE_QUATERNION sent
        self.answered_ms = -2  # time of the last lockstep-matching command
        # The last step's sensor messages, for resending (the SITL re-packs them: a resend has a
        # fresh sequence number and, with signing, a fresh signature, not a replay).
        self.step_msgs: list[Any] = []
        self.after_step: Callable[[], None] | None = None  # e.g. the ground-truth log
        self.wall_clock: Callable[[], float] | None = None  # HEARTBEAT's clock (None: t)
        super().__init__(send, offboard_loss_s=offboard_loss_s, log=log, **core)
        plant.motors_off()

    def arm_at_start(self) -> None:
        """Armed from the start (``qst-mav sitl --armed``): the operator's choice, before any
        sample went out, so without the pre-arm checks and without a STATUSTEXT."""
        self.armed = True
        self.offboard.on_arm(self.plant.t_s)
        self.on_armed(self.plant.t_s)

    # ---- the hooks ----

    def body_params(self) -> list[Param]:
        return self._body_params

    def attitude_valid(self) -> bool:
        return self.att_ms_sent >= 0

    def on_armed(self, t: float) -> None:
        self.plant.command_controls((0.0, 0.0, 0.0))

    def on_disarmed(self, t: float) -> None:
        self.plant.motors_off()

    def on_offboard_lost(self, t: float) -> None:
        self.plant.command_controls((0.0, 0.0, 0.0))
        self.event("warning", f"offboard lost {self.offboard.loss_s:g}s: torque zero")

    def on_setpoint(self, m: Any, t: float) -> None:
        c = self.counters
        if m.group_mlx != 0:
            c.unsupported_group += 1
            return
        u = m.controls
        c0, c1, c2 = c3 = (u[0], u[1], u[2])
        ok = -1.0 <= c0 <= 1.0 and -1.0 <= c1 <= 1.0 and -1.0 <= c2 <= 1.0  # False for NaN
        if ok:
            self.setpoint_heard(t)
        if self.lockstep:
            ms = m.time_usec // 1000
            if ms == self.att_ms_sent:
                self.answered_ms = ms  # even while disarmed: arming then proceeds at once
            elif self.armed:
                c.lockstep_mismatch += 1
                return
        if not ok:
            c.rejected_controls += 1
            return
        apply, regained = self.offboard.setpoint(t, self.armed)
        if apply:
            c.commands_applied += 1
            self.plant.command_controls(c3)
            if regained:
                self.event("notice", "offboard regained")

    def can_send(self, mid: int) -> bool:
        if mid == MSG_HIGHRES_IMU:
            return self.gyro
        known = self.schedule.streams.keys() | self.wall.streams.keys()
        return mid in known or mid == MSG_AUTOPILOT_VERSION

    def send_now(self, mid: int, t: float) -> None:
        self.emit(self.encode(mid, fresh=False))

    def interval_us(self, mid: int) -> int:
        if mid in self.wall.streams:
            return self.wall.interval_us(mid)
        if mid == MSG_HIGHRES_IMU and not self.gyro:
            return 0
        return self.schedule.interval_us(mid)

    def set_interval(self, mid: int, interval_us: float, t: float) -> int:
        """SET_MESSAGE_INTERVAL; wall-clock streams are rescheduled on the wall clock."""
        if mid in self.wall.streams:
            wall = t if self.wall_clock is None else self.wall_clock()
            return self.wall.set_interval(mid, interval_us, wall)
        if mid not in self.schedule.streams or (mid == MSG_HIGHRES_IMU and not self.gyro):
            return 3  # MAV_RESULT_UNSUPPORTED
        return self.schedule.set_interval(mid, interval_us, t)

    # ---- messages out ----

    def encode(self, mid: int, fresh: bool) -> Any:
        """The message ``mid``: for the current step (fresh) or from the last samples."""
        if mid == MSG_HEARTBEAT:
            return self.heartbeat_msg()
        if mid == MSG_SYS_STATUS:
            return self.sensors.sys_status(self.mav, self.counters, self.offboard.lost)
        if mid == MSG_AUTOPILOT_VERSION:
            return self.autopilot_version_msg()
        return self.sensors.encode(self.mav, mid, fresh)

    def emit_due(self, t: float | None = None) -> None:
        """Send the sensor messages due at the plant's current time (``t``, when the caller
        has it at hand)."""
        due = self.schedule.due(self.plant.t_s if t is None else t)
        if not due:
            return
        msgs: list[Any] | None = None
        for mid in due:
            msg = self.sensors.encode(self.mav, mid, True)
            self.emit(msg)
            if mid in (MSG_ATTITUDE_QUATERNION, MSG_HIGHRES_IMU):
                if msgs is None:
                    msgs = []
                msgs.append(msg)
                if mid == MSG_ATTITUDE_QUATERNION:
                    self.att_ms_sent = msg.time_boot_ms
        if msgs is not None:
            self.step_msgs = msgs

    def wall_tasks(self, now: float) -> tuple[float, bool]:
        """HEARTBEAT and SYS_STATUS due on the wall clock ``now``: (the wall time of the next,
        whether a HEARTBEAT went out)."""
        beat = False
        for mid in self.wall.due(now):
            self.emit(self.encode(mid, fresh=False))
            beat = beat or mid == MSG_HEARTBEAT
        return min(now + 1.0, self.wall.next_due(now + 1.0)), beat

    # ---- stepping ----

    def step(self) -> None:
        """One plant step, the failsafe, then what is due."""
        plant = self.plant
        plant.step()
        if self.after_step is not None:
            self.after_step()
        t = plant.t_s
        self.check_offboard(t)
        sched = self.schedule
        if t + sched.eps >= sched.soonest:  # else nothing is due (most steps): no call
            self.emit_due(t)

    def awaiting_answer(self) -> bool:
        """Lockstep: the last attitude sample is not yet answered."""
        return self.answered_ms != self.att_ms_sent

    def attitude_streaming(self) -> bool:
        return self.schedule.streams[MSG_ATTITUDE_QUATERNION].interval_s is not None
