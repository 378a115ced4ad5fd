"""The start-up check: configure each node's TPDO by SDO where its device file allows it, read back, compare.

For each encoder: 0x1000 device type and 0x1018 identity against the rig file; the TPDO that carries the
position: transmission type (0x1800+n:2), event timer (:5, asynchronous types) and, where the file marks the
mapping writable, the mapping (0x1A00+n, CiA 301 procedure: PDO invalid, sub 0 = 0, entries, sub 0 = count,
PDO valid again); a vendor-fixed (read-only) mapping is only read. Then everything is read back and compared
with the device file, as is the position step 0x6005:1 (and :2 with a mapped speed). Drives: device type,
identity, and their mappings (the drive codecs are fixed to ours). Nodes must be PRE-OPERATIONAL.
Every mismatch is one line (node, index:subindex, expected, found); `StartupCheckError` carries them all.
"""

from __future__ import annotations

import logging
import struct

from drivers.canopen.nmt import NodeManager
from drivers.canopen.pdo_layout import ASYNC_TYPES, COB_ID_INVALID, OD_DEVICE_TYPE, OD_IDENTITY, OD_STEP
from drivers.canopen.rig import NodeSpec, Rig
from drivers.errors import DriverError, NodeFault

logger = logging.getLogger(__name__)
IDENTITY_NAMES = {1: "vendor id", 2: "product code", 3: "revision", 4: "serial number"}


class StartupCheckError(DriverError):
    """Nodes differ from their device files or the rig file; `lines` holds one line per object."""

    def __init__(self, lines: list[str]) -> None:
        self.lines = lines
        super().__init__(f"start-up check failed ({len(lines)} objects): fix the device files or the rig file, "
                         "or the devices' configuration\n" + "\n".join(lines))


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
                number: bool = False) -> None:
        """Read back and compare; `number`: show decimal (counts, ms, types), else hexadecimal (ids, mappings)."""
        found = self.read(node, index, subindex)
        if found is not None and found != expected:
            show = str if number else (lambda v: f"0x{v:08X}")
            self.lines.append(f"{self.where(node, index, subindex)} {what}: expected {show(expected)}, "
                              f"found {show(found)}")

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


def _drive(check: _Check, node: NodeSpec) -> None:
    for index in (0x1A00, 0x1600, 0x1601):
        count = node.device.value(index, 0) or 0
        for sub in range(1, count + 1):
            value = node.device.value(index, sub)
            if value is not None:
                check.compare(node, index, sub, value, "mapped object")


def check_devices(manager: NodeManager, rig: Rig) -> None:
    """Configure and verify the twelve nodes of `rig` (PRE-OPERATIONAL); StartupCheckError listing each mismatch."""
    check = _Check(manager)
    for node in rig.encoders:
        _identity(check, node)
        _encoder(check, node)
    for node in rig.drives:
        _identity(check, node)
        _drive(check, node)
    if check.lines:
        raise StartupCheckError(check.lines)


__all__ = ["StartupCheckError", "check_devices"]
