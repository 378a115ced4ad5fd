"""The six emulated encoders, in the layout of their device file: on SYNC or asynchronous with an event timer.

Each encoder sends the TPDO its node holds now: `configure()` (at NMT start) rebuilds its codec from the
node's communication and mapping objects as the host left them over SDO (transmission type 0x1800+n:2, event
timer :5, mapping 0x1A00+n), so a host that writes a mapping gets that mapping. Faults: drop (no TPDO), freeze
(repeat the last TPDO), alarm (alarm bit where a status byte is mapped; the EMCY is sent by `LegNodes`).
"""

from __future__ import annotations

from dataclasses import dataclass

import canopen

from drivers.canopen import protocol as cp
from drivers.canopen.pdo_layout import (
    ASYNC_TYPES,
    DeviceFile,
    DeviceFileError,
    EncoderCodec,
    build_tpdo,
    encoder_codec,
)
from sim_backend.plant import Plant

Frame = tuple[int, bytes]


@dataclass
class SimEncoder:
    """One encoder: its node, codec (layout), measurement counter, last frame, timer and injected faults."""

    leg: int
    node: canopen.LocalNode
    device: DeviceFile  # the sim's own parse of the device file (the node's object dictionary)
    codec: EncoderCodec
    counter: int = 0
    last_frame: Frame | None = None
    dropped: bool = False
    frozen: bool = False
    alarm: bool = False
    asynchronous: bool = False
    period_ns: int = 0
    next_ns: int = 0

    def __post_init__(self) -> None:
        self.default_codec = self.codec
        position = self.codec.tpdo.values()[self.codec.position]  # the slot counts values, not dummy entries
        self.position_object = position.index, position.subindex
        self.configure()

    @property
    def tpdo_id(self) -> int:
        """COB-ID of the TPDO it sends."""
        return self.codec.tpdo.cob_id

    def _value(self, index: int, subindex: int) -> int:
        return int.from_bytes(self.node.get_data(index, subindex), "little")

    def configure(self) -> None:
        """Take the TPDO as the node's objects say now (after the host's SDO writes); unusable -> the default."""
        base = self.default_codec
        n = base.tpdo.number - 1
        try:
            count = self._value(0x1A00 + n, 0)
            entries = tuple(self._value(0x1A00 + n, k) for k in range(1, count + 1))
            has_timer = self.device.value(0x1800 + n, 5) is not None
            tpdo = build_tpdo(self.device.od, self.device.path, base.tpdo.number, base.tpdo.cob_id,
                              self._value(0x1800 + n, 2), self._value(0x1800 + n, 5) if has_timer else 0, entries)
            self.codec = encoder_codec(self.device, self.position_object, base.mm_per_count, tpdo=tpdo,
                                       mm_s_per_count=base.mm_s_per_count or None)
        except (DeviceFileError, canopen.sdo.SdoAbortedError, KeyError):
            self.codec = base
        tpdo = self.codec.tpdo
        self.asynchronous = tpdo.transmission_type in ASYNC_TYPES and tpdo.event_timer_ms > 0
        self.period_ns = tpdo.event_timer_ms * 1_000_000

    def _frame(self, plant: Plant) -> Frame | None:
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
        self.last_frame = (self.tpdo_id, self.codec.encode(value, status, plant.velocity[self.leg]))
        return self.last_frame

    def on_sync(self, plant: Plant) -> Frame | None:
        """The TPDO this encoder sends on a SYNC (None when asynchronous, dropped or not OPERATIONAL)."""
        return None if self.asynchronous else self._frame(plant)

    def on_timer(self, plant: Plant, now_ns: int) -> Frame | None:
        """The TPDO an asynchronous encoder sends at `now_ns` when its event timer ran out (one per call)."""
        if not self.asynchronous or now_ns < self.next_ns:
            return None
        self.next_ns = max(self.next_ns + self.period_ns, now_ns - self.period_ns)
        return self._frame(plant)

    def counts(self, plant: Plant) -> int:
        """The position as the device's counts now (SDO upload of the position object)."""
        return round(plant.encoder_reading(self.leg) * self.codec.counts_per_mm)

    def reboot(self) -> None:
        """NMT reset: counter and last frame forgotten, communication objects back to the device file's."""
        self.counter, self.last_frame = 0, None
        n = self.default_codec.tpdo.number - 1
        for index in (0x1800 + n, 0x1A00 + n):
            self.node.data_store.pop(index, None)
        self.configure()

