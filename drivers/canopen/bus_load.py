"""The bus budget: the load of each CAN bus of a rig, from the frames its nodes send once the start-up is done.

Protocol-level, pure. Frame length (classic CAN 2.0A, 11-bit id, n data bytes; `protocol.frame_bits`, the one
convention of the project): 47 + 8n bits including the 3-bit intermission, plus at most ⌊(34 + 8n − 1)/4⌋ stuff
bits (worst case over SOF..CRC). Counted per bus (docs/can-protocol.md, "Bus load"):

- SYNC (0 bytes) once a cycle, and the controller's heartbeat (1 byte), on every bus;
- each encoder's position TPDO as the start-up configures it (its mapping with dummy entries, the rig file's
  transmission type or event timer), and every other valid TPDO of its device file at the file's settings;
- each drive's RPDOs of control word and set-point, every cycle (a CiA 408 drive takes both in every cycle),
  and its status TPDO at the rig's transmission type (every n-th SYNC) or event timer;
- each node's heartbeat at its producer time (0x1017: what the start-up writes, else the file's).

Left out: SDO, NMT and EMCY (start-up and faults, not the steady state), and event-driven TPDOs without an
event timer (sent on change only).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from drivers.canopen import protocol as cp
from drivers.canopen.pdo_layout import SYNC_TYPES, Tpdo
from drivers.canopen.rig import NodeSpec, Rig
from drivers.errors import DriverError

DEFAULT_BUDGET_PCT = 70.0
CONTROLLER_HEARTBEAT_ID = cp.HEARTBEAT_BASE + cp.CONTROLLER_NODE_ID


class BusBudgetError(DriverError):
    """A rate that puts a bus over its load budget; the one line names the bus, its load and the fixes."""


@dataclass(frozen=True)
class FrameRate:
    """One stream of frames on a bus: what it is, its CAN id, data bytes, and how often (per cycle, per second)."""

    kind: str  # "SYNC", "encoder TPDO1", "drive RPDO1", "drive status TPDO1", "heartbeat", ...
    node: str  # "leg 1 encoder", "controller", "" (SYNC)
    can_id: int
    dlc: int
    per_cycle: float = 0.0
    per_second: float = 0.0

    def frames_per_s(self, rate_hz: float) -> float:
        """Frames per second at the loop rate `rate_hz`."""
        return self.per_cycle * rate_hz + self.per_second

    def bits_per_s(self, rate_hz: float, worst_case_stuffing: bool = True) -> float:
        """Bits per second on the wire at the loop rate `rate_hz`."""
        return cp.frame_bits(self.dlc, worst_case_stuffing) * self.frames_per_s(rate_hz)


@dataclass(frozen=True)
class BusLoad:
    """The load of one bus at a loop rate: its frames and the share of its bit time they take."""

    bus: str
    bitrate: int
    rate_hz: float
    frames: tuple[FrameRate, ...]

    def bits_per_s(self, rate_hz: float | None = None, worst_case_stuffing: bool = True) -> float:
        """Bits per second of all frames (at `rate_hz`, default this load's rate)."""
        rate = self.rate_hz if rate_hz is None else rate_hz
        return sum(f.bits_per_s(rate, worst_case_stuffing) for f in self.frames)

    @property
    def percent(self) -> float:
        """Worst-case load in % of the bit rate."""
        return 100.0 * self.bits_per_s() / self.bitrate

    @property
    def percent_no_stuffing(self) -> float:
        """Load in % without stuff bits (the best case)."""
        return 100.0 * self.bits_per_s(worst_case_stuffing=False) / self.bitrate

    @property
    def bits_per_cycle(self) -> float:
        """Worst-case bits of the frames that come once per cycle (or every n-th)."""
        return sum(cp.frame_bits(f.dlc) * f.per_cycle for f in self.frames)

    def max_rate_hz(self, budget_pct: float) -> float:
        """The highest loop rate at which this bus stays within `budget_pct` (0 if its timed frames alone exceed it)."""
        fixed = sum(cp.frame_bits(f.dlc) * f.per_second for f in self.frames)
        per_cycle = self.bits_per_cycle
        room = budget_pct / 100.0 * self.bitrate - fixed
        return max(0.0, room / per_cycle) if per_cycle > 0 else float("inf")

    def table(self) -> list[tuple[str, int, int, float, float]]:
        """(kind, data bytes, frames, frames/s, worst-case bit/s) per kind of frame, in bus order."""
        rows: dict[tuple[str, int], list[float]] = {}
        for frame in self.frames:
            row = rows.setdefault((frame.kind, frame.dlc), [0, 0.0, 0.0])
            row[0] += 1
            row[1] += frame.frames_per_s(self.rate_hz)
            row[2] += frame.bits_per_s(self.rate_hz)
        return [(kind, dlc, int(n), per_s, bits) for (kind, dlc), (n, per_s, bits) in rows.items()]


def tpdo_rate(transmission_type: int, event_timer_ms: int) -> tuple[float, float]:
    """(per cycle, per second) of a TPDO: type 1..240 every n-th SYNC, 0 (acyclic) at most every SYNC,
    254/255 on the event timer (0: on change only, not counted), 252/253 on request only."""
    if transmission_type in SYNC_TYPES:
        return 1.0 / transmission_type, 0.0
    if transmission_type == 0:
        return 1.0, 0.0
    if transmission_type in (254, 255) and event_timer_ms > 0:
        return 0.0, 1000.0 / event_timer_ms
    return 0.0, 0.0


def _tpdo(kind: str, node: str, pdo: Tpdo, transmission_type: int, event_timer_ms: int) -> FrameRate:
    per_cycle, per_second = tpdo_rate(transmission_type, event_timer_ms)
    return FrameRate(f"{kind} TPDO{pdo.number}", node, pdo.cob_id, pdo.size, per_cycle, per_second)


def heartbeat_ms(node: NodeSpec) -> int:
    """The producer heartbeat time a node has after the start-up: drives get HEARTBEAT_MS written, a node whose
    file has 0x1017 = 0 gets it too (drivers.canopen.legs), others keep their file's."""
    if node.role == "drive":
        return cp.HEARTBEAT_MS
    return node.device.value(cp.OD_HEARTBEAT_TIME) or cp.HEARTBEAT_MS


def node_frames(node: NodeSpec) -> list[FrameRate]:
    """The steady-state frames of one node: its configured PDOs, its other valid TPDOs, its heartbeat."""
    name = f"leg {node.leg} {node.role}"
    out: list[FrameRate] = []
    main: Tpdo | None = None
    if node.drive is not None:
        for rx in node.drive.rx:
            out.append(FrameRate(f"drive RPDO{rx.pdo.number}", name, rx.pdo.cob_id, rx.pdo.size, 1.0))
        main = node.drive.tpdo
    elif node.codec is not None:
        main = node.codec.tpdo
    if main is not None:
        ttype = main.transmission_type if node.transmission_type is None else node.transmission_type
        timer = main.event_timer_ms if node.event_timer_ms is None else node.event_timer_ms
        out.append(_tpdo("drive status" if node.drive is not None else "encoder", name, main, ttype, timer))
    for pdo in node.device.tpdos:
        if main is None or pdo.number != main.number:
            out.append(_tpdo(node.role, name, pdo, pdo.transmission_type, pdo.event_timer_ms))
    out.append(FrameRate("heartbeat", name, cp.HEARTBEAT_BASE + node.node_id, 1, 0.0, 1000.0 / heartbeat_ms(node)))
    return out


def rig_bus_loads(rig: Rig, rate_hz: float, controller_heartbeat_ms: int = cp.HEARTBEAT_MS,
                  bitrates: dict[str, int] | None = None) -> tuple[BusLoad, ...]:
    """The load of each bus of `rig` at `rate_hz`, in the rig file's bus order; `bitrates` overrides by name."""
    out = []
    for bus in rig.buses:
        frames = [FrameRate("SYNC", "", cp.SYNC_ID, 0, 1.0)]
        for node in sorted(rig.bus_nodes(bus.name), key=lambda n: n.node_id):
            frames += node_frames(node)
        frames.sort(key=lambda f: f.kind == "heartbeat")  # stable: SYNC and PDOs by node id, then heartbeats
        if controller_heartbeat_ms > 0:
            frames.append(FrameRate("heartbeat", "controller", CONTROLLER_HEARTBEAT_ID, 1, 0.0,
                                    1000.0 / controller_heartbeat_ms))
        bitrate = (bitrates or {}).get(bus.name) or bus.bitrate_bps
        out.append(BusLoad(bus.name, bitrate, rate_hz, tuple(frames)))
    return tuple(out)


def describe_loads(loads: Sequence[BusLoad], rig: Rig) -> list[str]:
    """Lines that print the load of each bus: the total, then one line per kind of frame."""
    lines = []
    for load in loads:
        legs = sorted({n.leg for n in rig.bus_nodes(load.bus)})
        lines.append(f"bus {load.bus} ({load.bitrate / 1000:g} kbit/s, legs {', '.join(map(str, legs))}): "
                     f"{load.percent:.1f} % worst case, {load.percent_no_stuffing:.1f} % without stuff bits "
                     f"at {load.rate_hz:g} Hz")
        for kind, dlc, n, per_s, bits in load.table():
            lines.append(f"  {n:2d} x {kind:<20s} {dlc} bytes {cp.frame_bits(dlc):4d} bits  {per_s:8.1f} frames/s "
                         f"{bits / 1000:8.1f} kbit/s")
    return lines


def over_budget(loads: Iterable[BusLoad], budget_pct: float) -> list[BusLoad]:
    """The buses over `budget_pct`, the worst first."""
    return sorted((b for b in loads if b.percent > budget_pct), key=lambda b: -b.percent)


def check_budget(loads: Sequence[BusLoad], budget_pct: float = DEFAULT_BUDGET_PCT, rig: Rig | None = None) -> None:
    """BusBudgetError (one line: the bus, its load, the fixes) if a bus is over `budget_pct` at its rate."""
    over = over_budget(loads, budget_pct)
    if not over:
        return
    worst = over[0]
    others = "".join(f"; bus \"{b.bus}\" at {b.percent:.1f} %" for b in over[1:])
    rate = min(b.max_rate_hz(budget_pct) for b in over)
    status = ""
    if rig is not None:
        types = sorted({n.transmission_type for n in rig.bus_nodes(worst.bus)
                        if n.role == "drive" and n.transmission_type is not None and n.transmission_type in SYNC_TYPES})
        if types:
            status = f" (rig.drive.transmission_type above {types[-1]})"
    # a slower drive status is a fix only if the bus fits without it (the set-points and readings alone may not)
    rest_bits = sum(f.bits_per_s(worst.rate_hz) for f in worst.frames if not f.kind.startswith("drive status"))
    fixes = [f"a lower rate (--rate {int(rate)} or less)",
             "a second bus (a [[rig.bus]] table and bus = \"...\" on some [[rig.leg]] tables)" if len(loads) < 2 else
             "another bus (one more [[rig.bus]] table, and bus = \"...\" on the legs that move to it)"]
    if 100.0 * rest_bits / worst.bitrate <= budget_pct:
        fixes.append(f"a slower drive status{status}")
    raise BusBudgetError(
        f"bus \"{worst.bus}\" would be {worst.percent:.1f} % loaded at {worst.rate_hz:g} Hz (worst-case stuffing, "
        f"{worst.bitrate / 1000:g} kbit/s), over the {budget_pct:g} % budget{others}. Fix: "
        + (", ".join(fixes[:-1]) + ", or " + fixes[-1] if len(fixes) > 2 else " or ".join(fixes)))
