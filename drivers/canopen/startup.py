"""The start-up check: configure each node's TPDO by SDO where its device file allows it, read back, compare.

For each encoder: 0x1000 device type and 0x1018 identity against the rig file; the TPDO that carries the
position: transmission type (0x1800+n:2), event timer (:5, asynchronous types) and, where the file marks the
mapping writable, the mapping (0x1A00+n, CiA 301 procedure: PDO invalid, sub 0 = 0, entries, sub 0 = count,
PDO valid again); a vendor-fixed (read-only) mapping is only read. Then everything is read back and compared
with the device file, as is the position step 0x6005:1 (and :2 with a mapped speed). Drives (CiA 408): device
type, identity, the PDO mappings their codec needs where the file lacks them, then device mode 0x6042 = 1,
control mode 0x6043, the status TPDO's transmission type (and event timer), 0x1017, 0x1029:1 and the position
limits 0x6620/0x6621, each written, read back and logged (docs/controller.md has the table). Nodes must be
PRE-OPERATIONAL.
Every mismatch is one line (node, index:subindex, expected, found); `StartupCheckError` carries them all.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence

from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.nmt import NodeManager
from drivers.canopen.pdo_layout import ASYNC_TYPES, COB_ID_INVALID, OD_DEVICE_TYPE, OD_IDENTITY, OD_STEP, Tpdo
from drivers.canopen.rig import NodeSpec, Rig
from drivers.errors import DriverError, NodeFault

logger = logging.getLogger(__name__)
IDENTITY_NAMES = {1: "vendor id", 2: "product code", 3: "revision", 4: "serial number"}


class StartupCheckError(DriverError):
    """Nodes differ from their device files or the rig file; `lines` holds one line per object."""

    def __init__(self, lines: list[str]) -> None:
        self.lines = lines
        super().__init__(f"start-up check failed ({len(lines)} objects, one line each below). Fix: the device "
                         "files or the rig file, or the devices' configuration\n" + "\n".join(lines))


class _Check:
    """The mismatch lines of one start-up check."""

    def __init__(self, manager: NodeManager) -> None:
        self.manager = manager
        self.lines: list[str] = []

    def where(self, node: NodeSpec, index: int, subindex: int) -> str:
        return f"node 0x{node.node_id:02X} (leg {node.leg} {node.role}, {node.device.path.name}) " \
               f"0x{index:04X}:{subindex}"

    def read(self, node: NodeSpec, index: int, subindex: int) -> int | None:
        try:
            return int.from_bytes(self.manager.sdo_read(node.node_id, index, subindex), "little")
        except NodeFault as exc:
            self.lines.append(f"{self.where(node, index, subindex)}: could not be read ({exc.__cause__ or exc})")
            return None

    def compare(self, node: NodeSpec, index: int, subindex: int, expected: int, what: str,
                number: bool = False, size: int = 0) -> None:
        """Read back and compare; `number`: show decimal (counts, ms, types), else hexadecimal (ids, mappings);
        `size` > 0: a signed value of that many bytes."""
        found = self.read(node, index, subindex)
        if found is not None and size and found >= 1 << (8 * size - 1):
            found -= 1 << (8 * size)
        if found is not None and found != expected:
            show = str if number else (lambda v: f"0x{v:08X}")
            self.lines.append(f"{self.where(node, index, subindex)} {what}: expected {show(expected)}, "
                              f"found {show(found)}")

    def write_strict(self, node: NodeSpec, index: int, subindex: int, value: int, size: int, what: str) -> bool:
        """Write; a refusal is one line naming the object, the value and what the abort code means."""
        fmt = {1: "<b" if value < 0 else "<B", 2: "<H", 4: "<i" if value < 0 else "<I"}[size]
        try:
            self.manager.sdo_write(node.node_id, index, subindex, struct.pack(fmt, value))
        except NodeFault as exc:
            cause = exc.__cause__
            code = getattr(cause, "code", None)
            meaning = c408.abort_meaning(code) if code is not None else f"no answer ({cause or exc})"
            self.lines.append(f"{self.where(node, index, subindex)} ({what}): write of {value} refused: "
                              f"{meaning}. Fix: check the device's manual for this object, or the rig file")
            return False
        return True

    def write(self, node: NodeSpec, index: int, subindex: int, value: int, size: int) -> None:
        """Write if the node takes it; a refusal is logged, the read-back then says what the node holds."""
        fmt = {1: "<B", 2: "<H", 4: "<I"}[size]
        try:
            self.manager.sdo_write(node.node_id, index, subindex, struct.pack(fmt, value))
        except NodeFault as exc:
            logger.warning("%s: write of 0x%X refused: %s", self.where(node, index, subindex), value, exc)


def _identity(check: _Check, node: NodeSpec) -> None:
    check.compare(node, OD_DEVICE_TYPE, 0, node.device_type, "device type")
    expected = {sub: value for sub, value in enumerate(node.device.identity, 1) if sub in (1, 2)}
    expected.update(node.identity)
    for sub, value in sorted(expected.items()):
        check.compare(node, OD_IDENTITY, sub, value, IDENTITY_NAMES[sub])


def _encoder(check: _Check, node: NodeSpec) -> None:
    assert node.codec is not None
    tpdo, device = node.codec.tpdo, node.device
    comm, mapping = 0x1800 + tpdo.number - 1, 0x1A00 + tpdo.number - 1
    ttype = tpdo.transmission_type if node.transmission_type is None else node.transmission_type
    timer = tpdo.event_timer_ms if node.event_timer_ms is None else node.event_timer_ms
    has_timer = device.value(comm, 5) is not None
    if device.writable(comm, 2):
        check.write(node, comm, 2, ttype, 1)
    if ttype in ASYNC_TYPES and has_timer and device.writable(comm, 5):
        check.write(node, comm, 5, timer, 2)
    if device.writable(mapping, 1):
        check.write(node, comm, 1, tpdo.cob_id | COB_ID_INVALID, 4)
        if device.writable(mapping, 0):
            check.write(node, mapping, 0, 0, 1)
        for sub, entry in enumerate(tpdo.mapping, 1):
            check.write(node, mapping, sub, entry, 4)
        if device.writable(mapping, 0):
            check.write(node, mapping, 0, len(tpdo.mapping), 1)
        check.write(node, comm, 1, tpdo.cob_id, 4)
    check.compare(node, comm, 1, tpdo.cob_id, "TPDO COB-ID")
    check.compare(node, comm, 2, ttype, "transmission type", number=True)
    if ttype in ASYNC_TYPES and has_timer:
        check.compare(node, comm, 5, timer, "event timer (ms)", number=True)
    check.compare(node, mapping, 0, len(tpdo.mapping), "number of mapped objects", number=True)
    for sub, entry in enumerate(tpdo.mapping, 1):
        check.compare(node, mapping, sub, entry, "mapped object")
    for sub in (1, 2) if node.codec.speed is not None else (1,):
        step = device.value(OD_STEP, sub)
        if step is not None:
            check.compare(node, OD_STEP, sub, step, "position step (nm)" if sub == 1 else "speed step (µm/s)",
                          number=True)


def _remap(check: _Check, node: NodeSpec, pdo: Tpdo, receive: bool) -> None:
    """Write a mapping the drive codec needs and its file does not have (CiA 301 procedure)."""
    comm, mapping = (0x1400, 0x1600) if receive else (0x1800, 0x1A00)
    comm, mapping = comm + pdo.number - 1, mapping + pdo.number - 1
    kind = "RPDO" if receive else "TPDO"
    needs = ", ".join(o.key for o in pdo.values())
    if not node.device.writable(mapping, 1):
        check.lines.append(f"{check.where(node, mapping, 1)}: the drive maps no {kind} with {needs} and its "
                           f"{kind}{pdo.number} mapping is fixed (read-only in its device file). Fix: set "
                           "rig.drive.setpoint / actual to objects that its mapping carries")
        return
    steps = [(comm, 1, pdo.cob_id | COB_ID_INVALID, 4), (mapping, 0, 0, 1)]
    steps += [(mapping, sub, entry, 4) for sub, entry in enumerate(pdo.mapping, 1)]
    steps += [(mapping, 0, len(pdo.mapping), 1), (comm, 1, pdo.cob_id, 4)]
    for index, sub, value, size in steps:
        if not check.write_strict(node, index, sub, value, size, f"{kind}{pdo.number} mapping"):
            return
    for sub, entry in enumerate(pdo.mapping, 1):
        check.compare(node, mapping, sub, entry, "mapped object")


def _drive(check: _Check, node: NodeSpec, stroke_mm: tuple[float, float] | None) -> None:
    """Configure a drive (written, read back, logged): its PDOs where needed, device and control mode, status
    TPDO transmission, heartbeat producer, behaviour on a communication error, position limits."""
    codec = node.drive
    assert codec is not None
    for pdo in codec.remap:
        _remap(check, node, pdo, receive=any(pdo is rx.pdo for rx in codec.rx))
    tpdo = codec.tpdo
    comm = 0x1800 + tpdo.number - 1
    ttype = tpdo.transmission_type if node.transmission_type is None else node.transmission_type
    settings = [(c408.OD_DEVICE_MODE, 0, c408.DEVICE_MODE_BUS, 1, "device mode: set-point via the bus"),
                (c408.OD_CONTROL_MODE, 0, node.control_mode, 1,
                 f"control mode: {c408.CONTROL_MODES[node.control_mode]}"),
                (comm, 2, ttype, 1, "status TPDO transmission type")]
    if ttype in ASYNC_TYPES:
        timer = node.event_timer_ms if node.event_timer_ms is not None else tpdo.event_timer_ms
        settings.append((comm, 5, timer, 2, "status TPDO event timer (ms)"))
    settings.append((c408.OD_PRODUCER_HEARTBEAT, 0, cp.HEARTBEAT_MS, 2, "producer heartbeat (ms)"))
    if node.device.value(c408.OD_ERROR_BEHAVIOUR, 1) is not None:
        settings.append((c408.OD_ERROR_BEHAVIOUR, 1, c408.ERROR_BEHAVIOUR_NO_CHANGE, 1,
                         "on a communication error: no NMT change (the fault reaction of 0x1016 acts)"))
    if stroke_mm is not None:
        settings += [(c408.OD_AXIS_UPPER_LIMIT, 1, codec.counts(stroke_mm[1]), 4, "upper position limit (counts)"),
                     (c408.OD_AXIS_LOWER_LIMIT, 1, codec.counts(stroke_mm[0]), 4, "lower position limit (counts)")]
    for index, sub, value, size, what in settings:
        if check.write_strict(node, index, sub, value, size, what):
            check.compare(node, index, sub, value, what, number=True, size=size)
            logger.info("%s = %d (%s)", check.where(node, index, sub), value, what)


def check_devices(manager: NodeManager, rig: Rig, strokes_mm: Sequence[tuple[float, float]] | None = None) -> None:
    """Configure and verify the twelve nodes of `rig` (PRE-OPERATIONAL); StartupCheckError listing each mismatch.
    `strokes_mm`: per leg (lowest, highest) sensor reading, written to the drives as position limits."""
    check = _Check(manager)
    for node in rig.encoders:
        _identity(check, node)
        _encoder(check, node)
    for node in rig.drives:
        _identity(check, node)
        if check.lines:  # a wrong device: configure nothing on it
            continue
        stroke = None if strokes_mm is None else strokes_mm[node.leg - 1]
        _drive(check, node, None if stroke is None else (float(stroke[0]), float(stroke[1])))
    if check.lines:
        raise StartupCheckError(check.lines)


__all__ = ["StartupCheckError", "check_devices"]
