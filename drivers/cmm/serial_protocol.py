"""The CMM serial-line protocol: ASCII lines with a CRC-16, shared by the CMM driver and the simulated CMM.

A line is `$BODY*CCCC\\r\\n`: BODY is comma-separated ASCII fields (no `$`, `*`, CR, LF), CCCC the
CRC-16/CCITT-FALSE of BODY in upper-case hex. At most MAX_LINE bytes including the terminator.
See docs/cmm-protocol.md.

Host -> CMM: `MEAS,<seq>` (start a measurement; seq 0..65535), `IDN` (identify).
CMM -> host: `ACK,<seq>`; one `BALL,<seq>,<id>,<x>,<y>,<z>,<status>` per tooling ball (mm, CMM frame,
4 decimals; status OK, LOW (degraded) or NOTFOUND with empty coordinates); then `END,<seq>,<count>,<status>`;
`ERR,<seq>,<code>,<text>` on errors; `IDN,<model>,<serial>,<balls>` to IDN.
Ball ids: `P1..Pm` platform balls (rows of geometry.balls_platform), `B1..Bk` base balls (balls_base).
"""

from __future__ import annotations

import binascii
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

MAX_LINE = 96
BAUDRATE = 115200
BALL_STATUSES = ("OK", "LOW", "NOTFOUND")
_FIELD = re.compile(r"^[A-Za-z0-9_.+\- ]*$")
_BALL_ID = re.compile(r"^[PB][1-9][0-9]?$")


class LineError(ValueError):
    """A line that the protocol rejects; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


REJECT_REASONS = ("garbage", "partial", "checksum", "too_long", "malformed", "stale", "unexpected")


def crc16(body: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of `body`."""
    return binascii.crc_hqx(body, 0xFFFF)


def format_line(fields: Sequence[str]) -> bytes:
    """One protocol line (with CRC and CRLF) from its fields; ValueError if a field holds a reserved character."""
    for f in fields:
        if not _FIELD.match(f):
            raise ValueError(f"field {f!r} holds a character the CMM protocol reserves")
    body = ",".join(fields).encode("ascii")
    line = b"$" + body + b"*" + f"{crc16(body):04X}".encode("ascii") + b"\r\n"
    if len(line) > MAX_LINE:
        raise ValueError(f"line of {len(line)} bytes exceeds MAX_LINE={MAX_LINE}")
    return line


def parse_line(line: bytes) -> list[str]:
    """The fields of one received line (terminator optional); LineError naming why it is rejected."""
    raw = line.rstrip(b"\r\n")
    if len(raw) + 2 > MAX_LINE:
        raise LineError("too_long", f"line of {len(raw)} bytes exceeds {MAX_LINE}")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise LineError("garbage", f"non-ASCII bytes in {raw[:40]!r}") from None
    if text.startswith("$") and "*" not in text and text.count("$") == 1:
        raise LineError("partial", f"line without checksum (truncated?): {text[:40]!r}")
    if not text.startswith("$") or text.count("*") != 1 or text.count("$") != 1:
        raise LineError("garbage", f"not a protocol line: {text[:40]!r}")
    body, _, check = text[1:].partition("*")
    if len(check) != 4:
        raise LineError("malformed", f"checksum field {check!r} is not 4 hex digits (truncated line?)")
    try:
        expected = int(check, 16)
    except ValueError:
        raise LineError("malformed", f"checksum field {check!r} is not hex") from None
    if crc16(body.encode("ascii")) != expected:
        raise LineError("checksum", f"CRC mismatch in {text[:40]!r}")
    return body.split(",")


@dataclass(frozen=True)
class BallRecord:
    """One BALL line: sequence number, ball id, coordinates (mm, CMM frame; nan if NOTFOUND), status."""

    seq: int
    ball: str
    xyz: tuple[float, float, float]
    status: str


def format_ball(rec: BallRecord) -> bytes:
    """The BALL line of a record."""
    coords = ["", "", ""] if rec.status == "NOTFOUND" else [f"{v:.4f}" for v in rec.xyz]
    return format_line(["BALL", str(rec.seq), rec.ball, *coords, rec.status])


def parse_ball(fields: Sequence[str]) -> BallRecord:
    """A BallRecord from the fields of a BALL line; LineError('malformed') if a field is wrong."""
    if len(fields) != 7 or fields[0] != "BALL":
        raise LineError("malformed", f"BALL line needs 7 fields, got {len(fields)}")
    _, seq, ball, x, y, z, status = fields
    if not _BALL_ID.match(ball) or status not in BALL_STATUSES:
        raise LineError("malformed", f"bad ball id {ball!r} or status {status!r}")
    try:
        s = int(seq)
        xyz = (math.nan, math.nan, math.nan) if status == "NOTFOUND" else (float(x), float(y), float(z))
    except ValueError:
        raise LineError("malformed", f"bad number in BALL line {fields!r}") from None
    if status != "NOTFOUND" and not all(math.isfinite(v) for v in xyz):
        raise LineError("malformed", f"non-finite coordinates in BALL line {fields!r}")
    return BallRecord(s, ball, xyz, status)


def parse_seq(fields: Sequence[str], kind: str, count: int) -> int:
    """The sequence number of an ACK/END/ERR line with `count` fields; LineError('malformed') otherwise."""
    if len(fields) != count or fields[0] != kind:
        raise LineError("malformed", f"{kind} line needs {count} fields, got {list(fields)!r}")
    try:
        return int(fields[1])
    except ValueError:
        raise LineError("malformed", f"bad sequence number in {list(fields)!r}") from None
