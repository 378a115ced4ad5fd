"""PDO layouts read from a device file (EDS/DCF), and the fast codecs generated from them.

Protocol-level (shared by the host and the simulator): no I/O beyond reading the file. `load_device` parses
the file with canopen (`import_od`, once, at start-up) into a `DeviceFile`: device type, identity, TPDO
communication (COB-ID, transmission type, event timer) and mapping parameters (0x1800-/0x1A00-). An
`EncoderCodec` is what the hot path uses: one precompiled `struct.Struct` over the mapped objects (sizes,
signedness, byte offsets), the slot of the position, its scale (mm per count, from 0x6005:1 or the rig file)
and, where mapped, the slots of a status byte with a measurement counter and of a speed.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import canopen

SIGNED_TYPES = {0x02: 8, 0x03: 16, 0x04: 32}  # INTEGER8/16/32
UNSIGNED_TYPES = {0x01: 8, 0x05: 8, 0x06: 16, 0x07: 32}  # BOOLEAN, UNSIGNED8/16/32
_FORMAT = {(8, True): "b", (16, True): "h", (32, True): "i", (8, False): "B", (16, False): "H", (32, False): "I"}
COB_ID_INVALID = 0x8000_0000  # bit 31 of a PDO COB-ID: the PDO does not exist
OD_STEP = 0x6005  # CiA 406 linear encoder: sub 1 position step (nm), sub 2 speed step (µm/s)
OD_DEVICE_TYPE = 0x1000
OD_IDENTITY = 0x1018
SYNC_TYPES = range(1, 241)  # transmission types sent on every n-th SYNC
ASYNC_TYPES = (254, 255)  # manufacturer- or profile-specific event (event timer 0x1800:5)


class DeviceFileError(ValueError):
    """A device file that cannot be used: names the file, the object and what to fix."""


@dataclass(frozen=True)
class MappedObject:
    """One entry of a PDO mapping: object index:subindex, size in bits, signedness, byte offset in the frame."""

    index: int
    subindex: int
    bits: int
    signed: bool
    offset: int

    @property
    def key(self) -> str:
        """"0x6004:0"."""
        return f"0x{self.index:04X}:{self.subindex}"


@dataclass(frozen=True)
class Tpdo:
    """One PDO of a device file (a TPDO, or an RPDO in `DeviceFile.rpdos`): number (1-based), COB-ID,
    transmission type, event timer ms, mapped objects."""

    number: int
    cob_id: int
    transmission_type: int
    event_timer_ms: int
    mapping: tuple[int, ...]  # the raw UNSIGNED32 entries of 0x1A00+n, sub 1..
    objects: tuple[MappedObject, ...]

    @property
    def size(self) -> int:
        """Data bytes of the frame."""
        return sum(o.bits for o in self.objects) // 8

    @property
    def synchronous(self) -> bool:
        """Sent on SYNC (types 1..240)."""
        return self.transmission_type in SYNC_TYPES

    def slot(self, index: int, subindex: int) -> int | None:
        """Position of an object among the mapped values (None if not mapped)."""
        for k, obj in enumerate(o for o in self.objects if o.index > 0x0007):
            if obj.index == index and obj.subindex == subindex:
                return k
        return None

    def values(self) -> list[MappedObject]:
        """The mapped objects that carry a value (dummy entries left out), in frame order."""
        return [o for o in self.objects if o.index > 0x0007]

    def struct_format(self) -> str:
        """Little-endian struct format of the frame (dummy entries become pad bytes)."""
        return "<" + "".join(f"{o.bits // 8}x" if o.index <= 0x0007 else _FORMAT[(o.bits, o.signed)]
                             for o in self.objects)


@dataclass(frozen=True)
class DeviceFile:
    """What the host needs of a device file: its path, device type, identity (0x1018:1..4), TPDOs, values."""

    path: Path
    device_type: int
    identity: tuple[int, ...]
    tpdos: tuple[Tpdo, ...]
    od: Any  # canopen ObjectDictionary
    rpdos: tuple[Tpdo, ...] = ()  # the receive PDOs (0x1400-/0x1600-), same shape as the TPDOs

    def value(self, index: int, subindex: int = 0) -> int | None:
        """The default value of an object (None if the file does not have it)."""
        try:
            entry = self.od[index]
            var = entry if isinstance(entry, canopen.objectdictionary.ODVariable) else entry[subindex]
        except KeyError:
            return None
        value = var.value if var.value is not None else var.default
        return None if value is None else int(value)

    def writable(self, index: int, subindex: int = 0) -> bool:
        """True if the file says the object may be written (rw, wo, rww, rwr)."""
        try:
            entry = self.od[index]
            var = entry if isinstance(entry, canopen.objectdictionary.ODVariable) else entry[subindex]
        except KeyError:
            return False
        return bool(var.writable)

    def tpdo_with(self, index: int, subindex: int) -> Tpdo:
        """The first valid TPDO that maps this object; DeviceFileError if none does."""
        for tpdo in self.tpdos:
            if tpdo.slot(index, subindex) is not None:
                return tpdo
        raise DeviceFileError(f"{self.path.name}: no TPDO maps 0x{index:04X}:{subindex}; fix the rig file's "
                              "position object or the device file's mapping (0x1A00-)")


def variable(od: Any, index: int, subindex: int) -> Any:
    """The canopen ODVariable of index:subindex (a plain variable for subindex 0); KeyError if absent."""
    entry = od[index]
    return entry if isinstance(entry, canopen.objectdictionary.ODVariable) else entry[subindex]


def _mapped(od: Any, path: Path, entry: int, offset_bits: int) -> MappedObject:
    index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
    where = f"{path.name}: mapped object 0x{entry:08X} (0x{index:04X}:{subindex}, {bits} bits)"
    if bits % 8 or offset_bits % 8:
        raise DeviceFileError(f"{where}: only whole bytes are supported; map byte-aligned objects")
    if index <= 0x0007:  # a dummy entry: pad bytes
        return MappedObject(index, subindex, bits, False, offset_bits // 8)
    try:
        var = variable(od, index, subindex)
    except KeyError:
        raise DeviceFileError(f"{where}: the file has no such object; add it or fix the mapping") from None
    signed = var.data_type in SIGNED_TYPES
    size = SIGNED_TYPES.get(var.data_type) or UNSIGNED_TYPES.get(var.data_type)
    if size != bits:
        raise DeviceFileError(f"{where}: the object's data type 0x{var.data_type:04X} has {size} bits; "
                              "make the mapping's length match the object")
    return MappedObject(index, subindex, bits, signed, offset_bits // 8)


def build_tpdo(od: Any, path: Path, number: int, cob_id: int, transmission_type: int, event_timer_ms: int,
               entries: tuple[int, ...]) -> Tpdo:
    """A Tpdo from its communication values and raw mapping entries, with sizes and offsets from the od."""
    objects, bits = [], 0
    for entry in entries:
        objects.append(_mapped(od, path, entry, bits))
        bits += entry & 0xFF
    if bits > 64:
        raise DeviceFileError(f"{path.name}: TPDO{number} maps {bits} bits, a classic CAN frame has 64")
    return Tpdo(number, cob_id & 0x7FF, transmission_type, event_timer_ms, entries, tuple(objects))


def _tpdos(od: Any, path: Path, comm_base: int = 0x1800, map_base: int = 0x1A00) -> tuple[Tpdo, ...]:
    out = []
    for n in range(512):
        if comm_base + n not in od or map_base + n not in od:
            continue
        comm, mapping = od[comm_base + n], od[map_base + n]
        cob_id = int(comm[1].default)
        if cob_id & COB_ID_INVALID:
            continue
        ttype = int(comm[2].default) if 2 in comm else 255
        timer = int(comm[5].default) if 5 in comm else 0
        count = int(mapping[0].default)
        entries = tuple(int(mapping[k].default) for k in range(1, count + 1))
        out.append(build_tpdo(od, path, n + 1, cob_id, ttype, timer, entries))
    return tuple(out)


def load_device(path: str | Path, node_id: int) -> DeviceFile:
    """Parse a device file (EDS/DCF) for node `node_id`; DeviceFileError with what to fix if it cannot be used."""
    path = Path(path)
    try:
        od: Any = canopen.import_od(str(path), node_id=node_id)
    except (OSError, ValueError, KeyError) as exc:
        raise DeviceFileError(f"cannot read device file {path}: {exc}; give an EDS or DCF file") from exc
    try:
        device_type = int(od[OD_DEVICE_TYPE].default)
        identity = tuple(int(od[OD_IDENTITY][k].default) for k in range(1, 5) if k in od[OD_IDENTITY])
    except (KeyError, TypeError):
        raise DeviceFileError(f"{path.name}: needs 0x1000 device type and 0x1018 identity (CiA 301 mandatory "
                              "objects) with default values") from None
    return DeviceFile(path, device_type, identity, _tpdos(od, path), od, _tpdos(od, path, 0x1400, 0x1600))


@dataclass(frozen=True)
class EncoderCodec:
    """The fast codec of an encoder's TPDO: struct, position slot and scale, counter status and speed slots."""

    tpdo: Tpdo
    frame: struct.Struct
    position: int
    counts_per_mm: float  # decode divides by it (exact for our 0.1 µm counts)
    status: int | None = None  # slot of a status byte with the measurement counter (bits 0-3), alarm (bit 4)
    speed: int | None = None
    mm_s_per_count: float = 0.0

    @property
    def mm_per_count(self) -> float:
        """The position's scale, mm per count."""
        return 1.0 / self.counts_per_mm

    @property
    def has_counter(self) -> bool:
        """True if a measurement counter is mapped (freshness by counter, not by arrival)."""
        return self.status is not None

    def decode(self, data: bytes | bytearray) -> tuple[float, int, float | None]:
        """(position mm, status byte or 0, speed mm/s or None) of one frame (not the hot path: see EncoderBank)."""
        values = self.frame.unpack(data)
        status = values[self.status] if self.status is not None else 0
        speed = values[self.speed] * self.mm_s_per_count if self.speed is not None else None
        return values[self.position] / self.counts_per_mm, status, speed

    def encode(self, position_mm: float, status: int = 0, speed_mm_s: float = 0.0) -> bytes:
        """One frame from a position (mm), a status byte and a speed (mm/s); ValueError if a value does not fit."""
        values: list[int] = [0] * len([o for o in self.tpdo.objects if o.index > 0x0007])
        values[self.position] = round(position_mm * self.counts_per_mm)
        if self.status is not None:
            values[self.status] = status & 0xFF
        if self.speed is not None:
            values[self.speed] = round(speed_mm_s / self.mm_s_per_count)
        try:
            return self.frame.pack(*values)
        except struct.error as exc:
            raise ValueError(f"TPDO{self.tpdo.number} value out of range ({position_mm} mm, {speed_mm_s} mm/s): "
                             f"{exc}") from None


