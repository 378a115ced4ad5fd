"""Host side of the leg CAN network: six CiA 406 encoders and six CiA 408 hydraulic axis controllers.

`LegNetwork(bus)` takes a `can.BusABC` that the caller opened (or one per bus of the rig, in its order) and
never opens or shuts it. It is the façade over five rooms, each with its own lock:

- the shim and a receive thread per bus (`drivers.can.multi_bus.MultiBusNetwork`, which LegNetwork *is*:
  canopen's `RemoteNode`/`NmtMaster` need one network object; a node's frames go on its bus, SYNC, NMT and
  the controller's heartbeat on every bus);
- `encoders` (`drivers.canopen.encoders.EncoderBank`): readings, freshness, stale errors;
- `drives` (`drivers.canopen.drives.DriveBank`): set-points, control words, drive states;
- `management` (`drivers.canopen.nmt.NodeManager`): NMT, SDO, node heartbeats, the controller's heartbeat, the
  drives' watchdog configuration;
- `emcy` and `drivers.canopen.health`: EMCY bookkeeping, `health()` and `check_health()`.

Typical loop (the HIL controller)::

    with can.Bus(interface="slcan", channel=port, bitrate=1_000_000) as bus, LegNetwork(bus) as legs:
        legs.preoperational_nodes(); legs.check_devices()   # start-up configuration by SDO, read back
        legs.start_nodes(); legs.wait_nmt_state(NMTState.OPERATIONAL, 1.0)
        legs.configure_drive_watchdog(300); legs.start_heartbeat(0.1)   # drives fault if the host falls silent
        legs.enable()                                    # CiA 408: INIT -> DISABLED -> HOLD -> ACTIVE, checked
        beat = legs.take_heartbeat()                     # from now on the loop sends it with its SYNC
        while running:
            t = legs.send_sync([beat[:2]] if due else ())  # time.monotonic_ns() of the SYNC
            r = legs.wait_fresh(t, timeout_s=0.0015)     # all six readings sampled on that SYNC, or StaleReadingError
            legs.send_setpoints(next_readings_mm)        # set-points in sensor-reading mm
            legs.check_health(max_heartbeat_age_s=0.35)  # HeartbeatLost / NodeFault

The cyclic PDOs use the thin codecs of `drivers.canopen.protocol` and `.drive_layout` straight over python-can (~1.3 µs
per received TPDO, ~8.5 µs through canopen's PDO maps: benchmarks/bench_can.py); the loop sends a cycle's SYNC and
set-points in one batch (`send_cycle`). Errors in callbacks are logged and counted; `check_health()` raises BusError
for any new error frame, receive or handler failure since the previous check, or a receive thread not running.
"""

from __future__ import annotations

import dataclasses
import logging
import struct
import time
from collections.abc import Sequence

import can
import canopen
from numpy.typing import ArrayLike

from drivers.can import MultiBusNetwork
from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.drive_layout import renumbered
from drivers.canopen.drives import DriveBank
from drivers.canopen.encoders import NEVER, EncoderBank, LegReadings, Readings, fresh_graces
from drivers.canopen.health import (
    Counts,
    EmcyMonitor,
    NetworkHealth,
    NodeHealth,
    link_counts,
    nmt_state,
    nodes_well,
    raise_for,
)
from drivers.canopen.nmt import NodeManager
from drivers.canopen.rig import Rig, default_rig, frame_routes
from drivers.canopen.startup import check_devices
from drivers.errors import NodeFault, NodeStateError

logger = logging.getLogger(__name__)
DRIVE_STEP_S = 1.0  # how long one step of the drive state machine may take
HOLD_SDO_S = 0.1  # how long a controlled stop waits for the drives to take their hold set-points
STARTUP_FRAMES = 20_000  # frames of the start-up kept for the log

__all__ = ["LegNetwork", "LegReadings", "NetworkHealth", "NodeHealth", "Readings"]


