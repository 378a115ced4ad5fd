"""Coordinate measuring machines: the serial CMM (a line protocol with CRC). Knows nothing of CANopen.

`drivers.cmm.serial_protocol` (the line codec) is public as a module: the simulated CMM speaks it too.
"""

from drivers.cmm.serial_cmm import CMM, CMMMeasurement

__all__ = [
    "CMM", "CMMMeasurement",
]
