"""The MAVLink parameter protocol (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET, each
answered with PARAM_VALUE), so that a ground station (QGroundControl, MAVProxy) finishes
connecting and a test can change a running vehicle.

Every parameter is REAL32 in SI units and a live setting. A PARAM_SET with an unknown name is
ignored (as PX4 does); a known name with a value that is not finite or out of range is answered
with the unchanged value, so the sender sees that it did not take.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink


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


def param_name(raw: Any) -> str:
    """A param_id field as text (pymavlink gives bytes or str, NUL-padded)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


class ParamServer:
    """Answers the parameter protocol for one vehicle: PARAM_VALUEs built with ``mav`` go to
    ``send``."""

    def __init__(
        self, params: list[Param], mav: mavlink.MAVLink, send: Callable[[Any], None]
    ) -> None:
        self.params = params
        self.by_name = {p.name: i for i, p in enumerate(params)}
        self.mav = mav
        self._send = send
        self.sets_applied = 0
        self.sets_refused = 0

    def _value(self, i: int) -> None:
        p = self.params[i]
        self._send(
            self.mav.param_value_encode(
                p.name.encode("ascii"),
                float(p.get()),
                mavlink.MAV_PARAM_TYPE_REAL32,
                len(self.params),
                i,
            )
        )

    def handle(self, m: Any) -> bool:
        """Answer ``m`` if it is a parameter message; False otherwise."""
        mid = m.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for i in range(len(self.params)):
                self._value(i)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            idx: int | None = int(m.param_index)
            if idx is not None and idx < 0:
                idx = self.by_name.get(param_name(m.param_id))
            if idx is not None and 0 <= idx < len(self.params):
                self._value(idx)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_SET:
            j = self.by_name.get(param_name(m.param_id))
            if j is not None:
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
