"""The rig file: which node id, device file and position object each leg's encoder and drive has.

Protocol-level (host and simulator read the same file). A TOML file with a `[rig]` table (it may sit in a
geometry TOML or beside it):

    [rig]
    name = "CiA 406 linear sensors"
    [rig.encoder]                      # defaults for the six encoders; any key may be set per leg too
    device = "cia406-linear.eds"       # relative to this file, else a shipped drivers/canopen/eds/ file
    position = "0x6020:1"              # the object that carries the position
    # mm_per_count = 0.001             # default: 0x6005:1 of the device file (nm)
    # device_type = 0x00010196         # checked against 0x1000; default: the device file's
    # vendor_id / product_code / revision = ...   checked against 0x1018:1/2/3 when given
    # transmission_type = 254, event_timer_ms = 1 # written at start-up; default: the device file's
    [rig.drive]                        # CiA 408 drives; a rig file without it gets the shipped leg_drive.eds
    device = "leg_drive.eds"
    # setpoint = "0x6600:1", actual = "0x6601:1"  # the objects in the RPDO / TPDO (default: the axis position)
    # control_mode = 9                 # written to 0x6043 (9: axis position closed loop)
    # position_offset_mm = 0.0         # the drive's axis position at sensor reading 0
    # mm_per_count = 0.001             # default: the set-point's SI unit and prefix (0x6600:2/3)
    # transmission_type = 10           # of the status TPDO, written at start-up (1..240: every n-th SYNC)
    [[rig.bus]]                        # optional: the CAN buses (none: one bus "a" at 1 Mbit/s)
    name = "a"
    # bitrate = 1000000                # bit/s (default 1 Mbit/s)
    # interface = "socketcan"          # python-can interface and channel of this bus (default: the command
    # channel = "can0"                 #   line's --can-interface / --can-channel, one channel per bus)
    [[rig.leg]]                        # six of them, legs 1..6 in order
    encoder_node = 1
    drive_node = 0x11
    # bus = "a"                        # the leg's bus; encoder_bus / drive_bus per node (default: the first bus)

Paths in the file are relative to it. `default_rig()` is the layout of drivers/canopen/eds/ with node ids 1..6, 0x11..0x16.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.drive_layout import DriveCodec, drive_codec
from drivers.canopen.pdo_layout import (
    DeviceFile,
    DeviceFileError,
    EncoderCodec,
    encoder_codec,
    load_device,
    parse_object,
)

SHIPPED = Path(__file__).resolve().parent / "eds"
IDENTITY_KEYS = {"vendor_id": 1, "product_code": 2, "revision": 3}
ENCODER_KEYS = {"bus", "device", "position", "mm_per_count", "mm_s_per_count", "device_type", "transmission_type",
                "event_timer_ms", *IDENTITY_KEYS}
DRIVE_KEYS = {"bus", "device", "device_type", "setpoint", "actual", "control_mode", "position_offset_mm", "mm_per_count",
              "transmission_type", "event_timer_ms", *IDENTITY_KEYS}
DEFAULT_DEVICES = {"encoder": "leg_encoder.eds", "drive": "leg_drive.eds"}  # for a rig file that leaves one out
STATUS_TRANSMISSION_TYPE = 10  # the drives' status TPDO on every 10th SYNC unless the rig file says otherwise


BUS_KEYS = {"name", "bitrate", "interface", "channel"}
DEFAULT_BUS = "a"


class RigFileError(ValueError):
    """A rig file that cannot be used; says which key of which leg and what to write."""


@dataclass(frozen=True)
class RigBus:
    """One CAN bus of the rig: its name and bit rate (None: not given, `cp.BITRATE` or the command line's), and
    the python-can interface and channel that reach it (None: the command line's)."""

    name: str = DEFAULT_BUS
    bitrate: int | None = None
    interface: str | None = None
    channel: str | None = None

    @property
    def bitrate_bps(self) -> int:
        """The bit rate in bit/s."""
        return self.bitrate or cp.BITRATE


@dataclass(frozen=True)
class NodeSpec:
    """One node of the rig: id, role, leg (1-based), device file, what 0x1000/0x1018 must read, TPDO settings."""

    node_id: int
    role: str  # "encoder" or "drive"
    leg: int
    device: DeviceFile
    device_type: int
    identity: dict[int, int] = field(default_factory=dict)  # 0x1018 subindex -> value
    codec: EncoderCodec | None = None  # encoders only
    transmission_type: int | None = None  # what to write to 0x1800+n:2 of the TPDO the host reads
    event_timer_ms: int | None = None  # 0x1800+n:5
    drive: DriveCodec | None = None  # drives only
    control_mode: int = c408.CONTROL_MODE_AXIS_POSITION  # drives only: what to write to 0x6043
    bus: str = DEFAULT_BUS  # the name of the CAN bus the node is on


@dataclass(frozen=True)
class Rig:
    """The twelve nodes of a rig, legs 1..6 in order; `source` is the file it came from ("" = default)."""

    name: str
    encoders: tuple[NodeSpec, ...]
    drives: tuple[NodeSpec, ...]
    source: str = ""
    buses: tuple[RigBus, ...] = (RigBus(),)  # in the file's order; a file without [[rig.bus]] has one, "a"

    @property
    def nodes(self) -> tuple[NodeSpec, ...]:
        """The twelve nodes: encoders of legs 1..6, then drives."""
        return self.encoders + self.drives

    def bus_nodes(self, bus: str) -> tuple[NodeSpec, ...]:
        """The nodes on the bus named `bus`."""
        return tuple(n for n in self.nodes if n.bus == bus)

    @property
    def encoder_ids(self) -> tuple[int, ...]:
        """Node ids of the encoders of legs 1..6."""
        return tuple(n.node_id for n in self.encoders)

    @property
    def drive_ids(self) -> tuple[int, ...]:
        """Node ids of the drives of legs 1..6."""
        return tuple(n.node_id for n in self.drives)

    @property
    def drive_codecs(self) -> tuple[DriveCodec, ...]:
        """The drive codecs of legs 1..6."""
        return tuple(n.drive for n in self.drives if n.drive is not None)

    @property
    def codecs(self) -> tuple[EncoderCodec, ...]:
        """The encoder codecs of legs 1..6."""
        return tuple(n.codec for n in self.encoders if n.codec is not None)


def _device_path(name: str, folder: Path) -> Path:
    for candidate in (folder / name, SHIPPED / name):
        if candidate.is_file():
            return candidate
    raise RigFileError(f"device file {name!r} not found beside the rig file nor among the shipped ones "
                       f"({', '.join(p.name for p in sorted(SHIPPED.glob('*.eds')))}); fix its path")


def _int(value: Any, what: str) -> int:
    try:
        return int(value, 0) if isinstance(value, str) else int(value)
    except (TypeError, ValueError):
        raise RigFileError(f"{what} = {value!r}: give an integer (e.g. 0x11)") from None


def _node(settings: dict[str, Any], role: str, leg: int, node_id: int, folder: Path,
          cache: dict[tuple[Path, int], DeviceFile]) -> NodeSpec:
    where = f"rig file, leg {leg} {role}"
    path = _device_path(str(settings.get("device", DEFAULT_DEVICES[role])), folder)
    device = cache.get((path, node_id)) or load_device(path, node_id)
    cache[(path, node_id)] = device
    identity = {sub: _int(settings[k], f"{where}: {k}") for k, sub in IDENTITY_KEYS.items() if k in settings}
    device_type = _int(settings.get("device_type", device.device_type), f"{where}: device_type")
    if role == "drive":
        return _drive(settings, where, node_id, leg, device, device_type, identity)
    try:
        position = parse_object(settings.get("position", "0x6004:0"))
        scale = settings.get("mm_per_count")
        speed_scale = settings.get("mm_s_per_count")
        codec = encoder_codec(device, position, None if scale is None else float(scale),
                              mm_s_per_count=None if speed_scale is None else float(speed_scale))
    except (DeviceFileError, ValueError) as exc:
        raise RigFileError(f"{where}: {exc}") from None
    ttype = settings.get("transmission_type")
    timer = settings.get("event_timer_ms")
    return NodeSpec(node_id, role, leg, device, device_type, identity, codec,
                    None if ttype is None else _int(ttype, f"{where}: transmission_type"),
                    None if timer is None else _int(timer, f"{where}: event_timer_ms"))


def _drive(settings: dict[str, Any], where: str, node_id: int, leg: int, device: DeviceFile, device_type: int,
           identity: dict[int, int]) -> NodeSpec:
    """A drive's spec: its codec from the device file, the set-point and actual objects, mode and offset."""
    try:
        setpoint = parse_object(settings.get("setpoint", "0x6600:1"))
        actual = parse_object(settings.get("actual", "0x6601:1"))
        scale = settings.get("mm_per_count")
        codec = drive_codec(device, setpoint, actual, float(settings.get("position_offset_mm", 0.0)),
                            None if scale is None else float(scale))
    except (DeviceFileError, ValueError) as exc:
        raise RigFileError(f"{where}: {exc}") from None
    mode = _int(settings.get("control_mode", c408.CONTROL_MODE_AXIS_POSITION), f"{where}: control_mode")
    if mode not in c408.CONTROL_MODES:
        raise RigFileError(f"{where}: control_mode = {mode} is not a CiA 408 control mode; choose one of "
                           f"{', '.join(f'{k} ({v})' for k, v in c408.CONTROL_MODES.items())}")
    timer = settings.get("event_timer_ms")
    return NodeSpec(node_id, "drive", leg, device, device_type, identity,
                    transmission_type=_int(settings.get("transmission_type", STATUS_TRANSMISSION_TYPE),
                                           f"{where}: transmission_type"),
                    event_timer_ms=None if timer is None else _int(timer, f"{where}: event_timer_ms"),
                    drive=codec, control_mode=mode)


def build_rig(table: dict[str, Any], folder: Path, source: str = "") -> Rig:
    """A Rig from the `[rig]` table of a TOML file (paths relative to `folder`)."""
    defaults = {"encoder": dict(table.get("encoder", {})), "drive": dict(table.get("drive", {}))}
    legs = table.get("leg")
    if not isinstance(legs, list) or len(legs) != cp.LEGS:
        raise RigFileError(f"rig file needs {cp.LEGS} [[rig.leg]] tables (legs 1..6 in order), "
                           f"found {len(legs) if isinstance(legs, list) else 0}")
    file = f"rig file {source}" if source else "rig file"
    buses = _buses(table.get("bus"), file)
    cache: dict[tuple[Path, int], DeviceFile] = {}
    encoders: list[NodeSpec] = []
    drives: list[NodeSpec] = []
    for leg, entry in enumerate(legs, 1):
        for role, keys, out in (("encoder", ENCODER_KEYS, encoders), ("drive", DRIVE_KEYS, drives)):
            settings = dict(defaults[role])
            if "bus" in entry:
                settings["bus"] = entry["bus"]
            settings.update({k[len(role) + 1:]: v for k, v in entry.items() if k.startswith(role + "_")})
            node_key = "node"
            if node_key not in settings:
                raise RigFileError(f"rig file, leg {leg}: no {role}_node; give the node id (1..127)")
            node_id = _int(settings.pop(node_key), f"rig file, leg {leg}: {role}_node")
            unknown = set(settings) - keys
            if unknown:
                raise RigFileError(f"rig file, leg {leg} {role}: unknown keys {', '.join(sorted(unknown))}; "
                                   f"known: {', '.join(sorted(keys))}")
            bus_name = _node_bus(settings.pop("bus", buses[0].name), buses, file, _bus_key(entry, role, leg, defaults))
            out.append(dataclasses.replace(_node(settings, role, leg, node_id, folder, cache), bus=bus_name))
    ids = [n.node_id for n in encoders + drives]
    if len(set(ids)) != len(ids) or not all(1 <= i <= 0x7E for i in ids):
        raise RigFileError(f"rig file: node ids {ids} must be distinct and within 1..126 (0x7F is the controller)")
    used = {n.bus for n in encoders + drives}
    for number, rig_bus in enumerate(buses, 1):
        if rig_bus.name not in used:
            raise RigFileError(f"{file}: [[rig.bus]] {number} (name = \"{rig_bus.name}\") has no nodes. Fix: put "
                               f"legs on it with bus = \"{rig_bus.name}\" in their [[rig.leg]] tables, or remove it")
    return Rig(str(table.get("name", "")), tuple(encoders), tuple(drives), source, buses)


def _buses(entries: Any, file: str) -> tuple[RigBus, ...]:
    """The [[rig.bus]] tables (none: one bus "a"); RigFileError naming the table and key to fix."""
    if entries is None:
        return (RigBus(),)
    if not isinstance(entries, list) or not entries:
        raise RigFileError(f"{file}: rig.bus must be an array of tables. Fix: write each bus as [[rig.bus]] with "
                           f"name = \"a\" (and bitrate = 1000000)")
    out: list[RigBus] = []
    for number, entry in enumerate(entries, 1):
        where = f"{file}: [[rig.bus]] {number}"
        unknown = set(entry) - BUS_KEYS
        if unknown:
            raise RigFileError(f"{where}: unknown keys {', '.join(sorted(unknown))}. Fix: use "
                               f"{', '.join(sorted(BUS_KEYS))}")
        name = entry.get("name")
        if not isinstance(name, str) or not name.strip():
            raise RigFileError(f"{where}: no name. Fix: give it one, e.g. name = \"{chr(ord('a') + number - 1)}\"")
        if name in (b.name for b in out):
            raise RigFileError(f"{where}: name = \"{name}\" is taken by an earlier bus. Fix: give each bus its own "
                               "name")
        bitrate = entry.get("bitrate")
        if bitrate is not None:
            bitrate = _int(bitrate, f"{where}: bitrate")
            if not 10_000 <= bitrate <= cp.BITRATE:
                raise RigFileError(f"{where}: bitrate = {bitrate} is not a classic CAN bit rate. Fix: give bit/s "
                                   "within 10000..1000000, e.g. 1000000")
        reach = {key: entry.get(key) for key in ("interface", "channel")}
        for key, value in reach.items():
            if value is not None and (not isinstance(value, str) or not value.strip() or "," in value):
                raise RigFileError(f"{where}: {key} = {value!r}. Fix: give the python-can {key} as a string without "
                                   f"commas, e.g. {key} = \"{'socketcan' if key == 'interface' else 'can0'}\"")
        out.append(RigBus(name, bitrate, reach["interface"], reach["channel"]))
    return tuple(out)


def _bus_key(entry: dict[str, Any], role: str, leg: int, defaults: dict[str, dict[str, Any]]) -> str:
    """Where the bus of a node was given, for an error message."""
    if f"{role}_bus" in entry:
        return f"[[rig.leg]] {leg} {role}_bus"
    if "bus" in entry:
        return f"[[rig.leg]] {leg} bus"
    return f"[rig.{role}] bus" if "bus" in defaults[role] else f"leg {leg} {role}"


def _node_bus(name: Any, buses: tuple[RigBus, ...], file: str, key: str) -> str:
    names = [b.name for b in buses]
    if name not in names:
        raise RigFileError(f"{file}: {key} = {name!r} is not a bus of the file (buses: {', '.join(names)}). Fix: "
                           f"add [[rig.bus]] name = \"{name}\", or give one of {', '.join(names)}")
    return str(name)


def frame_routes(rig: Rig) -> list[tuple[int, ...]]:
    """For each 11-bit CAN id, the indices (into `rig.buses`) of the buses it goes out on: a PDO COB-ID of a node on
    that node's bus; else an id whose low 7 bits are a node's (its SDO, heartbeat, EMCY, pre-defined PDOs) on the
    node's bus; NMT, SYNC and every other id (the controller's heartbeat 0x77F) on every bus."""
    index = {b.name: k for k, b in enumerate(rig.buses)}
    every = tuple(range(len(rig.buses)))
    nodes = {n.node_id: index[n.bus] for n in rig.nodes}
    pdos: dict[int, int] = {}
    for n in rig.nodes:
        cobs = [n.codec.tpdo.cob_id] if n.codec is not None else []
        if n.drive is not None:
            cobs += [n.drive.tpdo.cob_id, *(r.pdo.cob_id for r in n.drive.rx)]
        pdos.update(dict.fromkeys(cobs, index[n.bus]))
    out: list[tuple[int, ...]] = []
    for can_id in range(0x800):
        if can_id in pdos:
            out.append((pdos[can_id],))
        elif can_id not in (cp.NMT_ID, cp.SYNC_ID) and can_id & 0x7F in nodes:
            out.append((nodes[can_id & 0x7F],))
        else:
            out.append(every)
    return out


def load_rig(path: str | Path) -> Rig:
    """The rig described by the `[rig]` table of a TOML file; RigFileError (or DeviceFileError) saying what to fix."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RigFileError(f"cannot read rig file {path}: {exc}") from exc
    if "rig" not in data:
        raise RigFileError(f"{path} has no [rig] table; see docs/can-protocol.md, 'Bringing your own devices'")
    try:
        return build_rig(data["rig"], path.resolve().parent, str(path))
    except RigFileError as exc:
        raise RigFileError(with_line(str(exc), str(path), text)) from None


_WHERE = re.compile(r"(\[\[rig\.(?:leg|bus)\]\] (\d+)|\[rig\.(?:encoder|drive)\])(?: (\w+) =)?")


def with_line(message: str, source: str, text: str) -> str:
    """`message` with the line of the table (and key) it names after the file's name: "rig file R.toml, line 12:"."""
    head = f"rig file {source}: "
    match = _WHERE.search(message)
    if not message.startswith(head) or match is None:
        return message
    header = match.group(1).rsplit(" ", 1)[0] if match.group(2) else match.group(1)
    lines = text.splitlines()
    starts = [k for k, line in enumerate(lines) if line.strip().split("#")[0].strip() == header]
    nth = int(match.group(2)) - 1 if match.group(2) else 0
    if nth >= len(starts):
        return message
    line = starts[nth]
    key = match.group(3)
    for k in range(line + 1, len(lines)):
        stripped = lines[k].strip()
        if stripped.startswith("["):
            break
        if key and stripped.split("=")[0].strip() == key:
            line = k
            break
    return f"rig file {source}, line {line + 1}: {message[len(head):]}"


@functools.cache
def _our_rig() -> Rig:
    return default_rig(SHIPPED / "leg_encoder.eds", "0x6004:0")


def default_rig(encoder_device: str | Path | None = None, position: str | None = None) -> Rig:
    """Our own legs (drivers/canopen/eds/), or six encoders of another device file with `position` (default: guessed)."""
    if encoder_device is None:
        return _our_rig()
    encoder: dict[str, Any] = {"device": str(encoder_device or SHIPPED / "leg_encoder.eds")}
    if position is None and encoder_device is not None:
        device = load_device(_device_path(str(encoder_device), Path.cwd()), 1)
        for candidate in ((0x6004, 0), (0x6020, 1)):
            if any(t.slot(*candidate) is not None for t in device.tpdos):
                position = f"0x{candidate[0]:04X}:{candidate[1]}"
                break
    if position is not None:
        encoder["position"] = position
    legs = [{"encoder_node": e, "drive_node": d} for e, d in zip(cp.ENCODER_NODE_IDS, cp.DRIVE_NODE_IDS, strict=True)]
    table = {"name": "default", "encoder": encoder, "drive": {"device": str(SHIPPED / "leg_drive.eds")}, "leg": legs}
    return build_rig(table, Path.cwd())
