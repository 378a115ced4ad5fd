"""Rig files for the bus tests: the shipped rig-ours.toml's nodes, split over the buses a test names."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def rig_text(leg_buses: Sequence[str | None] = (None,) * 6, buses: Sequence[str] | None = None,
             bitrates: dict[str, int] | None = None, drive: str = "leg_drive.eds", extra_drive: str = "") -> str:
    """A rig file of our own legs (nodes 1..6, 0x11..0x16); `leg_buses`: `bus = ...` per leg (None: no key),
    `buses`: the [[rig.bus]] tables (None: none)."""
    lines = ["[rig]", 'name = "bus test"', "[rig.encoder]", 'device = "leg_encoder.eds"', "[rig.drive]",
             f'device = "{drive}"', *([extra_drive] if extra_drive else [])]
    for name in buses or ():
        lines += ["[[rig.bus]]", f'name = "{name}"']
        if bitrates and name in bitrates:
            lines.append(f"bitrate = {bitrates[name]}")
    for leg, bus in enumerate(leg_buses, 1):
        lines += ["[[rig.leg]]", f"encoder_node = {leg}", f"drive_node = 0x{0x10 + leg:02X}"]
        if bus is not None:
            lines.append(f'bus = "{bus}"')
    return "\n".join(lines) + "\n"


def write_rig(folder: Path, name: str, text: str) -> Path:
    """Write `text` as folder/name and return the path."""
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


ONE_BUS = rig_text()
TWO_BUSES = rig_text(["a", "a", "a", "b", "b", "b"], ["a", "b"])
THREE_BUSES = rig_text(["a", "a", "b", "b", "c", "c"], ["a", "b", "c"])