class LegNetwork(MultiBusNetwork):
    """The six encoders and six drives on the bus (or buses) the caller owns; see the module docstring."""

    def __init__(self, bus: can.BusABC | Sequence[can.BusABC], *, encoder_ids: Sequence[int] | None = None,
                 drive_ids: Sequence[int] | None = None, poll_s: float = 0.05,
                 use_canopen_nodes: bool = True, rig: Rig | None = None) -> None:
        self.rig = rig or default_rig()
        encoder_ids = self.rig.encoder_ids if encoder_ids is None else encoder_ids
        drive_ids = self.rig.drive_ids if drive_ids is None else drive_ids
        if len(encoder_ids) != cp.LEGS or len(drive_ids) != cp.LEGS:
            raise ValueError(f"need {cp.LEGS} encoder and {cp.LEGS} drive node ids")
        buses, names = [bus] if isinstance(bus, can.BusABC) else list(bus), [b.name for b in self.rig.buses]
        if len(buses) > 1 and len(buses) != len(names):
            raise ValueError(f"{len(buses)} CAN buses for a rig of {len(names)} ({', '.join(names)}): give one bus, "
                             "or one per bus of the rig in its order")
        separate = len(buses) > 1  # else every bus of the rig on the one given (they share its wire)
        super().__init__(buses, names if separate else ["+".join(names)], poll_s,
                         frame_routes(self.rig) if separate else None)
        self._bus_of = {n.node_id: n.bus for n in self.rig.nodes} if separate else {}
        self.encoder_ids = tuple(encoder_ids)
        self.drive_ids = tuple(drive_ids)
        self._roles = {nid: ("encoder", i + 1) for i, nid in enumerate(self.encoder_ids)}
        self._roles.update({nid: ("drive", i + 1) for i, nid in enumerate(self.drive_ids)})
        codecs = self.rig.codecs
        if self.encoder_ids != self.rig.encoder_ids:  # other node ids, same layout: TPDO1 of those ids
            codecs = tuple(dataclasses.replace(c, tpdo=dataclasses.replace(c.tpdo, cob_id=cp.TPDO1_BASE + nid))
                           for c, nid in zip(codecs, self.encoder_ids, strict=True))
        self.encoders = EncoderBank(self, self.encoder_ids, codecs, fresh_graces(self.rig),
                                    buses=[n.bus for n in self.rig.encoders] if separate else None)
        self.emcy = EmcyMonitor(self, self._roles)
        devices = {n.node_id: n.device.od for n in (*self.rig.encoders, *self.rig.drives)}
        self.management = NodeManager(self, {nid: role for nid, (role, _) in self._roles.items()},
                                      use_canopen_nodes=use_canopen_nodes, on_bootup=self.emcy.clear,
                                      devices=devices)
        drive_codecs = self.rig.drive_codecs
        if self.drive_ids != self.rig.drive_ids:  # other node ids, same layout: the pre-defined PDO COB-IDs
            drive_codecs = tuple(renumbered(c, old, new) for c, old, new in
                                 zip(drive_codecs, self.rig.drive_ids, self.drive_ids, strict=True))
        self.drives = DriveBank(self, self.drive_ids, drive_codecs,
                                self.management.sdo_read if use_canopen_nodes else None)
        self._checked: dict[str, Counts] = {}  # per bus: error frames, receive errors, callback errors
        self.wait_scale = 1.0  # the drive steps' and the hold set-points' waits, this many times longer

    @property
    def nmt(self) -> canopen.nmt.NmtMaster:
        """canopen's NMT master on this network."""
        return self.management.nmt

    @property
    def nodes(self) -> dict[int, canopen.RemoteNode]:
        """canopen's RemoteNode (SDO client, EDS object dictionary) of each node id; empty after close()."""
        return self.management.nodes

    # --- life cycle -------------------------------------------------------------------------------------

    def record_startup(self, max_frames: int = STARTUP_FRAMES) -> None:
        """Keep the frames from now on (at most `max_frames`) until `take_startup_frames`: the start-up's SDO
        exchange, for the log that opens after it."""
        self._startup: list[tuple[str, int, bytes, int]] | None = []

        def keep(direction: str, can_id: int, data: bytes, t_ns: int) -> None:
            if (frames := self._startup) is not None and len(frames) < max_frames:
                frames.append((direction, can_id, data, t_ns))

        self._startup_tap = keep  # removed when the frames are taken
        self.add_frame_tap(keep)

    def take_startup_frames(self) -> list[tuple[str, int, bytes, int]]:
        """The frames kept since `record_startup` (direction, CAN id, data, ns); keeping stops."""
        frames, self._startup = getattr(self, "_startup", None) or [], None
        self.remove_frame_tap(getattr(self, "_startup_tap", None))  # type: ignore[arg-type]  # None: none added
        return frames

    def start(self) -> LegNetwork:
        """Start the receive thread (idempotent)."""
        self.start_receiving()
        return self

    def close(self) -> None:
        """Stop the controller heartbeat and the receive thread; the bus stays open (it belongs to the caller)."""
        self.management.stop_heartbeat()
        self.stop_receiving()
        self.management.close()

    def __enter__(self) -> LegNetwork:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- cyclic exchange --------------------------------------------------------------------------------

    def send_sync(self, extra: Sequence[tuple[int, bytes]] = ()) -> int:
        """Send a SYNC, then `extra` (the loop's heartbeat) in one batch; the SYNC's monotonic ns (for `wait_fresh`)."""
        return self.send_cycle(extra=extra)

    def send_cycle(self, readings_mm: ArrayLike | None = None, extra: Sequence[tuple[int, bytes]] = ()) -> int:
        """One batch (a write per bus): SYNC, `extra`, the set-points if given (mm); the SYNC's monotonic ns."""
        setpoints = [] if readings_mm is None else self.drives.setpoint_frames(readings_mm)  # type: ignore[arg-type]
        now = time.monotonic_ns()
        self.send_messages([(cp.SYNC_ID, b""), *extra, *setpoints])
        if readings_mm is not None:
            self.encoders.note_setpoints(readings_mm)
        return now

    def latest_readings(self, max_age_s: float | None = None) -> LegReadings:
        """The latest readings (6,) mm with reception times and ages; StaleReadingError if older than max_age_s."""
        return self.encoders.latest(max_age_s)

    def wait_fresh(self, since_ns: int, timeout_s: float) -> LegReadings:
        """Wait until all six encoders sent a fresh reading at or after `since_ns`; StaleReadingError on timeout."""
        return self.encoders.wait_fresh(since_ns, timeout_s)

    def sync_and_wait(self, timeout_s: float = 0.002) -> LegReadings:
        return self.encoders.wait_fresh(self.send_sync(), timeout_s)  # SYNC, then the readings it triggered

    def send_setpoints(self, readings_mm: ArrayLike) -> None:
        """Send six position set-points in sensor-reading mm (drives follow them only when ACTIVE)."""
        self.drives.send_setpoints(readings_mm)  # type: ignore[arg-type]  # a (6,) array or sequence
        self.encoders.note_setpoints(readings_mm)

    # --- drive states -----------------------------------------------------------------------------------

    def _readings_now(self) -> list[float]:
        """The latest encoder readings (mm; nan where none yet): the set-point a state change carries."""
        return [float(v) for v in self.encoders.latest().readings_mm]

    def send_held(self) -> None:
        """The drives' RPDOs again as last sent, while the loop commands nothing (DriveBank.send_held)."""
        self.drives.send_held()

    def send_control(self, control_word: int, legs: Sequence[int] | None = None) -> None:
        """Send a control word (0x6040) to the drives of `legs` (1-based; default all six) in their RPDOs, with
        the last set-point sent (else the drive's actual position)."""
        self.drives.send_control(control_word, legs)

    def set_drive_state(self, state: c408.DeviceState, timeout_s: float = DRIVE_STEP_S,
                        legs: Sequence[int] | None = None) -> None:
        """Step the drives to `state` (INIT, DISABLED, HOLD or ACTIVE), checking the status word at each step
        (drivers.canopen.drives.DriveBank.set_state); NodeFault, or NodeStateError naming the leg."""
        self.drives.set_state(state, timeout_s, legs, self._readings_now())

    def enable(self) -> None:
        """Drives to ACTIVE step by step (through HOLD: the hold set-point first), set-points at the readings."""
        self._write_hold_setpoints(readings := self._readings_now())
        self.drives.set_state(c408.DeviceState.ACTIVE, DRIVE_STEP_S * self.wait_scale, None, readings)

    def _write_hold_setpoints(self, readings: Sequence[float]) -> None:
        """0x6614:1 of every drive at `readings` (mm; nan: left as it is), by SDO to all drives at once."""
        writes = [(nid, c408.OD_AXIS_HOLD, 1, struct.pack("<i", codec.counts(r)))
                  for nid, codec, r in zip(self.drive_ids, self.drives.codecs, readings, strict=True) if r == r]
        for line in self.management.download_many(writes, HOLD_SDO_S * self.wait_scale):
            logger.error("hold set-point not written: %s; that drive holds its previous hold set-point", line)

    def hold(self) -> None:
        """A controlled stop: the hold set-point 0x6614:1 at the last set-point sent (the target the drive was
        following: bumpless, and never a reading that may be the fault; else its actual position), by SDO to all
        drives at once, then HOLD: the drives hold it, hydraulics on, and ignore the bus set-points."""
        targets = self.drives.current_setpoints()
        self._write_hold_setpoints(targets)
        self.drives.send_control(c408.CONTROL_WORDS[c408.DeviceState.HOLD], None, targets)

    def disable(self) -> None:
        """Drives to DISABLED: valves in their fail-safe position."""
        self.drives.send_control(c408.CONTROL_WORDS[c408.DeviceState.DISABLED])

    def reset_faults(self) -> None:
        """Reset the drives' faults (the fault's pattern, then with R set), then DISABLED."""
        self.drives.reset_faults()
        self.drives.send_control(c408.CONTROL_WORDS[c408.DeviceState.DISABLED])

    def reset_watchdog_faults(self) -> list[int]:
        """At start-up: reset the drives faulted on a lost heartbeat (DriveBank.reset_watchdog_faults); their legs."""
        return self.drives.reset_watchdog_faults()

    def drive_states(self) -> list[c408.DeviceState | None]:
        """The last reported state of each of the six drives (None before its first status TPDO)."""
        return self.drives.states()

    def wait_drive_state(self, state: c408.DeviceState, timeout_s: float, legs: Sequence[int] | None = None) -> None:
        """Wait until the status TPDOs of `legs` (1-based, default all) report `state`.

        NodeFault if one of them reports a fault state (unless one is awaited), NodeStateError on timeout.
        """
        self.drives.wait_state(state, timeout_s, legs)

    def watchdog_tripped(self) -> list[int]:
        """Legs (1-based) whose drive faulted as the controller's heartbeat stopped (EMCY 0x8130 active, or a fault)."""
        last, active, _ = self.emcy.snapshot()
        states = self.drives.states()
        return [leg for leg, (nid, state) in enumerate(zip(self.drive_ids, states, strict=True), 1)
                if (active[nid] or (state is not None and state.fault))
                and getattr(last[nid], "code", None) == cp.EMCY_HEARTBEAT_CONSUMER]

    # --- NMT, SDO, heartbeats, watchdog -------------------------------------------------------------------

    def start_nodes(self) -> None:
        """NMT start all nodes (OPERATIONAL: PDOs flow)."""
        self.management.set_state("OPERATIONAL")

    def stop_nodes(self) -> None:
        """NMT stop all nodes (STOPPED: only heartbeats and NMT)."""
        self.management.set_state("STOPPED")

    def preoperational_nodes(self) -> None:
        """NMT pre-operational all nodes (SDO yes, PDO no)."""
        self.management.set_state("PRE-OPERATIONAL")

    def reset_nodes(self) -> None:
        """NMT reset all nodes; they boot up to PRE-OPERATIONAL (and forget their watchdog: 0x1016 off)."""
        self.management.set_state("RESET")

    def wait_nmt_state(self, state: cp.NMTState, timeout_s: float) -> None:
        """Wait until every node's heartbeat reports `state`; NodeStateError naming the others on timeout.

        A node that answers SDO but produces no heartbeat (0x1017 = 0, as many drives ship) gets the producer
        heartbeat time HEARTBEAT_MS first (logged): the supervision needs it.
        """
        deadline = time.monotonic() + timeout_s
        try:
            self.management.wait_state(state, min(timeout_s, 3 * cp.HEARTBEAT_MS / 1000))
            return
        except NodeStateError:
            if not self.management.nodes:
                raise
        _, states = self.management.heartbeats()
        for nid, code in states.items():
            if code is not None and code != cp.NMTState.BOOTUP:
                continue
            try:
                if int.from_bytes(self.management.sdo_read(nid, cp.OD_HEARTBEAT_TIME), "little") == 0:
                    self.management.sdo_write(nid, cp.OD_HEARTBEAT_TIME, 0, struct.pack("<H", cp.HEARTBEAT_MS))
                    logger.info("node 0x%02X produced no heartbeat (0x1017 = 0): set to %d ms", nid,
                                cp.HEARTBEAT_MS)
            except NodeFault:
                continue  # not there: the wait below names it
        self.management.wait_state(state, max(0.0, deadline - time.monotonic()))

    def sdo_read(self, node_id: int, index: int, subindex: int = 0) -> bytes:
        """Read an object over SDO (canopen client); NodeFault if the node does not answer."""
        return self.management.sdo_read(node_id, index, subindex)

    def set_sdo_timeout(self, timeout_s: float, wait_scale: float = 1.0) -> None:
        """Each SDO answer's wait (canopen's default 0.3 s), the drive steps' and hold set-points' `wait_scale`x."""
        self.management.set_sdo_timeout(timeout_s)
        self.wait_scale = wait_scale

    def sdo_write(self, node_id: int, index: int, subindex: int, data: bytes) -> None:
        """Write an object over SDO (canopen client); NodeFault if the node refuses or does not answer."""
        self.management.sdo_write(node_id, index, subindex, data)

    def set_heartbeat_time(self, ms: int) -> None:
        """Set the producer heartbeat time (0x1017) of all twelve nodes over SDO."""
        for nid in self._roles:
            self.management.sdo_write(nid, cp.OD_HEARTBEAT_TIME, 0, struct.pack("<H", ms))

    def device_name(self, node_id: int) -> str:
        """The manufacturer device name (0x1008) of a node, over SDO."""
        return self.management.sdo_read(node_id, cp.OD_DEVICE_NAME).decode("ascii", "replace")

    def start_heartbeat(self, period_s: float = cp.HEARTBEAT_MS / 1000) -> None:
        """Send the controller heartbeat (0x77F, OPERATIONAL) every `period_s` s from a thread; close() stops it."""
        self.management.start_heartbeat(period_s)

    def stop_heartbeat(self) -> None:
        """Stop the controller heartbeat: drives with a watchdog go to HOLD after its timeout."""
        self.management.stop_heartbeat()

    def take_heartbeat(self) -> tuple[int, bytes, float] | None:
        """The loop sends the heartbeat, with its SYNC, from now on: (CAN id, data, period s) or None."""
        return self.management.take_heartbeat()

    def give_back_heartbeat(self) -> None:
        """The loop has ended: the heartbeat thread beats again (if the loop had taken it)."""
        self.management.give_back_heartbeat()

    def check_devices(self, strokes_mm: Sequence[tuple[float, float]] | None = None) -> None:
        """The start-up check (drivers.canopen.startup): configure each node's TPDO by SDO where allowed, read everything
        back and compare with the device files and the rig file; StartupCheckError with one line per mismatch.
        Nodes must be PRE-OPERATIONAL (PDO configuration is refused while OPERATIONAL)."""
        check_devices(self.management, self.rig, strokes_mm)

    def configure_drive_watchdog(self, timeout_ms: int) -> None:
        """Six drives consume the controller heartbeat with `timeout_ms` ms (0x1016:1; 0 = off), read back.

        ConfigMismatch (node, index:subindex, expected, found) if a drive kept another value, NodeFault if one
        does not answer. Call it after every NMT reset (a reset turns the watchdog off) and before enable().
        """
        self.management.configure_watchdog(self.drive_ids, timeout_ms)

    # --- health -------------------------------------------------------------------------------------------

    def health(self) -> NetworkHealth:
        """Heartbeat age, NMT state, EMCY and drive state of every node, plus the error counters."""
        now = time.monotonic_ns()
        beats, states = self.management.heartbeats()
        last, active, count = self.emcy.snapshot()
        words = dict(zip(self.drive_ids, self.drives.status_words(), strict=True))
        nodes = []
        for nid, (role, leg) in self._roles.items():
            word = words.get(nid)
            nodes.append(NodeHealth(
                node_id=nid, role=role, leg=leg, nmt_state=nmt_state(states[nid]),
                heartbeat_age_s=float("inf") if beats[nid] == NEVER else (now - beats[nid]) / 1e9,
                emcy_active=active[nid], last_emcy=last[nid], emcy_count=count[nid],
                drive_state=None if word is None else c408.state_of(word), status_word=word,
                bus=self._bus_of.get(nid, "")))
        links = self.link_health()
        return NetworkHealth(tuple(nodes), sum(k.frames for k in links), sum(k.receive_errors for k in links),
                             sum(k.callback_errors for k in links), sum(k.protocol_errors for k in links),
                             next((k.last_error for k in links if k.last_error), ""),
                             sum(k.error_frames for k in links), all(k.alive for k in links), links)

    def check_health(self, max_heartbeat_age_s: float = 0.35) -> None:
        """Raise BusError (error frames, receive or handler failures since the last check, receive thread not
        running), else HeartbeatLost or NodeFault for the first node that lost its heartbeat or reports a fault."""
        if self.receiver_ok() and self.error_counts() == self._checked and nodes_well(
                self.management.heartbeats()[0].values(), self.emcy.snapshot()[1].values(), self.drives.states(),
                max_heartbeat_age_s):
            return  # the loop's case: no snapshot built (`health()` takes ~0.2 ms for twelve nodes)
        health = self.health()
        try:
            raise_for(health, self._checked, max_heartbeat_age_s, self.receiver_died)
        finally:
            self._checked = link_counts(health)
