"""The six emulated linear encoders: one TPDO each per SYNC, with the drop, freeze and alarm faults."""

from __future__ import annotations

from dataclasses import dataclass

import canopen

from drivers import can_protocol as cp
from sim_backend.plant import Plant

Frame = tuple[int, bytes]


@dataclass
class SimEncoder:
    """One encoder: its node, TPDO id, measurement counter, last frame and injected faults."""

    leg: int
    node: canopen.LocalNode
    tpdo_id: int
    counter: int = 0
    last_frame: Frame | None = None
    dropped: bool = False
    frozen: bool = False
    alarm: bool = False

    def on_sync(self, plant: Plant) -> Frame | None:
        """The TPDO1 this encoder sends on a SYNC (None when it is dropped or not OPERATIONAL)."""
        if self.dropped or self.node.nmt.state != "OPERATIONAL":
            return None
        if self.frozen and self.last_frame is not None:
            return self.last_frame
        self.counter = (self.counter + 1) & cp.ENC_COUNTER_MASK
        value = plant.encoder_reading(self.leg)
        lo, hi = plant.stroke[self.leg]
        status = self.counter | (cp.ENC_ALARM if self.alarm else 0)
        if not lo - 1.0 <= value <= hi + 1.0:
            status |= cp.ENC_OUT_OF_RANGE
        self.last_frame = (self.tpdo_id, cp.encode_encoder_tpdo(value, status))
        return self.last_frame

    def reboot(self) -> None:
        """NMT reset: counter and last frame forgotten."""
        self.counter, self.last_frame = 0, None
