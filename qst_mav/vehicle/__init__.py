"""One MAVLink vehicle without I/O, shared by the SITL, the rig bridge and the in-process
transport.

Fed parsed messages (or bytes) and the vehicle time, it answers through a ``send(msg,
droppable)`` callable; no socket, serial port, thread or wall clock in here, so every vehicle
speaks the same protocol and the in-process transport runs the SITL's exact computation.

* :mod:`.protocol`: ids, modes (PX4's custom-mode encoding) and severities;
* :mod:`.counters`: what a vehicle refused or noticed;
* :mod:`.params`: the MAVLink parameter protocol;
* :mod:`.offboard`: modes with meaning, offboard loss (zero torque, then disarm);
* :mod:`.streams`: message intervals and the vehicle-time stream schedule;
* :mod:`.commands`: COMMAND_LONG / COMMAND_INT, each answered with a COMMAND_ACK;
* :mod:`.core`: :class:`VehicleCore`, the state machine the vehicles extend;
* :mod:`.plant_vehicle`: the simulated vehicle (a plant behind the core), the SITL's and the
  in-process transport's.
"""

from qst_mav.vehicle.core import VehicleCore
from qst_mav.vehicle.counters import Counters
from qst_mav.vehicle.protocol import COMPONENT_ID, MODE_MANUAL, MODE_OFFBOARD, SYSTEM_ID

__all__ = ["COMPONENT_ID", "MODE_MANUAL", "MODE_OFFBOARD", "SYSTEM_ID", "Counters", "VehicleCore"]
