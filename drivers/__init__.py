"""Hardware protocols only: the CANopen leg network (encoders, servo drives) and the CMM serial line.

Imports nothing else of the project. Frame codecs and constants live in `drivers.canopen.protocol` and
`drivers.cmm.serial_protocol` (shared with the sim backend); the driver classes are `LegNetwork` and `CMM`.
"""

from drivers.canopen.legs import LegNetwork, LegReadings, NetworkHealth, NodeHealth
from drivers.canopen.pdo_layout import DeviceFileError
from drivers.canopen.rig import Rig, RigFileError, load_rig
from drivers.canopen.startup import StartupCheckError
from drivers.cmm.serial_cmm import CMM, CMMMeasurement
from drivers.errors import (
    BusError,
    CMMError,
    CMMTimeout,
    ConfigMismatch,
    DriverError,
    HeartbeatLost,
    NodeFault,
    NodeStateError,
    ProtocolError,
    StaleReadingError,
)

__all__ = [
    "CMM", "BusError", "CMMError", "CMMMeasurement", "CMMTimeout", "ConfigMismatch", "DeviceFileError", "DriverError",
    "HeartbeatLost", "LegNetwork", "LegReadings", "NetworkHealth", "NodeFault", "NodeHealth", "NodeStateError",
    "ProtocolError", "Rig", "RigFileError", "StaleReadingError", "StartupCheckError", "load_rig",
]
