"""The stand-in hardware: the plant with its hidden true geometry, CANopen devices built from their EDS, the CMM
on a pseudo-terminal, and the transports they are served on.
"""

from sim_backend.plant import PlantConfig
from sim_backend.simulator import TRANSPORTS, SimConfig, SimError, Simulator, control_call

__all__ = [
    "TRANSPORTS",
    "PlantConfig",
    "SimConfig",
    "SimError",
    "Simulator",
    "control_call",
]
