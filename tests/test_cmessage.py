"""The frames the nodes' compiled paths make (hil/_cmessage.h) against python-can's constructor: every
slot the same, for python-can's own Message; any other type is called as before."""

from __future__ import annotations

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from master._cmaster import new_message

SLOTS = [name for name in can.Message.__slots__ if name != "__weakref__"]


def _fields(msg: can.Message) -> dict:
    return {name: getattr(msg, name) for name in SLOTS}


@given(arbitration_id=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=64), as_array=st.booleans(),
       extended=st.booleans(), channel=st.one_of(st.none(), st.text(max_size=8), st.integers()))
def test_a_made_frame_is_the_constructors(arbitration_id, data, as_array, extended, channel):
    given_data = bytearray(data) if as_array else data
    made = new_message(can.Message, arbitration_id, given_data, extended, channel)
    built = can.Message(arbitration_id=arbitration_id, data=given_data, is_extended_id=extended, channel=channel)
    assert type(made) is can.Message
    assert _fields(made) == _fields(built)
    assert {name: type(value) for name, value in _fields(made).items()} == \
        {name: type(value) for name, value in _fields(built).items()}
    assert made.equals(built) and made.is_rx and made.timestamp == 0.0 and made.dlc == len(data)
    assert (made.data is given_data) == as_array  # a bytearray is kept, as the constructor keeps it
    made.data[:0] = b"x"  # its own, writable
    assert made.dlc == len(data)


def test_another_type_is_called():
    class Tagged(can.Message):
        __slots__ = ("tag",)

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.tag = "called"

    made = new_message(Tagged, 0x181, b"\x01\x02", False, "arm")
    assert type(made) is Tagged and made.tag == "called" and bytes(made.data) == b"\x01\x02"
    assert made.channel == "arm" and made.dlc == 2


def test_a_replaced_constructor_is_called(monkeypatch):
    calls = []
    original = can.Message.__init__

    def counting(self, *args, **kwargs):
        calls.append(kwargs)
        original(self, *args, **kwargs)

    monkeypatch.setattr(can.Message, "__init__", counting)
    made = new_message(can.Message, 0x181, b"\x01", False, "arm")
    assert len(calls) == 1 and made.arbitration_id == 0x181


def test_bad_data_raises_as_the_constructor_does():
    with pytest.raises(TypeError):
        new_message(can.Message, 0x181, 3.5, False, "arm")
    with pytest.raises(TypeError):
        can.Message(arbitration_id=0x181, data=3.5)
