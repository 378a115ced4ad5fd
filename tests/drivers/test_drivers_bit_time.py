"""The exact bits of a CAN frame (drivers.can.bit_time): the CRC-15 from its catalogue check value, stuff bits
walked by hand, whole frames written out field by field from the CAN 2.0A format, and a bit-string reading of
ISO 11898-1 as the reference for any frame."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from drivers.can import bit_time
from drivers.canopen import protocol as cp

# after the stuffed part: CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7; then the intermission 3
TAIL = 1 + 1 + 1 + 7 + 3


def bits_of(text: str) -> tuple[int, int]:
    """(value, length) of a bit string; spaces are for the reader."""
    text = text.replace(" ", "")
    return int(text, 2), len(text)


def test_crc15_is_crc_15_can_of_the_catalogue() -> None:
    # CRC-15/CAN: poly 0x4599, init 0, no reflection, no final xor; check value over ASCII "123456789": 0x059E
    assert bit_time.crc15(int.from_bytes(b"123456789", "big"), 72) == 0x059E
    assert bit_time.crc15(0, 34) == 0  # all dominant bits: a zero remainder


def test_stuff_bits_walked_by_hand() -> None:
    assert bit_time.stuff_bits(*bits_of("0000")) == 0
    assert bit_time.stuff_bits(*bits_of("00000")) == 1  # after the fifth equal bit, even the last one
    assert bit_time.stuff_bits(*bits_of("0101 0101 01")) == 0
    # the stuff bit counts in the next run: 00000 [1] 1111 [0] 0000 [1] 1111 [0]
    assert bit_time.stuff_bits(*bits_of("00000 1111 0000 1111")) == 4
    assert bit_time.stuff_bits(*bits_of("0" * 34)) == 6  # 00000 [1] x 6, then 4 zeros


def test_sync_and_nmt_frames_field_by_field() -> None:
    # SYNC 0x080, no data: SOF 0 | id 000 1000 0000 | RTR IDE r0 000 | DLC 0000 | CRC 15
    sync_head = "0" "00010000000" "000" "0000"
    crc = bit_time.crc15(*bits_of(sync_head))
    assert f"{crc:015b}" == "001110000000101" == f"{reference_crc(sync_head):015b}"
    # stuffed: 0000 1 00000 [1] 00000 [1] 00000 [1] 0 111 00000 [1] 00101: 4 stuff bits
    assert bit_time.frame_fields(0x080, b"") == bits_of(sync_head + "001110000000101")
    assert bit_time.frame_bits(0x080, b"") == 34 + 4 + TAIL == 51
    # NMT start all (0x000: 01 00): SOF | id 0 | 000 | DLC 0010 | 0000 0001 | 0000 0000 | CRC
    nmt_head = "0" "00000000000" "000" "0010" "00000001" "00000000"
    assert f"{bit_time.crc15(*bits_of(nmt_head)):015b}" == "110000110010111" == f"{reference_crc(nmt_head):015b}"
    # 00000 [1] 00000 [1] 00000 [1] 00 1 00000 [1] 000 1 00000 [1] 000 | 11 0000 11 00 1 0 111: 5 stuff bits
    assert bit_time.frame_bits(0x000, b"\x01\x00") == 50 + 5 + TAIL == 68


def test_the_worst_case_is_the_budgets_convention_and_bounds_every_frame() -> None:
    for dlc in range(9):
        assert bit_time.worst_case_frame_bits(0x181, bytes(dlc)) == cp.frame_bits(dlc)
        assert bit_time.frame_bits(0x181, bytes(dlc)) <= cp.frame_bits(dlc)
    assert bit_time.worst_case_frame_bits(0x1234567, b"") == 54 + 13 + TAIL  # 29-bit id: 54 stuffed bits


@given(st.one_of(st.integers(0, 0x7FF), st.integers(0x800, 0x1FFFFFFF)), st.binary(max_size=8))
def test_every_frame_is_its_bit_string_stuffed_as_iso_11898_says(can_id: int, data: bytes) -> None:
    assert bit_time.frame_bits(can_id, data) == reference_frame_bits(can_id, data)
    low = (67 if can_id > 0x7FF else 47) + 8 * len(data)
    assert low <= bit_time.frame_bits(can_id, data) <= bit_time.worst_case_frame_bits(can_id, data)


def reference_crc(bits: str) -> int:
    """CAN 2.0 part A 3.1.1: the CRC shift register, one bit at a time."""
    crc = 0
    for bit in bits:
        nxt = int(bit) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def reference_frame_bits(can_id: int, data: bytes) -> int:
    """The frame as a string of bits, stuffed bit by bit."""
    dlc = f"{len(data):04b}" + "".join(f"{b:08b}" for b in data)
    if can_id > 0x7FF:
        head = "0" + f"{can_id >> 18:011b}" + "11" + f"{can_id & 0x3FFFF:018b}" + "000" + dlc
    else:
        head = "0" + f"{can_id:011b}" + "000" + dlc
    stuffed, last, run = 0, "", 0
    for bit in head + f"{reference_crc(head):015b}":
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            stuffed += 1
            last, run = "1" if bit == "0" else "0", 1
    return len(head) + 15 + stuffed + TAIL
