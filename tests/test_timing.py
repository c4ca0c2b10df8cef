import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.core.timing import count_stuff_bits, crc15, frame_bits, frame_bits_unstuffed, frame_duration, max_frame_bits


def augmented_crc15(bits):
    """CRC-15 by long division of the message followed by 15 zero bits (a second, independent formulation)."""
    reg = 0
    for bit in list(bits) + [0] * 15:
        top = (reg >> 14) & 1
        reg = ((reg << 1) & 0x7FFF) | bit
        if top:
            reg ^= 0x4599
    return reg


def bits_of(value, width):
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


# -- stuffing, worked by hand --------------------------------------------------------------------

def test_five_equal_bits_get_one_stuff_bit():
    assert count_stuff_bits([0, 0, 0, 0, 0]) == 1
    assert count_stuff_bits([0, 0, 0, 0]) == 0


def test_stuff_bit_counts_toward_the_next_run():
    # 00000 -> stuff 1; that stuff bit plus four data 1s make five 1s -> another stuff 0
    assert count_stuff_bits([0] * 5 + [1] * 4) == 2
    assert count_stuff_bits([0] * 5 + [1] * 3) == 1


def test_runs_restart_after_a_stuff_bit():
    # ten zeros: stuff after the 5th; the stuff bit breaks the run, so the 10th zero ends a new run of 5
    assert count_stuff_bits([0] * 10) == 2
    assert count_stuff_bits([0] * 34) == 6


def test_alternating_bits_need_no_stuffing():
    assert count_stuff_bits([0, 1] * 40) == 0


# -- whole frames, worked by hand ------------------------------------------------------------------

def test_all_zero_frame_id0_dlc0():
    # SOF, 11-bit ID 0, RTR, IDE, r0, DLC 0000 are 19 zeros; the CRC of zeros is 0: 15 more zeros.
    # 34 zeros carry 6 stuff bits; + 13 tail bits (CRC del, ACK, ACK del, EOF 7, IFS 3) = 53.
    region = frame_bits_unstuffed(0, False, False, 0, b"")
    assert region == [0] * 34
    assert frame_bits(can.Message(arbitration_id=0, data=b"", is_extended_id=False)) == 53


def test_sync_frame_layout():
    # 0x080 = 001 0000 0000: region = 0 | 00100000000 | 0 0 0 | 0000 | CRC
    region = frame_bits_unstuffed(0x080, False, False, 0, b"")
    header = [0] + bits_of(0x080, 11) + [0, 0, 0] + [0, 0, 0, 0]
    assert region[:19] == header
    assert region[19:] == bits_of(augmented_crc15(header), 15)
    n = frame_bits(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    assert 47 <= n <= 55  # the DESIGN's range for SYNC


def test_standard_frame_field_widths():
    region = frame_bits_unstuffed(0x123, False, False, 8, bytes(range(8)))
    assert len(region) == 1 + 11 + 3 + 4 + 64 + 15  # = 98, 111 bits with the 13-bit tail
    assert max_frame_bits(8) == 135 and max_frame_bits(0) == 55


def test_extended_frame_fields():
    region = frame_bits_unstuffed(0x1ABCDE12, True, False, 2, b"\x01\x02")
    header = ([0] + bits_of(0x1ABCDE12 >> 18, 11) + [1, 1] + bits_of(0x1ABCDE12 & 0x3FFFF, 18)
              + [0, 0, 0] + bits_of(2, 4) + bits_of(1, 8) + bits_of(2, 8))
    assert region == header + bits_of(augmented_crc15(header), 15)


def test_remote_frame_has_no_data_field_but_keeps_dlc():
    region = frame_bits_unstuffed(0x701, False, True, 1, b"")
    header = [0] + bits_of(0x701, 11) + [1, 0, 0] + bits_of(1, 4)
    assert region == header + bits_of(augmented_crc15(header), 15)
    msg = can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False)
    assert frame_bits(msg) == len(region) + count_stuff_bits(region) + 13


def test_frame_duration_at_500k():
    msg = can.Message(arbitration_id=0, data=b"", is_extended_id=False)
    assert frame_duration(msg, 500_000) == pytest.approx(53 / 500_000)


def test_bad_frames_are_refused():
    with pytest.raises(ValueError):
        frame_bits(can.Message(arbitration_id=0x800, data=b"", is_extended_id=False))
    with pytest.raises(ValueError):
        frame_bits(can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False))


# -- properties ----------------------------------------------------------------------------------

@given(st.lists(st.integers(0, 1), min_size=1, max_size=120))
def test_crc_agrees_with_long_division(bits):
    assert crc15(bits) == augmented_crc15(bits)


@given(st.lists(st.integers(0, 1), min_size=1, max_size=120))
def test_message_followed_by_its_crc_has_zero_remainder(bits):
    assert crc15(bits + bits_of(crc15(bits), 15)) == 0


@settings(max_examples=300)
@given(ext=st.booleans(), ident=st.integers(0, (1 << 29) - 1), data=st.binary(max_size=8))
def test_frame_length_between_unstuffed_and_worst_case(ext, ident, data):
    ident = ident if ext else ident & 0x7FF
    msg = can.Message(arbitration_id=ident, data=data, is_extended_id=ext)
    unstuffed = (67 if ext else 47) + 8 * len(data)
    assert unstuffed <= frame_bits(msg) <= max_frame_bits(len(data), ext)


@settings(max_examples=500)
@given(ext=st.booleans(), remote=st.booleans(), ident=st.integers(0, (1 << 29) - 1), data=st.binary(max_size=8))
def test_fast_frame_length_equals_the_bit_by_bit_reference(ext, remote, ident, data):
    ident = ident if ext else ident & 0x7FF
    dlc = len(data)
    region = frame_bits_unstuffed(ident, ext, remote, dlc, data)
    msg = can.Message(arbitration_id=ident, data=None if remote else data, dlc=dlc, is_remote_frame=remote,
                      is_extended_id=ext)
    assert frame_bits(msg) == len(region) + count_stuff_bits(region) + 13
