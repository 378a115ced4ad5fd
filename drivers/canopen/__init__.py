"""The CANopen leg network: NMT, SDO (canopen's client), PDO layouts from EDS files, the rig file, start-up
checks, node health, the CiA 406 encoder bank and the drive bank. Takes the bus it is given.

The codec modules `drivers.canopen.protocol` (COB-IDs, frame codecs), `drivers.canopen.pdo_layout` (layouts from
an EDS) and `drivers.canopen.rig` (the rig file) are public as modules: the sim backend speaks the same
protocol with them and never uses the driver classes.
"""

from drivers.canopen.bus_load import (
    DEFAULT_BUDGET_PCT,
    BusBudgetError,
    BusLoad,
    FrameRate,
    check_budget,
    describe_loads,
    rig_bus_loads,
)
from drivers.canopen.legs import LegNetwork, LegReadings, NetworkHealth, NodeHealth
from drivers.canopen.pdo_layout import DeviceFileError
from drivers.canopen.rig import Rig, RigFileError, load_rig
from drivers.canopen.startup import StartupCheckError

__all__ = [
    "DEFAULT_BUDGET_PCT",
    "BusBudgetError",
    "BusLoad",
    "DeviceFileError",
    "FrameRate",
    "LegNetwork",
    "LegReadings",
    "NetworkHealth",
    "NodeHealth",
    "Rig",
    "RigFileError",
    "StartupCheckError",
    "check_budget",
    "describe_loads",
    "load_rig",
    "rig_bus_loads",
]
