"""Bits on the wire of a classic CAN data frame, exactly: its CRC-15 and its real stuff bits (ISO 11898-1).

A frame with an 11-bit id and n data bytes is SOF 1 + id 11 + RTR, IDE, r0 3 + DLC 4 + data 8n + CRC 15 (the
stuffed part, 34 + 8n bits) + CRC delimiter 1 + ACK 2 + EOF 7, then the 3-bit intermission: 47 + 8n bits plus the
stuff bits. A 29-bit id adds SRR, IDE and 18 id bits (54 + 8n stuffed). After five equal bits in SOF..CRC the
sender inserts one of the other value, which counts in the next run. `drivers.canopen.protocol.frame_bits` is
the worst case of the same frame, the budget's convention.
"""

from __future__ import annotations

CRC15_POLY = 0x4599  # x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1
INTERMISSION_BITS = 3
TAIL_BITS = 1 + 2 + 7  # CRC delimiter, ACK slot and delimiter, EOF: fixed form, never stuffed
MAX_STANDARD_ID = 0x7FF


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else crc << 1
            crc &= 0x7FFF
        table.append(crc)
    return tuple(table)


def _stuff_table() -> tuple[tuple[int, int], ...]:
    """(stuff bits, state after) for each (state, byte), state = 5 * last bit + run length - 1."""
    table = []
    for state in range(10):
        for byte in range(256):
            bit, run, count = state // 5, state % 5 + 1, 0
            for k in range(7, -1, -1):
                bit, run, added = _step(bit, run, (byte >> k) & 1)
                count += added
            table.append((count, 5 * bit + run - 1))
    return tuple(table)


def _step(bit: int, run: int, nxt: int) -> tuple[int, int, int]:
    """One bit after a run of `run` bits `bit`: (last bit, run, stuff bits inserted)."""
    if nxt != bit:
        return nxt, 1, 0
    if run + 1 == 5:
        return 1 - nxt, 1, 1  # the stuff bit starts the next run
    return bit, run + 1, 0


_CRC = _crc_table()
_STUFF = _stuff_table()


def crc15(value: int, length: int) -> int:
    """The CAN CRC-15 of the `length` bits of `value`, most significant first (CRC-15/CAN, init 0)."""
    crc = 0
    for byte in value.to_bytes((length + 7) // 8, "big"):  # leading zero bits leave a zero-init CRC unchanged
        crc = (_CRC[((crc >> 7) ^ byte) & 0xFF] ^ (crc << 8)) & 0x7FFF
    return crc


def stuff_bits(value: int, length: int) -> int:
    """How many stuff bits a sender inserts into the `length` bits of `value`, most significant first."""
    if length <= 0:
        return 0
    rest = length - 1
    bit, run, count = (value >> rest) & 1, 1, 0
    lead = rest % 8
    for k in range(rest - 1, rest - 1 - lead, -1):
        bit, run, added = _step(bit, run, (value >> k) & 1)
        count += added
    state = 5 * bit + run - 1
    for k in range(rest // 8 - 1, -1, -1):
        added, state = _STUFF[state * 256 + ((value >> (8 * k)) & 0xFF)]
        count += added
    return count


def frame_fields(can_id: int, data: bytes) -> tuple[int, int]:
    """(bits, length) of SOF..CRC of a data frame (before stuffing), most significant first."""
    dlc = len(data)
    if not 0 <= dlc <= 8:
        raise ValueError(f"a classic CAN frame has 0..8 data bytes, got {dlc}")
    if can_id <= MAX_STANDARD_ID:
        head, length = (can_id << 7) | dlc, 19  # SOF 0, id, RTR 0, IDE 0, r0 0, DLC
    else:
        head = (((((can_id >> 18) << 2) | 0b11) << 18 | (can_id & 0x3FFFF)) << 7) | dlc  # SRR 1, IDE 1; RTR r1 r0 0
        length = 39
    value = (head << 8 * dlc) | int.from_bytes(data, "big")
    length += 8 * dlc
    return (value << 15) | crc15(value, length), length + 15


def frame_bits(can_id: int, data: bytes) -> int:
    """Bits on the wire of this data frame with its real stuff bits, the 3-bit intermission included."""
    value, length = frame_fields(can_id, data)
    return length + stuff_bits(value, length) + TAIL_BITS + INTERMISSION_BITS


def worst_case_frame_bits(can_id: int, data: bytes) -> int:
    """The same frame with the most stuff bits its length can have: ⌊(stuffed bits − 1)/4⌋."""
    stuffed = (54 if can_id > MAX_STANDARD_ID else 34) + 8 * len(data)
    return stuffed + (stuffed - 1) // 4 + TAIL_BITS + INTERMISSION_BITS