def encoder_codec(device: DeviceFile, position: tuple[int, int], mm_per_count: float | None = None,
                  status: tuple[int, int] | None = (0x2101, 0), speed: tuple[int, int] | None = (0x6030, 1),
                  mm_s_per_count: float | None = None, tpdo: Tpdo | None = None) -> EncoderCodec:
    """The codec of the TPDO (default: the file's first) that carries `position`; scale from `mm_per_count` or
    the file's 0x6005:1 (nm), speed scale from `mm_s_per_count` or 0x6005:2 (µm/s)."""
    tpdo = tpdo or device.tpdo_with(*position)
    pos = tpdo.slot(*position)
    if pos is None:
        raise DeviceFileError(f"{device.path.name}: TPDO{tpdo.number} does not map 0x{position[0]:04X}:{position[1]}")
    if mm_per_count is None:
        step_nm = device.value(OD_STEP, 1)
        if not step_nm:
            raise DeviceFileError(f"{device.path.name}: no position step 0x6005:1; give mm_per_count for this "
                                  "encoder in the rig file")
        counts_per_mm = 1e6 / step_nm
    else:
        counts_per_mm = 1.0 / mm_per_count
    status_slot = tpdo.slot(*status) if status else None
    speed_slot = tpdo.slot(*speed) if speed else None
    if speed_slot is not None and mm_s_per_count is None:
        step = device.value(OD_STEP, 2)
        mm_s_per_count = step * 1e-3 if step else None
        if mm_s_per_count is None:
            raise DeviceFileError(f"{device.path.name}: speed {speed} is mapped but there is "
                                  "no speed step 0x6005:2 (µm/s); add it, or give mm_s_per_count in the rig file")
    return EncoderCodec(tpdo, struct.Struct(tpdo.struct_format()), pos, counts_per_mm, status_slot, speed_slot,
                        mm_s_per_count or 0.0)


def parse_object(text: str) -> tuple[int, int]:
    """"0x6020:1" or "0x6004" -> (index, subindex); ValueError with the expected form."""
    head, _, sub = str(text).partition(":")
    try:
        return int(head, 0), int(sub, 0) if sub else 0
    except ValueError:
        raise ValueError(f"object {text!r}: write it as index[:subindex], e.g. 0x6020:1") from None
