"""The SITL's parameters over the MAVLink parameter protocol (PARAM_REQUEST_LIST,
PARAM_REQUEST_READ, PARAM_SET, each answered with PARAM_VALUE), so that a ground station
(QGroundControl, MAVProxy) finishes connecting, and a test can change the plant while it flies.

A small set, every one a live setting of the running vehicle (REAL32, SI units):

============== ======================================================= ================
name           what                                                    range
============== ======================================================= ================
COM_OF_LOSS_T  offboard loss: zero torque after this long without a     (0, 60] s
               command (PX4's name; ``failsafe.offboard_loss_timeout_s``)
QST_DIST_X/Y/Z constant disturbance torque about body x, y, z           [-10, 10] N m
               (``disturbance.constant_nm``)
QST_ATT_NOISE  attitude measurement noise per axis                      [0, 0.1] rad
               (``sensors.attitude_noise_rad``)
============== ======================================================= ================

A PARAM_SET with an unknown name is ignored (as PX4 does); a known name with a value that is
not finite or out of range is answered with the unchanged value, so the sender sees that it
did not take.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from qst_mav.sitl.plant import Plant


@dataclass(frozen=True, slots=True)
class Param:
    name: str
    lo: float
    hi: float
    get: Callable[[], float]
    set: Callable[[float], None]
    lo_open: bool = False

    def accepts(self, v: float) -> bool:
        if not (math.isfinite(v) and v <= self.hi):
            return False
        return v > self.lo if self.lo_open else v >= self.lo


def _axis(plant: Plant, i: int, name: str) -> Param:
    """QST_DIST_X/Y/Z: one component of the plant's constant disturbance torque."""

    def set_(v: float) -> None:
        d = list(plant._d_const)
        d[i] = v
        plant._d_const = (d[0], d[1], d[2])

    return Param(name, -10.0, 10.0, lambda: plant._d_const[i], set_)


def vehicle_params(vehicle: Any) -> list[Param]:
    """The parameter table of a :class:`qst_mav.sitl.vehicle.Vehicle` (see the module docstring)."""
    plant: Plant = vehicle.plant

    def set_loss(v: float) -> None:
        vehicle._offboard_timeout_s = v

    def set_noise(v: float) -> None:
        plant._att_sigma = v

    out = [
        Param(
            "COM_OF_LOSS_T",
            0.0,
            60.0,
            lambda: vehicle._offboard_timeout_s,
            set_loss,
            lo_open=True,
        )
    ]
    out += [_axis(plant, i, f"QST_DIST_{a}") for i, a in enumerate("XYZ")]
    out.append(Param("QST_ATT_NOISE", 0.0, 0.1, lambda: plant._att_sigma, set_noise))
    return out


class ParamServer:
    """Answers the parameter protocol for one vehicle, sending through ``mav``."""

    def __init__(self, params: list[Param], mav: mavlink.MAVLink) -> None:
        self.params = params
        self.by_name = {p.name: i for i, p in enumerate(params)}
        self.mav = mav
        self.sets_applied = 0
        self.sets_refused = 0

    def _value(self, i: int) -> None:
        p = self.params[i]
        self.mav.send(
            self.mav.param_value_encode(
                p.name.encode("ascii"),
                float(p.get()),
                mavlink.MAV_PARAM_TYPE_REAL32,
                len(self.params),
                i,
            )
        )

    @staticmethod
    def _name(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def handle(self, m: Any) -> bool:
        """Answer ``m`` if it is a parameter message; False otherwise."""
        mid = m.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for i in range(len(self.params)):
                self._value(i)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            idx: int | None = int(m.param_index)
            if idx is not None and idx < 0:
                idx = self.by_name.get(self._name(m.param_id))
            if idx is not None and 0 <= idx < len(self.params):
                self._value(idx)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_SET:
            j = self.by_name.get(self._name(m.param_id))
            if j is None:
                return True
            self._set(j, float(m.param_value))
        else:
            return False
        return True

    def _set(self, i: int, v: float) -> None:
        p = self.params[i]
        if p.accepts(v):
            p.set(v)
            self.sets_applied += 1
        else:
            self.sets_refused += 1
        self._value(i)
