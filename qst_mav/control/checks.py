"""The input contract of the attitude laws, in one place: ``update``'s inputs and the
constructors' gain vectors."""

from __future__ import annotations

import math
from collections.abc import Sequence

from qst_mav.quat import Vec3


def check_update_inputs(omega_rad_s: Vec3, dt_s: float) -> None:
    """Raise ValueError for a step that is not positive and finite or a rate with a NaN or
    infinite component (the pipeline turns the error into a zero command)."""
    if not dt_s > 0.0 or dt_s == math.inf:
        raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
    if not all(math.isfinite(x) for x in omega_rad_s):
        raise ValueError(f"omega_rad_s {omega_rad_s!r} has a NaN or infinite component")


def vec3(v: Sequence[float], name: str, positive: bool = False) -> Vec3:
    """A gain or limit vector as 3 floats; ValueError naming ``name`` unless finite (``+inf``
    allowed when ``positive``, for "no limit") and, with ``positive``, all > 0."""
    t = tuple(float(x) for x in v)
    if len(t) != 3 or not all(math.isfinite(x) or (x == math.inf and positive) for x in t):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    if positive and not all(x > 0.0 for x in t):
        raise ValueError(f"{name} must be positive, got {v!r}")
    return (t[0], t[1], t[2])
