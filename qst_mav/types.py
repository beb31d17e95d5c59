"""Types shared by every layer, defined once (see :mod:`qst_mav.quat` for the conventions)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Quat = tuple[float, float, float, float]
"""A unit quaternion ``(w, x, y, z)``, Hamilton, scalar first, body FRD -> NED."""

Vec3 = tuple[float, float, float]
"""A 3-vector of plain floats (body axes unless the name says otherwise)."""

Mat3 = tuple[Vec3, Vec3, Vec3]
"""A 3x3 matrix as rows of plain floats."""

Volts4 = tuple[float, float, float, float]
"""The four Quanser rotors' values in the order front, back, left, right."""

FloatArray = npt.NDArray[np.float64]
"""A float64 numpy array (batched data, logs)."""
