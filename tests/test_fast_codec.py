"""FastMessage (hil.core.protocol) against cantools itself: the same bytes, values and errors for
every message of the shipped DBC files and for PDO layouts built as the joints build them."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import path as dbc_path
from hil.core.protocol import ArmCodec, FastMessage, SensorCodec, fast_message

MESSAGES = [msg for name in ("arm.dbc", "sensor.dbc")
            for msg in cantools.database.load_file(dbc_path(name), database_format="dbc").messages]
FAST = [fast_message(msg) for msg in MESSAGES]
PYTHON_LOOP = [FastMessage(msg) for msg in MESSAGES]  # the same, with the Python loop instead of the compiled one
for _fast in PYTHON_LOOP:
    _fast._compiled = None


def test_every_shipped_message_has_the_fast_path():
    assert all(isinstance(m, FastMessage) for m in FAST)
    assert all(m._compiled is not None for m in FAST)  # and its compiled loop (hil/core/_ccodec.c)


def _physical(sig, draw_float, wide: bool):
    """A physical value: inside the signal's range, or (wide) anywhere, non-finite included."""
    if wide:
        return draw_float
    lo = sig.minimum if sig.minimum is not None else -1e6
    hi = sig.maximum if sig.maximum is not None else 1e6
    return lo + (hi - lo) * draw_float


def _outcome(fn):
    try:
        return "ok", fn()
    except Exception as exc:  # the same type and message from both
        return type(exc).__name__, str(exc)


@settings(max_examples=300, deadline=None)
@given(k=st.integers(0, len(MESSAGES) - 1), data=st.data(), wide=st.booleans(), strict=st.booleans(),
       as_int=st.booleans(), compiled=st.booleans())
def test_encode_is_cantools_encode(k, data, wide, strict, as_int, compiled):
    msg, fast = MESSAGES[k], (FAST if compiled else PYTHON_LOOP)[k]
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64) if wide else st.floats(0.0, 1.0)
    values = {}
    for sig in msg.signals:
        value = _physical(sig, data.draw(floats), wide)
        if as_int and math.isfinite(value) and sig.scale == 1:
            value = int(round(value))
        values[sig.name] = value
    if data.draw(st.booleans()) and values:  # a missing or an extra signal now and then
        if data.draw(st.booleans()):
            values.pop(next(iter(values)))
        else:
            values["NoSuchSignal"] = 1
    assert _outcome(lambda: fast.encode(dict(values), strict=strict)) == \
        _outcome(lambda: msg.encode(dict(values), strict=strict))
    if set(values) == {s.name for s in msg.signals}:
        ordered = [values[s.name] for s in msg.signals]
        assert _outcome(lambda: fast.encode_values(ordered)) == _outcome(lambda: msg.encode(dict(values), strict=False))


@settings(max_examples=300, deadline=None)
@given(k=st.integers(0, len(MESSAGES) - 1), payload=st.binary(min_size=0, max_size=9), compiled=st.booleans())
def test_decode_is_cantools_decode(k, payload, compiled):
    msg, fast = MESSAGES[k], (FAST if compiled else PYTHON_LOOP)[k]
    if len(payload) >= msg.length:
        payload = payload[:msg.length]
    for choices in (False, True):
        want = _outcome(lambda c=choices: msg.decode(payload, decode_choices=c))
        got = _outcome(lambda c=choices: fast.decode(payload, decode_choices=c))
        assert got == want
        if want[0] == "ok":
            assert [type(v) for v in got[1].values()] == [type(v) for v in want[1].values()]


def test_codecs_use_it_and_frames_match_cantools():
    codec = ArmCodec(range(1, 8))
    raw = cantools.database.load_file(dbc_path("arm.dbc"), database_format="dbc")
    frame = codec.command(2, 0x0F, -1.2345678)
    assert bytes(frame.data) == raw.get_message_by_name("RPDO1_J3").encode(
        {"Controlword": 0x0F, "TargetVelocity": -1.2345678})
    frame = codec.state(6, 0x1237, 2.5, -0.75)
    assert bytes(frame.data) == raw.get_message_by_name("TPDO1_J7").encode(
        {"Statusword": 0x1237, "PositionActual": 2.5, "VelocityActual": -0.75})
    assert codec.decode(frame)[2] == raw.get_message_by_name("TPDO1_J7").decode(bytes(frame.data), decode_choices=False)
    sensor = SensorCodec()
    sraw = cantools.database.load_file(dbc_path("sensor.dbc"), database_format="dbc").get_message_by_name("FT_Force")
    frame = sensor.force(0.0, 1.5, 1e9, 300)  # Fz saturates, the counter wraps
    assert bytes(frame.data) == sraw.encode({"Fx": 0.0, "Fy": 1.5, "Fz": 327.67, "Status": 0, "Counter": 44})
    assert sensor.decode_force(frame) == (0.0, 1.5, 327.67)


def test_layouts_off_the_fast_path_stay_with_cantools():
    big = cantools.database.can.Message(0x123, "Big", 2, [cantools.database.can.Signal("S", 7, 16, "big_endian")])
    assert fast_message(big) is big
    flt = cantools.database.can.Message(0x124, "Flt", 4, [cantools.database.can.Signal(
        "F", 0, 32, "little_endian", conversion=cantools.database.conversion.BaseConversion.factory(
            1, 0, None, True))])
    assert fast_message(flt) is flt


def test_unknown_attributes_are_the_messages():
    fast = FAST[0]
    assert fast.signals is MESSAGES[0].signals and fast.get_signal_by_name is not None
    with pytest.raises(AttributeError):
        fast.no_such_attribute  # noqa: B018


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8))
def test_force_frames_decode_as_cantools_decodes_them(payload):
    import can

    sensor = SensorCodec()
    raw = cantools.database.load_file(dbc_path("sensor.dbc"), database_format="dbc").get_message_by_name("FT_Force")
    want = raw.decode(payload, decode_choices=False)
    frame = can.Message(arbitration_id=raw.frame_id, is_extended_id=False, data=payload)
    assert sensor._force_names is not None  # the compiled layout's decode
    got = sensor.decode_force(frame)
    assert got == tuple(float(want[name]) for name in ("Fx", "Fy", "Fz"))
    assert all(type(x) is float for x in got)
    sensor._force_names = None  # the Python loop over the three signals
    assert sensor.decode_force(frame) == got


def test_a_64_bit_signal_takes_the_python_loop_and_matches_cantools():
    sig = cantools.database.can.Signal("Wide", 0, 64, "little_endian", is_signed=False)
    msg = cantools.database.can.Message(0x125, "Wide", 8, [sig])
    fast = fast_message(msg)
    assert isinstance(fast, FastMessage) and fast._compiled is None
    for value in (0, 1, 2**53 + 1, 2**64 - 1):
        assert fast.encode({"Wide": value}) == msg.encode({"Wide": value})
        assert fast.decode(msg.encode({"Wide": value})) == msg.decode(msg.encode({"Wide": value}))


def test_large_ints_and_non_finite_values_are_cantools_outcomes():
    arm = cantools.database.load_file(dbc_path("arm.dbc"), database_format="dbc")
    msg = arm.get_message_by_name("RPDO1_J1")
    fast = fast_message(msg)
    for velocity in (2**60, -2**60, math.inf, -math.inf, math.nan, True, 3):
        for strict in (True, False):
            values = {"Controlword": 0x0F, "TargetVelocity": velocity}
            assert _outcome(lambda v=values, s=strict: fast.encode(dict(v), strict=s)) == \
                _outcome(lambda v=values, s=strict: msg.encode(dict(v), strict=s))
