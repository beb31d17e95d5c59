"""The simulated vehicle's messages, built from the plant's sensors and state.

Samples are drawn at most once per plant step (cached by step number): ATTITUDE_QUATERNION's
rate fields and HIGHRES_IMU share the step's gyro draw, ATTITUDE shares its attitude draw.
"""

from __future__ import annotations

import math
from typing import Any

from qst_mav import quat
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.vehicle.counters import Counters
from qst_mav.vehicle.protocol import (
    MSG_ACTUATOR_CONTROL_TARGET,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_HIGHRES_IMU,
    MSG_SIM_STATE,
    u16,
)

GYRO_FIELDS = 8 | 16 | 32
_NAN3 = (math.nan, math.nan, math.nan)
# MAV_SYS_STATUS_SENSOR bits this vehicle reports.
_SENSOR_GYRO = 1
_SENSOR_ATTITUDE = 1 << 11  # attitude stabilization (the offboard torque path)


class PlantMessages:
    """Encodes the plant's messages (``plant`` as in :class:`.plant_vehicle.Plant`)."""

    def __init__(self, plant: Any, gyro: bool) -> None:
        self.plant = plant
        self.gyro = gyro
        self._att: AttitudeSample | None = None
        self._att_k = -1
        self._gyro: GyroSample | None = None
        self._gyro_k = -1

    def attitude(self, fresh: bool) -> AttitudeSample:
        k = self.plant.steps
        if self._att is None or (fresh and self._att_k != k):
            self._att = self.plant.measure_attitude()
            self._att_k = k
        return self._att

    def rates(self, fresh: bool) -> tuple[float, float, float]:
        if not self.gyro:
            return _NAN3
        k = self.plant.steps
        if self._gyro is None or (fresh and self._gyro_k != k):
            self._gyro = self.plant.measure_gyro()
            self._gyro_k = k
        return self._gyro.omega_rad_s

    def encode(self, mav: Any, mid: int, fresh: bool) -> Any:
        if mid in (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE):
            att = self.attitude(fresh)
            w = self.rates(fresh)
            ms = round(att.t_s * 1000.0)
            q = att.q
            if mid == MSG_ATTITUDE_QUATERNION:
                return mav.attitude_quaternion_encode(ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])
            r, p, y = quat.to_euler(q)
            return mav.attitude_encode(ms, r, p, y, w[0], w[1], w[2])
        if mid == MSG_HIGHRES_IMU:
            w = self.rates(fresh)
            assert self._gyro is not None
            nan = math.nan
            return mav.highres_imu_encode(
                round(self._gyro.t_s * 1e6), nan, nan, nan, w[0], w[1], w[2], nan, nan, nan,
                nan, nan, nan, nan, GYRO_FIELDS,
            )  # fmt: skip
        if mid == MSG_ACTUATOR_CONTROL_TARGET:
            lim = self.plant.authority_nm
            tau = self.plant.commanded_torque_nm
            c = [tau[0] / lim[0], tau[1] / lim[1], tau[2] / lim[2], 0.0, 0.0, 0.0, 0.0, 0.0]
            return mav.actuator_control_target_encode(round(self.plant.t_s * 1e6), 0, c)
        if mid == MSG_SIM_STATE:
            return self.sim_state(mav)
        raise KeyError(mid)

    def sim_state(self, mav: Any) -> Any:
        """The plant's true attitude and body rates (no noise, no draw)."""
        q = self.plant.q
        w = self.plant.omega_rad_s
        r, p, y = quat.to_euler(q)
        return mav.sim_state_encode(
            q[0], q[1], q[2], q[3], r, p, y, 0.0, 0.0, 0.0, w[0], w[1], w[2],
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        )  # fmt: skip

    def sys_status(self, mav: Any, cnt: Counters, offboard_lost: bool) -> Any:
        """``errors_comm`` = bad + truncated packets, ``errors_count1`` = rejected controls,
        ``errors_count2`` = wrong target, ``errors_count3`` = unsigned or badly signed,
        ``errors_count4`` = lockstep mismatches."""
        sensors = _SENSOR_ATTITUDE | (_SENSOR_GYRO if self.gyro else 0)
        health = sensors if not offboard_lost else sensors & ~_SENSOR_ATTITUDE
        bad = cnt.bad_packets + cnt.truncated_packets
        total = bad + cnt.packets
        drop = round(10000 * bad / total) if total else 0
        return mav.sys_status_encode(
            sensors, sensors, health, 0, 65535, -1, -1, u16(drop), u16(bad),
            u16(cnt.rejected_controls), u16(cnt.wrong_target),
            u16(cnt.unsigned_rejected), u16(cnt.lockstep_mismatch),
        )  # fmt: skip
