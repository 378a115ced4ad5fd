"""The CAN frames of a log (`/can/rx`, `/can/tx`) in the files CAN tools open, through python-can's own writers.

The format follows the suffix: `.blf` (Vector), `.asc`, `.log` (candump -L), `.csv`, `.trc` (PEAK), and `.mf4`
where python-can can write it (it needs `asammdf`). Frames are merged in the order the host saw them; their
timestamps are wall-clock seconds (the log's monotonic frame times shifted by the log's own wall clock).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import can

from hil.log import format as fmt

CAN_SUFFIXES = (".blf", ".asc", ".log", ".csv", ".trc", ".mf4")
CHANNEL = "can0"


class CanExportError(Exception):
    """The frames cannot be written in the asked format; says what to do."""


def frames_from_log(contents: fmt.LogContents) -> list[can.Message]:
    """Every logged CAN frame as a python-can Message, received and sent, in the host's time order."""
    merged: list[tuple[int, int, int, bytes, bool]] = []
    offset_ns: int | None = None
    for topic, is_rx in ((fmt.TOPIC_CAN_RX, True), (fmt.TOPIC_CAN_TX, False)):
        for message in contents.topic(topic):
            if offset_ns is None:  # wall clock minus monotonic clock, from the first batch's log time
                offset_ns = message.log_time_ns - int(message.payload["t_ns"])
            for frame in message.payload["frames"]:
                merged.append((int(frame["t_ns"]), int(frame["id"]), len(merged), bytes.fromhex(frame["data"]),
                               is_rx))
    merged.sort(key=lambda f: (f[0], f[2]))
    shift = offset_ns or 0
    return [can.Message(timestamp=(t + shift) / 1e9, arbitration_id=can_id, is_extended_id=False, data=data,
                        is_rx=is_rx, channel=CHANNEL) for t, can_id, _, data, is_rx in merged]


def write_can_log(path: str | os.PathLike[str], messages: Iterable[can.Message]) -> int:
    """Write `messages` with python-can's writer for the suffix of `path`, atomically; returns the count."""
    target = Path(path)
    suffix = target.suffix.lower()
    if suffix not in CAN_SUFFIXES:
        raise CanExportError(f"{target}: cannot write CAN frames as '{suffix or 'no suffix'}'. Fix: name the file "
                             f"with one of {', '.join(CAN_SUFFIXES)}")
    temporary = target.with_name(f".{target.stem}.partial{target.suffix}")
    count = 0
    try:
        try:
            writer = can.Logger(temporary)
        except (ImportError, NotImplementedError) as error:  # python-can without its [mf4] extra
            raise CanExportError(f"{target}: python-can needs an extra package for '{suffix}' ({error}). Fix: "
                                 'pip install "python-can[mf4]", or choose .blf, .asc, .log, .csv or .trc') from None
        with writer:
            for message in messages:
                writer.on_message_received(message)
                count += 1
        os.replace(temporary, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
    return count


def read_can_log(path: str | os.PathLike[str]) -> Sequence[can.Message]:
    """The frames of a CAN log file, read back with python-can's reader for its suffix."""
    return list(can.LogReader(path))
