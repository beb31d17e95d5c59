"""Modes with meaning and the offboard failsafe, on vehicle time (pure: the caller passes t).

* MANUAL (the mode at boot): no pilot behind this vehicle, so no torque of its own.
* OFFBOARD: the companion's setpoints drive the motors. As in PX4, it is entered only while
  setpoints stream (PX4: at more than 2 Hz; here one well-formed setpoint within the last
  :data:`STREAM_WINDOW_S`, or ``loss_s`` if longer, counted even when lockstep or its age keeps
  it from the motors); a request without them waits :data:`REQUEST_WAIT_S` for one (a client
  may send the request right behind its first setpoint), then is refused (MAV_RESULT_DENIED).
  With ``auto_offboard`` (the default, so that a companion that never sets a mode, such as
  ``qst-mav run``, still flies) the first setpoint applied while armed enters OFFBOARD by
  itself; without it setpoints move the motors only in OFFBOARD.
* Offboard loss: armed and no valid setpoint for ``loss_s`` (COM_OF_LOSS_T) -> zero torque and
  back to MANUAL; lost for a further ``disarm_s`` (QST_OBL_DISARM; 0 = never) -> disarm, as
  PX4's failsafe does, once setpoints had flown since arming (a vehicle armed before its
  companion started waits for it).
"""

from __future__ import annotations

from qst_mav.vehicle.protocol import MODE_MANUAL, MODE_NAMES, MODE_OFFBOARD

REQUEST_WAIT_S = 0.25  # an OFFBOARD request waits this long for a first setpoint
STREAM_WINDOW_S = 0.5  # "streaming": PX4 asks for setpoints at more than 2 Hz
DEFAULT_DISARM_S = 2.0  # QST_OBL_DISARM: over the daemon's stale coast (0.5 s), under 5 s
MAX_DISARM_S = 600.0

LOST = "lost"
DISARM = "disarm"


class Offboard:
    """The mode, the last setpoint's time and the loss timers of one vehicle."""

    def __init__(
        self, loss_s: float, disarm_s: float = DEFAULT_DISARM_S, *, auto_offboard: bool = True
    ) -> None:
        self.loss_s = loss_s
        self.disarm_s = disarm_s
        self.auto_offboard = auto_offboard
        self.mode = MODE_MANUAL
        self.last_setpoint_t: float | None = None  # any well-formed setpoint, armed or not
        self.ref_t = 0.0  # the loss timer's start: arming or the last setpoint (read-only)
        self.lost = False
        self._lost_t = 0.0
        self._flown = False  # a setpoint was applied since arming

    def on_arm(self, t: float) -> None:
        self.ref_t = t
        self.lost = False
        self._flown = False

    def on_disarm(self) -> None:
        self.lost = False
        self.mode = MODE_MANUAL

    def streaming(self, t: float) -> bool:
        last = self.last_setpoint_t
        return last is not None and t - last <= max(self.loss_s, STREAM_WINDOW_S)

    def heard(self, t: float) -> None:
        """A well-formed setpoint arrived (applied or not): the companion is streaming."""
        self.last_setpoint_t = t

    def setpoint(self, t: float, armed: bool) -> tuple[bool, bool]:
        """A valid setpoint at ``t``: (apply it, offboard regained)."""
        self.last_setpoint_t = self.ref_t = t
        if not armed:
            return False, False
        if self.mode != MODE_OFFBOARD:
            if not self.auto_offboard:
                return False, False
            self.mode = MODE_OFFBOARD
        self._flown = True
        regained, self.lost = self.lost, False
        return True, regained

    def request(self, mode: int, t: float) -> str | None:
        """Switch to ``mode``; the reason it is refused, or None."""
        if mode not in MODE_NAMES:
            return f"mode {mode} unknown: MANUAL={MODE_MANUAL} OFFBOARD={MODE_OFFBOARD}"
        if mode == MODE_OFFBOARD and not self.streaming(t):
            return "offboard refused: no setpoints"
        self.mode = mode
        return None

    def check(self, t: float, armed: bool) -> str | None:
        """Once per vehicle step: :data:`LOST` or :data:`DISARM` when one is due, else None."""
        # VehicleCore.check_offboard repeats the two None cases below as its per-step fast
        # path: change them together.
        if not armed:
            return None
        if not self.lost:
            if t - self.ref_t > self.loss_s:
                self.lost, self._lost_t = True, t
                self.mode = MODE_MANUAL
                return LOST
            return None
        if self._flown and self.disarm_s > 0.0 and t - self._lost_t >= self.disarm_s:
            return DISARM
        return None
