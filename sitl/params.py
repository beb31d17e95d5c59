"""The SITL plant's own parameters, served by the vehicle core's parameter protocol
(:mod:`qst_mav.vehicle.params`), so that a ground station finishes connecting and a test can
change the plant while it flies. Every one is a live setting (REAL32, SI units):

============== ======================================================= ================
name           what                                                    range
============== ======================================================= ================
COM_OF_LOSS_T  offboard loss: zero torque after this long without a     (0, 60] s
               command (PX4's name; ``failsafe.offboard_loss_timeout_s``)
QST_DIST_X/Y/Z constant disturbance torque about body x, y, z           [-10, 10] N m
               (``disturbance.constant_nm``)
QST_ATT_NOISE  attitude measurement noise per axis                      [0, 0.1] rad
               (``sensors.attitude_noise_rad``)
QST_OBL_DISARM offboard lost this long (after COM_OF_LOSS_T) -> disarm  [0, 600] s
               (0 = never; default 2 s; :mod:`qst_mav.vehicle.offboard`)
============== ======================================================= ================

COM_OF_LOSS_T and QST_OBL_DISARM belong to every vehicle (:class:`qst_mav.vehicle.core.
VehicleCore`); the middle three to the plant (:func:`plant_params`).
"""

from __future__ import annotations

from qst_mav.sitl.plant import Plant
from qst_mav.vehicle.params import Param, ParamServer

__all__ = ["Param", "ParamServer", "plant_params"]


def _axis(plant: Plant, i: int, name: str) -> Param:
    """QST_DIST_X/Y/Z: one component of the plant's constant disturbance torque."""

    def set_(v: float) -> None:
        d = list(plant._d_const)
        d[i] = v
        plant._d_const = (d[0], d[1], d[2])

    return Param(name, -10.0, 10.0, lambda: plant._d_const[i], set_)


def plant_params(plant: Plant) -> list[Param]:
    """QST_DIST_X/Y/Z and QST_ATT_NOISE (see the module docstring)."""

    def set_noise(v: float) -> None:
        plant._att_sigma = v

    out = [_axis(plant, i, f"QST_DIST_{a}") for i, a in enumerate("XYZ")]
    out.append(Param("QST_ATT_NOISE", 0.0, 0.1, lambda: plant._att_sigma, set_noise))
    return out
