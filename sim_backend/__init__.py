"""The stand-in hardware: the plant with its hidden true geometry, CANopen devices built from their EDS, the CMM
on a pseudo-terminal or as an I++ DME server on a loopback TCP port, and the transports they are served on.
"""

from sim_backend.bus_timing import describe as describe_wire
from sim_backend.ipp_machine import ProbeConfig
from sim_backend.ipp_server import IppServer
from sim_backend.plant import PlantConfig
from sim_backend.simulator import CMM_KINDS, TRANSPORTS, SimConfig, SimError, Simulator, control_call

__all__ = [
    "CMM_KINDS",
    "TRANSPORTS",
    "IppServer",
    "PlantConfig",
    "ProbeConfig",
    "SimConfig",
    "SimError",
    "Simulator",
    "control_call",
    "describe_wire",
]
