"""The record of one experiment run: one row per control cycle.

Both transports produce the same :class:`Trace`: the in-process runner fills it as it goes,
the MAVLink runner builds it from the daemon's ``cycles.csv`` and the SITL's ground-truth log
(joined on simulated time). Everything the metrics and figures need is here, so they never
care which transport ran.

Attitude ``q`` and rates ``omega_rad_s`` are the plant's ground truth at the instant the
cycle's attitude sample was taken (not the estimate): the experiments judge the vehicle, not
what the controller believed. ``tau_nm`` is the torque the controller commanded (after its
saturation), the chattering measure; ``tau_applied_nm`` is what the actuators really produced.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from qst_mav.errors import QstMavError
from qst_mav.types import FloatArray

BoolArray = npt.NDArray[np.bool_]

_GROUPS: dict[str, tuple[str, ...]] = {
    "t_s": ("t_s",),
    "q": ("q_w", "q_x", "q_y", "q_z"),
    "q_d": ("qd_w", "qd_x", "qd_y", "qd_z"),
    "omega_rad_s": ("omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s"),
    "omega_d_rad_s": ("omegad_x_rad_s", "omegad_y_rad_s", "omegad_z_rad_s"),
    "tau_nm": ("tau_x_nm", "tau_y_nm", "tau_z_nm"),
    "s": ("s_x", "s_y", "s_z"),
    "saturated": ("sat_x", "sat_y", "sat_z"),
    "tau_applied_nm": ("tau_applied_x_nm", "tau_applied_y_nm", "tau_applied_z_nm"),
    "voltages_v": ("v_front_v", "v_back_v", "v_left_v", "v_right_v"),
    "d_nm": ("d_x_nm", "d_y_nm", "d_z_nm"),
}
_OPTIONAL = ("tau_applied_nm", "voltages_v", "d_nm")


def saturated_axes(mask: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """(n, 3) per-axis saturation from the pipeline's bit mask (bit 0 roll, 1 pitch, 2 yaw)."""
    return np.stack([(mask & b) != 0 for b in (1, 2, 4)], axis=1)


def has_voltages(actuators_kind: str) -> bool:
    """Whether a plant of this actuator kind reports motor voltages (the ideal one has none)."""
    return actuators_kind in ("quanser", "rotor")


class TraceError(QstMavError, ValueError):
    """A trace that cannot be used (wrong shapes, a missing column)."""


@dataclass(frozen=True)
class Trace:
    """Arrays over N control cycles; optional groups are None when the run did not have them
    (voltages exist only for the Quanser actuators)."""

    t_s: FloatArray  # (N,) simulated time of the cycle's attitude sample
    q: FloatArray  # (N, 4) true attitude, w x y z
    q_d: FloatArray  # (N, 4) reference attitude
    omega_rad_s: FloatArray  # (N, 3) true body rates
    omega_d_rad_s: FloatArray  # (N, 3) reference body rates
    tau_nm: FloatArray  # (N, 3) commanded torque (after the controller's saturation)
    s: FloatArray  # (N, 3) sliding variable (eq 17)
    saturated: BoolArray  # (N, 3) per-axis saturation flags
    tau_applied_nm: FloatArray | None = None  # (N, 3) torque the actuators made
    voltages_v: FloatArray | None = None  # (N, 4) motor voltages front, back, left, right
    d_nm: FloatArray | None = None  # (N, 3) external disturbance torque

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for name, cols in _GROUPS.items():
            v = getattr(self, name)
            if v is None:
                if name in _OPTIONAL:
                    continue
                raise TraceError(f"trace field {name} is missing")
            want = (n,) if name == "t_s" else (n, len(cols))
            if v.shape != want:
                raise TraceError(f"trace field {name} has shape {v.shape}, expected {want}")
        if n and np.any(np.diff(self.t_s) <= 0.0):
            raise TraceError("trace times are not strictly increasing")

    def __len__(self) -> int:
        return len(self.t_s)

    def window(self, t0_s: float, t1_s: float) -> Trace:
        """The rows with ``t0_s <= t < t1_s``."""
        m = (self.t_s >= t0_s) & (self.t_s < t1_s)
        kw: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = None if v is None else v[m]
        return Trace(**kw)


def write_csv(trace: Trace, path: str | Path) -> None:
    """Write the trace as CSV with units in the column names (absent groups left out)."""
    names: list[str] = []
    blocks: list[npt.NDArray[np.float64]] = []
    for name, cols in _GROUPS.items():
        v = getattr(trace, name)
        if v is None:
            continue
        names.extend(cols)
        blocks.append(np.asarray(v, dtype=np.float64).reshape(len(trace), -1))
    data = np.hstack(blocks) if blocks else np.empty((0, 0))
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in data:
            w.writerow([repr(float(x)) for x in row])


def read_csv(path: str | Path) -> Trace:
    """Read a trace written by :func:`write_csv`."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise TraceError(f"{path}: empty trace file")
    header = rows[0]
    data = np.array([[float(x) for x in r] for r in rows[1:]], dtype=np.float64)
    data = data.reshape(len(rows) - 1, len(header))
    col = {c: i for i, c in enumerate(header)}
    kw: dict[str, Any] = {}
    for name, cols in _GROUPS.items():
        if not all(c in col for c in cols):
            if name in _OPTIONAL:
                kw[name] = None
                continue
            missing = next(c for c in cols if c not in col)
            raise TraceError(f"{path}: column {missing!r} is missing")
        block = data[:, [col[c] for c in cols]]
        if name == "t_s":
            kw[name] = block[:, 0]
        elif name == "saturated":
            kw[name] = block != 0.0
        else:
            kw[name] = block
    return Trace(**kw)
