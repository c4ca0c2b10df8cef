"""Classical CAN bus timing: the exact length of a frame on the wire.

The length counts every bit the frame occupies on the bus, from start-of-frame to the end of the
3-bit interframe space, with stuff bits computed on the real bits of the frame (identifier, control
field, data and the CRC-15 computed over them), as ISO 11898-1 specifies:

    stuffed region: SOF .. CRC sequence   (a stuff bit after every 5 equal bits, stuff bits count)
    fixed tail:     CRC delimiter (1) + ACK slot (1) + ACK delimiter (1) + EOF (7) + IFS (3) = 13

Only classical CAN (no FD). Error frames and overload frames are not modelled here.
"""

from __future__ import annotations

from functools import lru_cache

import can

try:
    from hil.core import _cmedium
except ImportError as exc:  # pragma: no cover - a broken installation
    raise ImportError(f"the compiled medium hil.core._cmedium is not built ({exc}): install the package with "
                      "./setup-venv.sh or `pip install -e .` (it needs a C compiler and the Python headers)") from exc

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


# Bit stuffing as a state machine: the state is the current run, (bit << 3) | length with length
# 1..4 (a run reaching 5 gets a stuff bit, the complement, which starts the next run at length 1).
def _stuff_step(state: int, value: int, width: int) -> tuple[int, int]:
    """(state, stuff bits) after feeding `width` bits of `value`, most significant first.

    The rule of `count_stuff_bits`, resumable from a state; it only builds the tables, and
    `count_stuff_bits` stays the independent reference the fast path is tested against."""
    bit, length = state >> 3, state & 7
    stuffed = 0
    for i in range(width - 1, -1, -1):
        b = (value >> i) & 1
        if b == bit:
            length += 1
        else:
            bit, length = b, 1
        if length == 5:
            stuffed += 1
            bit, length = 1 - b, 1
    return (bit << 3) | length, stuffed


def _stuff_table(width: int) -> list[int]:
    """For every (state, chunk of `width` bits): new state << 4 | stuff bits."""
    table = [0] * (16 << width)
    for state in [(b << 3) | n for b in (0, 1) for n in range(1, 5)]:
        for value in range(1 << width):
            new, stuffed = _stuff_step(state, value, width)
            table[(state << width) | value] = (new << 4) | stuffed
    return table


_STUFF8 = _stuff_table(8)
_STUFF7 = _stuff_table(7)


@lru_cache(maxsize=4096)
def _header(header: int, width: int) -> tuple[int, int, int]:
    """(CRC register, stuffing state, stuff bits) after the header bits (SOF .. DLC): headers
    repeat, payloads do not."""
    crc = 0
    for i in range(width - 1, -1, -1):  # the SOF bit is the leading 0 of the header
        nxt = ((header >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    state, stuffed = _stuff_step(0b0001, header, width - 1)  # the SOF starts a run of one 0
    return crc, state, stuffed


def _stuffed_length(arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int, data: bytes) -> int:
    """Fast path of frame_bits_unstuffed + count_stuff_bits: the header cached, then each data byte
    through a CRC table and a stuffing table, then the CRC through the stuffing tables. Equal to the
    reference (see the tests)."""
    if is_extended:
        header = ((arbitration_id >> 18) << 27 | 0b11 << 25 | (arbitration_id & 0x3FFFF) << 7
                  | (1 if is_remote else 0) << 6 | dlc)  # SOF, base id, SRR, IDE, id ext, RTR, r1, r0, DLC
        width = 1 + 11 + 2 + 18 + 3 + 4
    else:
        header = arbitration_id << 7 | (1 if is_remote else 0) << 6 | dlc
        width = 1 + 11 + 3 + 4
    crc, state, stuffed = _header(header, width)
    payload = b"" if is_remote else data[:dlc]
    crc_table, stuff8 = _CRC_TABLE, _STUFF8
    for byte in payload:
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) ^ byte) & 0xFF]
        step = stuff8[(state << 8) | byte]
        state = step >> 4
        stuffed += step & 15
    step = _STUFF7[(state << 7) | (crc >> 8)]
    stuffed += (step & 15) + (stuff8[((step >> 4) << 8) | (crc & 0xFF)] & 15)
    return width + 8 * len(payload) + 15 + stuffed


@lru_cache(maxsize=65536)
def _frame_bits(arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int, data: bytes) -> int:
    return _stuffed_length(arbitration_id, is_extended, is_remote, dlc, data) + TAIL_BITS


def _check(msg: can.Message) -> bytes:
    """The frame's data on the wire, after checking it is a classical CAN frame that fits its format."""
    if msg.is_fd:
        raise ValueError("CAN FD frames are not modelled")
    dlc = msg.dlc
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC must be 0..8, got {dlc}")
    limit = 1 << (29 if msg.is_extended_id else 11)
    if not 0 <= msg.arbitration_id < limit:
        raise ValueError(f"identifier 0x{msg.arbitration_id:X} does not fit "
                         f"{'29' if msg.is_extended_id else '11'} bits")
    return b"" if msg.is_remote_frame else bytes(msg.data[:dlc])


def frame_bits(msg: can.Message) -> int:
    """Exact number of bit times a classical CAN frame occupies on the wire, interframe space included.

    Computed by the compiled medium (hil/core/_cmedium.c), the same code the simulator's and the live
    bus's medium use; `reference_frame_bits` is the Python reference it is tested against."""
    data = _check(msg)
    return _cmedium.frame_bits(msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_remote_frame), msg.dlc, data)


def reference_frame_bits(msg: can.Message) -> int:
    """`frame_bits` in Python (header cache and tables; `frame_bits_unstuffed` with `count_stuff_bits`
    is the bit-by-bit definition both are tested against)."""
    data = _check(msg)
    return _frame_bits(msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_remote_frame), msg.dlc, data)


def max_frame_bits(dlc: int, is_extended: bool = False) -> int:
    """Worst-case frame length (maximum stuffing) for a data frame with `dlc` bytes."""
    region = (1 + 11 + 1 + 1 + 1 + 4) + (20 if is_extended else 0) + 8 * dlc + 15
    return region + (region - 1) // 4 + TAIL_BITS


def frame_duration(msg: can.Message, bitrate: float) -> float:
    """Seconds the frame occupies the bus at `bitrate` bit/s."""
    return frame_bits(msg) / bitrate
