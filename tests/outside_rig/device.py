"""A CANopen device of the outside rig: canopen's LocalNode on an EDS, with what the library leaves to a device.

The library gives the SDO server (read-only and unknown objects refused with their abort codes), the NMT slave
and its heartbeat producer (0x1017), the PDO maps and the EMCY producer. Added here, as CiA 301 has them:
- writes outside the EDS's LowLimit/HighLimit are refused (SDO abort 0x06090031 too high, 0x06090032 too low);
- values that the device makes (a position, a status word) are read live (`live`);
- the TPDOs follow their communication and mapping objects as the master left them: nothing while the COB-ID's
  bit 31 says invalid; transmission types 1..240 on every n-th SYNC, 0 on a SYNC after a change, 254/255 on the
  event timer (none when it is 0: silent); only in OPERATIONAL, as the RPDOs are taken only then;
- NMT reset: the stored values go back to the EDS's, a boot-up message, PRE-OPERATIONAL.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import canopen
from canopen import objectdictionary
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError

logger = logging.getLogger(__name__)
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82
ABORT_TOO_HIGH, ABORT_TOO_LOW = 0x06090031, 0x06090032
PDO_INVALID = 0x80000000


class Device:
    """One node: `node` is canopen's LocalNode; subclasses fill `live` and react in `written`."""

    def __init__(self, network: canopen.Network, node_id: int, eds: Path) -> None:
        self.network = network
        self.node = canopen.LocalNode(node_id, str(eds))
        self.node_id = node_id
        network.add_node(self.node)
        self.lock = threading.RLock()
        self.live: dict[tuple[int, int], Callable[[], int]] = {}
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.subscribe(0, self._on_nmt)  # after the NMT slave's own handler: the state is the new one
        tpdos, rpdos = self.node.tpdo.map, self.node.rpdo.map
        assert tpdos is not None and rpdos is not None
        self.tpdos, self.rpdos = tpdos, rpdos
        for rpdo in self.rpdos.values():
            rpdo.add_callback(self._on_rpdo)
        self._pdo_dirty = True
        self._sync_counts: dict[int, int] = {}
        self._last_sent: dict[int, bytes] = {}
        self._due: dict[int, float] = {}

    # --- life cycle ----------------------------------------------------------------------------------------

    def boot(self) -> None:
        """Power-on: the boot-up message, then PRE-OPERATIONAL with the heartbeat of 0x1017."""
        self.node.nmt.send_command(NMT_RESET_NODE)  # INITIALISING: the library sends the boot-up message
        self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: heartbeat producer from 0x1017
        self._pdo_dirty = True

    def reset_application(self) -> None:
        """An NMT reset of the node: the device's own state goes back to power-on (subclasses)."""

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        with self.lock:
            if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                kept = {} if command == NMT_RESET_NODE else {
                    i: v for i, v in self.node.data_store.items() if not 0x1000 <= i < 0x2000}
                self.node.data_store.clear()
                self.node.data_store.update(kept)
                if command == NMT_RESET_NODE:
                    self.reset_application()
                self.boot()
            self._pdo_dirty = True
            self.nmt_changed(self.node.nmt.state)

    def nmt_changed(self, state: str) -> None:
        """The NMT state is now `state` (subclasses)."""

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    # --- objects -------------------------------------------------------------------------------------------

    def value(self, index: int, subindex: int = 0) -> Any:
        """An object's value as the device holds it (stored, live, else the EDS's)."""
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, objectdictionary.ODVariable):
            obj = obj[subindex]
        return obj.decode_raw(self.node.get_data(index, subindex))

    def _on_read(self, index: int, subindex: int, od: objectdictionary.ODVariable) -> int | None:
        source = self.live.get((index, subindex))
        return None if source is None else source()

    def _on_write(self, index: int, subindex: int, od: objectdictionary.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data) if od.data_type in objectdictionary.NUMBER_TYPES else data
        if isinstance(value, int | float):
            if od.max is not None and value > od.max:
                raise SdoAbortedError(ABORT_TOO_HIGH)
            if od.min is not None and value < od.min:
                raise SdoAbortedError(ABORT_TOO_LOW)
        if 0x1400 <= index < 0x1C00:
            self._pdo_dirty = True  # read again from the store before the next PDO
        with self.lock:
            self.written(index, subindex, value)

    def written(self, index: int, subindex: int, value: Any) -> None:
        """An object is being written with `value` (by SDO or RPDO; stored right after) (subclasses)."""

    # --- PDOs ----------------------------------------------------------------------------------------------

    def _refresh_pdos(self) -> None:
        if not self._pdo_dirty:
            return
        self._pdo_dirty = False
        for pdo in (*self.tpdos.values(), *self.rpdos.values()):
            pdo.read()  # from this node's own store (the library's SDO server answers locally)
        for pdo in self.tpdos.values():  # read() listens to its own COB-ID: a device does not
            if pdo.cob_id in self.network.subscribers and pdo.on_message in self.network.subscribers[pdo.cob_id]:
                self.network.unsubscribe(pdo.cob_id, pdo.on_message)

    def _on_rpdo(self, pdo: PdoMap) -> None:
        if not self.operational:
            return
        for var in pdo.map:
            if var.index < 0x1000 or not var.length:  # a dummy entry pads the frame
                continue
            try:
                self.node.set_data(var.index, var.subindex, var.get_data())
            except SdoAbortedError as exc:
                logger.warning("node 0x%02X: RPDO value of 0x%04X:%d refused: %s", self.node_id, var.index,
                               var.subindex, exc)

    def _send(self, number: int, pdo: PdoMap, only_changed: bool = False) -> None:
        for var in pdo.map:
            if var.index >= 0x1000 and var.length:
                var.set_data(self.node.get_data(var.index, var.subindex))
        data = bytes(pdo.data)
        if only_changed and self._last_sent.get(number) == data:
            return
        self._last_sent[number] = data
        pdo.transmit()

    def on_sync(self) -> None:
        """A SYNC came: the synchronous TPDOs whose turn it is."""
        with self.lock:
            if not self.operational:
                return
            self._refresh_pdos()
            for number, pdo in self.tpdos.items():
                kind = pdo.trans_type
                if not pdo.enabled or kind is None or kind > 240:
                    continue
                if kind == 0:
                    self._send(number, pdo, only_changed=True)
                    continue
                count = self._sync_counts.get(number, 0) + 1
                self._sync_counts[number] = 0 if count >= kind else count
                if count >= kind:
                    self._send(number, pdo)

    def next_tick_s(self) -> float:
        """How soon this device needs its next tick: its shortest event timer (s), else 10 ms."""
        timers = [pdo.event_timer / 1000.0 for pdo in self.tpdos.values()
                  if pdo.enabled and (pdo.trans_type or 0) >= 254 and pdo.event_timer]
        return min([0.01, *timers])

    def tick(self, now: float) -> None:
        """Time passes: the TPDOs on their event timer (transmission types 254, 255)."""
        with self.lock:
            if not self.operational:
                self._due.clear()
                return
            self._refresh_pdos()
            for number, pdo in self.tpdos.items():
                if not pdo.enabled or (pdo.trans_type or 0) < 254 or not pdo.event_timer:
                    continue
                due = self._due.setdefault(number, now)
                if now >= due:
                    self._send(number, pdo)
                    self._due[number] = max(due + pdo.event_timer / 1000.0, now)
