"""A CiA 408 drive's PDO layout, read from its device file, and the fast codec the hot path uses.

Protocol-level (shared by the host and the simulator). `drive_codec` finds, among the device file's RPDOs, the
ones that carry the control word 0x6040 and the position set-point (default 0x6600:1), and the TPDO that
carries the status word 0x6041 (and the actual position, default 0x6601:1, where mapped). Where the file maps
them nowhere, the codec asks for a mapping of its own (`DriveCodec.remap`): RPDO1 = control word + set-point,
TPDO1 = status word + actual; the start-up writes it (drivers.canopen.startup). Dummy entries (CiA 301 objects
0x0001-0x0007) are pad bytes on both sides. Other objects mapped into those RPDOs (a Danfoss RPDO carries the
device mode 0x6042 beside the control word) go out with their start-up value (the device mode: 1, via the
bus) or the file's default.

Scale: counts per mm from the set-point's SI unit and prefix (sub 2 and 3 of its record, CiA 303-2; metre,
-6 = µm when the file has none), or the rig's `mm_per_count`. `offset_mm` is the drive's axis position at
sensor reading 0: axis counts = (reading + offset) * counts per mm.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass

from drivers.canopen import cia408 as c408
from drivers.canopen.pdo_layout import (
    SIGNED_TYPES,
    UNSIGNED_TYPES,
    DeviceFile,
    DeviceFileError,
    Tpdo,
    build_tpdo,
    variable,
)

Frame = tuple[int, bytes]
DEFAULT_SETPOINT = (c408.OD_AXIS_SETPOINT, 1)
DEFAULT_ACTUAL = (c408.OD_AXIS_ACTUAL, 1)


@dataclass(frozen=True)
class RxFrame:
    """One RPDO the master sends each cycle: its PDO, struct, the slots of control word and set-point, and
    the values of every slot (the others' fixed values)."""

    pdo: Tpdo
    frame: struct.Struct
    control: int | None
    setpoint: int | None
    values: tuple[int, ...]


@dataclass(frozen=True)
class DriveCodec:
    """Control word + set-point out (one or two RPDOs), status word (+ actual) back; see the module docstring."""

    rx: tuple[RxFrame, ...]
    tpdo: Tpdo
    status_frame: struct.Struct
    status: int
    actual: int | None
    counts_per_mm: float
    offset_mm: float = 0.0
    setpoint_object: tuple[int, int] = DEFAULT_SETPOINT
    actual_object: tuple[int, int] = DEFAULT_ACTUAL
    remap: tuple[Tpdo, ...] = ()  # mappings that the start-up must write (the file does not have them)

    def counts(self, reading_mm: float) -> int:
        """The drive's axis counts of a sensor reading (mm)."""
        return round((reading_mm + self.offset_mm) * self.counts_per_mm)

    def reading_mm(self, counts: int) -> float:
        """The sensor reading (mm) of the drive's axis counts."""
        return counts / self.counts_per_mm - self.offset_mm

    def encode(self, control_word: int, reading_mm: float) -> list[Frame]:
        """The RPDO frames of one cycle; ValueError if the set-point does not fit its object."""
        counts = self.counts(reading_mm)
        out = []
        for rx in self.rx:
            values = list(rx.values)
            if rx.control is not None:
                values[rx.control] = control_word & 0xFFFF
            if rx.setpoint is not None:
                values[rx.setpoint] = counts
            try:
                out.append((rx.pdo.cob_id, rx.frame.pack(*values)))
            except struct.error as exc:
                raise ValueError(f"set-point {reading_mm} mm ({counts} counts) does not fit "
                                 f"0x{self.setpoint_object[0]:04X}:{self.setpoint_object[1]}: {exc}") from None
        return out

    def decode(self, data: bytes | bytearray) -> tuple[int, float | None]:
        """(status word, actual as a sensor reading in mm or None) of one status TPDO; ValueError on a bad size."""
        if len(data) != self.status_frame.size:
            raise ValueError(f"drive status TPDO{self.tpdo.number} has {self.status_frame.size} data bytes, "
                             f"got {len(data)}")
        fields = self.status_frame.unpack(data)
        return fields[self.status], None if self.actual is None else self.reading_mm(fields[self.actual])


def _entry(index: int, subindex: int, bits: int) -> int:
    return (index << 16) | (subindex << 8) | bits


def _object_bits(device: DeviceFile, obj: tuple[int, int], what: str) -> int:
    """Size in bits of an object the codec maps; DeviceFileError naming it if the file lacks it."""
    try:
        var = variable(device.od, *obj)
    except KeyError:
        raise DeviceFileError(f"{device.path.name}: no {what} 0x{obj[0]:04X}:{obj[1]}; a CiA 408 drive needs "
                              "it (or set the rig file's key to an object the file has)") from None
    bits = SIGNED_TYPES.get(var.data_type) or UNSIGNED_TYPES.get(var.data_type)
    if bits is None:
        raise DeviceFileError(f"{device.path.name}: {what} 0x{obj[0]:04X}:{obj[1]} has data type "
                              f"0x{var.data_type:04X}; an integer type is needed")
    return bits


def _scale(device: DeviceFile, setpoint: tuple[int, int], mm_per_count: float | None) -> float:
    if mm_per_count is not None:
        return 1.0 / mm_per_count
    unit = device.value(setpoint[0], 2)
    prefix = device.value(setpoint[0], 3)
    try:
        return c408.counts_per_mm(c408.UNIT_METRE if unit is None else unit,
                                  -6 if prefix is None else (prefix - 256 if prefix > 127 else prefix))
    except ValueError as exc:
        raise DeviceFileError(f"{device.path.name}: set-point 0x{setpoint[0]:04X}:{setpoint[1]}: {exc}") from None


def _rx_frame(device: DeviceFile, pdo: Tpdo, control: tuple[int, int], setpoint: tuple[int, int]) -> RxFrame:
    values = []
    for obj in pdo.values():
        if obj.index == c408.OD_DEVICE_MODE:
            values.append(c408.DEVICE_MODE_BUS)
        else:
            values.append(device.value(obj.index, obj.subindex) or 0)
    return RxFrame(pdo, struct.Struct(pdo.struct_format()), pdo.slot(*control), pdo.slot(*setpoint),
                   tuple(values))


def drive_codec(device: DeviceFile, setpoint: tuple[int, int] = DEFAULT_SETPOINT,
                actual: tuple[int, int] = DEFAULT_ACTUAL, offset_mm: float = 0.0,
                mm_per_count: float | None = None, rpdos: tuple[Tpdo, ...] | None = None,
                tpdos: tuple[Tpdo, ...] | None = None) -> DriveCodec:
    """The codec of a drive's device file (or of the PDOs a node holds now: `rpdos`, `tpdos`)."""
    control, status = (c408.OD_CONTROL_WORD, 0), (c408.OD_STATUS_WORD, 0)
    for obj, what in ((control, "control word"), (status, "status word"), (setpoint, "set-point")):
        _object_bits(device, obj, what)
    rpdos = device.rpdos if rpdos is None else rpdos
    tpdos = device.tpdos if tpdos is None else tpdos
    remap: list[Tpdo] = []
    carrying = [p for p in rpdos if p.slot(*control) is not None or p.slot(*setpoint) is not None]
    if not any(p.slot(*control) is not None for p in carrying) or \
            not any(p.slot(*setpoint) is not None for p in carrying):
        first = _first(device, 0x1400, "RPDO", rpdos)
        entries: tuple[int, ...] = (_entry(*control, 16),
                                    _entry(*setpoint, _object_bits(device, setpoint, "set-point")))
        pdo = build_tpdo(device.od, device.path, first.number, first.cob_id, first.transmission_type, 0, entries)
        carrying, remap = [pdo], [pdo]
    tx = next((p for p in tpdos if p.slot(*status) is not None), None)
    if tx is None:
        first = _first(device, 0x1800, "TPDO", tpdos)
        entries = (_entry(*status, 16),)
        if _has(device, actual):
            entries += (_entry(*actual, _object_bits(device, actual, "actual position")),)
        tx = build_tpdo(device.od, device.path, first.number, first.cob_id, first.transmission_type,
                        first.event_timer_ms, entries)
        remap.append(tx)
    slot = tx.slot(*status)
    assert slot is not None
    return DriveCodec(tuple(_rx_frame(device, p, control, setpoint) for p in carrying), tx,
                      struct.Struct(tx.struct_format()), slot, tx.slot(*actual),
                      _scale(device, setpoint, mm_per_count), offset_mm, setpoint, actual, tuple(remap))


def _has(device: DeviceFile, obj: tuple[int, int]) -> bool:
    try:
        _object_bits(device, obj, "object")
    except DeviceFileError:
        return False
    return True


def _first(device: DeviceFile, comm_base: int, kind: str, pdos: tuple[Tpdo, ...]) -> Tpdo:
    """The first PDO of a kind to remap: the file's first valid one, else PDO1 with its default COB-ID."""
    if pdos:
        return pdos[0]
    if comm_base not in device.od:
        raise DeviceFileError(f"{device.path.name}: no {kind}1 (0x{comm_base:04X}); a drive needs one for "
                              f"the {'control word and set-point' if kind == 'RPDO' else 'status word'}")
    cob = device.value(comm_base, 1)
    ttype = device.value(comm_base, 2)
    return Tpdo(1, (cob or 0) & 0x7FF, 255 if ttype is None else ttype, 0, (), ())


def renumbered(codec: DriveCodec, old: int, new: int) -> DriveCodec:
    """A drive codec for another node id: PDO COB-IDs of the pre-defined set moved with it."""
    def move(pdo: Tpdo) -> Tpdo:
        return dataclasses.replace(pdo, cob_id=pdo.cob_id - old + new)
    rx = tuple(dataclasses.replace(r, pdo=move(r.pdo)) for r in codec.rx)
    return dataclasses.replace(codec, rx=rx, tpdo=move(codec.tpdo))
