"""The rig interface the bridge drives, and the factory for its backends.

A rig does four things: read the three encoder counts with the time of the read, write the four
motor voltages, enable and disable the amplifiers. Everything else (what the counts mean, limits,
watchdogs, arming) is the bridge's job, so it is the same for every backend. Backends are
imported only when chosen: the ``quanser`` backend needs Quanser's HIL SDK, which most machines
do not have.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from qst_mav.config import Config
from qst_mav.errors import QstMavError
from qst_mav.types import Volts4

Counts3 = tuple[int, int, int]  # yaw, pitch, roll
Clock = Callable[[], float]

SAFE_VOLTAGES: Volts4 = (0.0, 0.0, 0.0, 0.0)
RIG_KINDS = ("quanser", "sim")


class RigError(QstMavError, RuntimeError):
    """A rig that cannot be opened or used; the message says what to do."""


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """Encoder counts (yaw, pitch, roll) and the bridge-clock time of the read (s)."""

    t_s: float
    counts: Counts3


class Rig(Protocol):
    """The four operations of a rig backend."""

    name: str

    def read_encoders(self) -> EncoderReading:
        """Read the three encoders now."""
        ...

    def write_voltages(self, v: Volts4) -> None:
        """Set the four motor voltages (front, back, left, right), already limited."""
        ...

    def enable(self) -> None:
        """Enable the amplifiers (outputs stay at whatever was last written: 0 V at start)."""
        ...

    def disable(self) -> None:
        """Outputs to 0 V and amplifiers off."""
        ...

    def close(self) -> None:
        """Leave the hardware safe and release it; idempotent."""
        ...


def open_rig(kind: str, cfg: Config, clock: Clock, **options: object) -> Rig:
    """Build the backend ``kind`` (one of :data:`RIG_KINDS`); its module is imported here."""
    if kind == "quanser":
        from qst_mav.bridge.quanser_rig import QuanserRig

        return QuanserRig.open(cfg, clock)
    if kind == "sim":
        from qst_mav.bridge.sim_rig import SimRig

        return SimRig.from_config(cfg, clock, **options)  # type: ignore[arg-type]
    raise RigError(f"unknown rig {kind!r}: expected one of {', '.join(RIG_KINDS)}")
