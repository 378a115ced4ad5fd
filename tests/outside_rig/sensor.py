"""A CiA 406 multi-turn rotary encoder of the outside rig on a lead screw: the position 0x6004 in the device's own
unit, 0x6001 measuring units per revolution (read when sampled, so a master that writes it changes the unit),
within the total measuring range 0x6002 (the count wraps past it, as a multi-turn encoder's does). The position
is sampled when its TPDO goes out: on the SYNC for the synchronous transmission types."""

from __future__ import annotations

from pathlib import Path

import canopen

from tests.outside_rig.device import Device
from tests.outside_rig.plant import Plant

LEAD_MM = 1.6384  # mm of leg travel per revolution of the encoder's shaft


class RotaryEncoder(Device):
    """One leg's encoder on `plant` (leg 0-based)."""

    def __init__(self, network: canopen.Network, node_id: int, eds: Path, plant: Plant, leg: int) -> None:
        super().__init__(network, node_id, eds)
        if 0x6004 not in self.node.object_dictionary:
            raise ValueError(f"{eds}: no position value 0x6004; the outside rig's encoders are rotary CiA 406 ones")
        self.plant, self.leg = plant, leg
        self.live[0x6004, 0] = self._position

    def _position(self) -> int:
        per_revolution = int(self.value(0x6001))
        total = int(self.value(0x6002))
        counts = round(float(self.plant.readings()[self.leg]) / LEAD_MM * per_revolution)
        if 0 < total < 0xFFFFFFFF:
            counts %= total
        return counts & 0xFFFFFFFF
