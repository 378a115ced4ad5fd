"""CAN transports and the network shim: a python-can bus as the frame router (`subscribe(can_id, callback)` /
`notify`), several buses (`MultiBusNetwork`: a receive thread per bus, frames routed by id), and the fast slcan interface. Knows no CANopen object: frames in, frames out.

`drivers.can.network` is public as a module: the sim backend routes its frames with the same shim.
"""

from drivers.can.bus_network import BusNetwork
from drivers.can.multi_bus import LinkHealth, MultiBusNetwork

__all__ = [
    "BusNetwork",
    "LinkHealth",
    "MultiBusNetwork",
]
