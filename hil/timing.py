"""Classical CAN bus timing: the exact length of a frame on the wire.

The length counts every bit the frame occupies on the bus, from start-of-frame to the end of the
3-bit interframe space, with stuff bits computed on the real bits of the frame (identifier, control
field, data and the CRC-15 computed over them), as ISO 11898-1 specifies:

    stuffed region: SOF .. CRC sequence   (a stuff bit after every 5 equal bits, stuff bits count)
    fixed tail:     CRC delimiter (1) + ACK slot (1) + ACK delimiter (1) + EOF (7) + IFS (3) = 13

Only classical CAN (no FD). Error frames and overload frames are not modelled here.
"""

from __future__ import annotations

import re
from functools import lru_cache

import can

CRC15_POLY = 0x4599
TAIL_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, interframe space


def crc15(bits: list[int]) -> int:
    """CAN CRC-15 (polynomial 0x4599, initial value 0) of a bit sequence, as in ISO 11898-1."""
    crc = 0
    for bit in bits:
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _append(bits: list[int], value: int, width: int) -> None:
    bits.extend((value >> i) & 1 for i in range(width - 1, -1, -1))


def frame_bits_unstuffed(arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int,
                         data: bytes) -> list[int]:
    """The bits of the stuffed region (SOF through the CRC sequence), before stuffing."""
    bits: list[int] = [0]  # SOF (dominant)
    if is_extended:
        _append(bits, arbitration_id >> 18, 11)  # base identifier
        bits += [1, 1]  # SRR, IDE
        _append(bits, arbitration_id & 0x3FFFF, 18)  # identifier extension
        bits += [1 if is_remote else 0, 0, 0]  # RTR, r1, r0
    else:
        _append(bits, arbitration_id, 11)
        bits += [1 if is_remote else 0, 0, 0]  # RTR, IDE, r0
    _append(bits, dlc, 4)
    if not is_remote:
        for byte in data[:dlc]:
            _append(bits, byte, 8)
    _append(bits, crc15(bits), 15)
    return bits


def count_stuff_bits(bits: list[int]) -> int:
    """Number of stuff bits the transmitter inserts: one after every run of 5 equal bits.

    A stuff bit is the complement of the run and starts the next run, so it counts toward it.
    """
    stuffed = 0
    run_bit = bits[0]
    run_len = 1
    for bit in bits[1:]:
        if bit == run_bit:
            run_len += 1
        else:
            run_bit, run_len = bit, 1
        if run_len == 5:
            stuffed += 1
            run_bit, run_len = 1 - bit, 1
    return stuffed


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        reg = byte << 7
        for _ in range(8):
            reg = ((reg << 1) ^ CRC15_POLY) if reg & 0x4000 else (reg << 1)
            reg &= 0x7FFF
        table.append(reg)
    return table


_CRC_TABLE = _crc_table()
_LONG_RUNS = re.compile(r"0{4,}|1{4,}")


@lru_cache(maxsize=4096)
def _header_crc(header: int, width: int) -> int:
    """CRC register after the header bits (SOF .. DLC); headers repeat, payloads do not."""
    crc = 0
    for i in range(width - 1, -1, -1):  # the SOF bit is the leading 0 of the header
        nxt = ((header >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _stuffed_length(arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int, data: bytes) -> int:
    """Fast path of frame_bits_unstuffed + count_stuff_bits: header bit by bit, data bytes through a
    CRC table, stuff bits counted per run of equal bits. Equal to the reference (see the tests)."""
    if is_extended:
        header = ((arbitration_id >> 18) << 27 | 0b11 << 25 | (arbitration_id & 0x3FFFF) << 7
                  | (1 if is_remote else 0) << 6 | dlc)  # SOF, base id, SRR, IDE, id ext, RTR, r1, r0, DLC
        width = 1 + 11 + 2 + 18 + 3 + 4
    else:
        header = arbitration_id << 7 | (1 if is_remote else 0) << 6 | dlc
        width = 1 + 11 + 3 + 4
    crc = _header_crc(header, width)
    payload = b"" if is_remote else data[:dlc]
    for byte in payload:
        crc = ((crc << 8) & 0x7FFF) ^ _CRC_TABLE[((crc >> 7) ^ byte) & 0xFF]
    n_bits = width + 8 * len(payload) + 15
    value = ((header << (8 * len(payload))) | int.from_bytes(payload, "big")) << 15 | crc
    # A stuff bit after every 5 equal bits; it has the next run's value and counts toward it (carry).
    # Only runs of 4 or more can gain a stuff bit (4 only with a carry, i.e. right after a run whose
    # length, carry included, is a multiple of 5), so shorter runs are skipped: they end any carry.
    stuffed = 0
    carry = 0
    last_end = -1
    for run in _LONG_RUNS.finditer(format(value, f"0{n_bits}b")):
        start, end = run.span()
        length = end - start + (carry if start == last_end else 0)
        stuffed += length // 5
        carry = 1 if length % 5 == 0 else 0
        last_end = end
    return n_bits + stuffed


@lru_cache(maxsize=65536)
def _frame_bits(arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int, data: bytes) -> int:
    return _stuffed_length(arbitration_id, is_extended, is_remote, dlc, data) + TAIL_BITS


def frame_bits(msg: can.Message) -> int:
    """Exact number of bit times a classical CAN frame occupies on the wire, interframe space included."""
    if msg.is_fd:
        raise ValueError("CAN FD frames are not modelled")
    dlc = msg.dlc
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC must be 0..8, got {dlc}")
    limit = 1 << (29 if msg.is_extended_id else 11)
    if not 0 <= msg.arbitration_id < limit:
        raise ValueError(f"identifier 0x{msg.arbitration_id:X} does not fit "
                         f"{'29' if msg.is_extended_id else '11'} bits")
    data = b"" if msg.is_remote_frame else bytes(msg.data[:dlc])
    return _frame_bits(msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_remote_frame), dlc, data)


def max_frame_bits(dlc: int, is_extended: bool = False) -> int:
    """Worst-case frame length (maximum stuffing) for a data frame with `dlc` bytes."""
    region = (1 + 11 + 1 + 1 + 1 + 4) + (20 if is_extended else 0) + 8 * dlc + 15
    return region + (region - 1) // 4 + TAIL_BITS


def frame_duration(msg: can.Message, bitrate: float) -> float:
    """Seconds the frame occupies the bus at `bitrate` bit/s."""
    return frame_bits(msg) / bitrate
