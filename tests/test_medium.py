import can
import pytest

from hil.core.medium import Medium
from hil.core.timing import frame_bits


def frame(ident, data=b"\x00"):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False)


def test_lowest_id_wins_when_the_bus_goes_idle():
    bus = Medium("arm", 500_000)
    first = frame(0x300)
    bus.submit(0.0, first)
    assert bus.try_start(0.0)
    # while 0x300 is on the wire, three more queue up
    for ident in (0x700, 0x181, 0x080):
        bus.submit(0.0001, frame(ident))
    order = []
    t = 0.0
    while not (bus.idle and bus.queued == 0):
        t = bus.next_event()
        delivered, _ = bus.finish(t)
        order.append((delivered.arbitration_id, delivered.timestamp))
        bus.try_start(t)
    assert [i for i, _ in order] == [0x300, 0x080, 0x181, 0x700]


def test_one_frame_at_a_time_delivered_at_end_of_frame():
    bus = Medium("arm", 1_000_000)
    a, b = frame(0x10), frame(0x20)
    bus.submit(0.0, a)
    bus.submit(0.0, b)
    bus.try_start(0.0)
    assert not bus.try_start(0.0)  # busy
    end_a = frame_bits(a) / 1e6
    assert bus.finish(end_a - 1e-9) is None
    assert bus.finish(end_a)[0] is a and a.timestamp == pytest.approx(end_a)
    bus.try_start(end_a)
    end_b = end_a + frame_bits(b) / 1e6
    assert bus.finish(end_b)[0] is b
    assert bus.stats.busy_time == pytest.approx(end_b)
    assert bus.stats.load(2 * end_b) == pytest.approx(0.5)
    assert bus.stats.per_id == {0x10: 1, 0x20: 1}
    assert bus.stats.max_wait == pytest.approx(end_a)


def test_equal_ids_keep_submission_order_and_standard_beats_extended():
    bus = Medium("arm", 1_000_000)
    x1, x2 = frame(0x55, b"\x01"), frame(0x55, b"\x02")
    ext = can.Message(arbitration_id=0x55 << 18, data=b"", is_extended_id=True)
    for f in (ext, x1, x2):
        bus.submit(0.0, f)
    got = []
    t = 0.0
    while bus.try_start(t) or not bus.idle:
        t = bus.next_event()
        got.append(bus.finish(t)[0])
    assert got == [x1, x2, ext]


def test_late_reader_replays_the_bus_as_it_was():
    """Live, the bus process learns of frames after they were sent: with back_to_back, the frame that
    was alone on the idle bus starts when it was sent, and the rest arbitrate at its end."""
    bus = Medium("arm", 500_000)
    alone, later = frame(0x300), frame(0x100)
    bus.submit(1.0, alone)  # sent at 1.0 on an idle bus ...
    bus.submit(1.00005, later)  # ... the lower identifier 50 us later, while 0x300 is on the wire
    assert bus.try_start(1.002, back_to_back=True)  # both read at 2 ms
    start, end, current, _ = bus.current
    assert current is alone and start == 1.0 and end == pytest.approx(1.0 + frame_bits(alone) / 500_000)
    bus.finish(1.002)
    assert bus.try_start(1.002, back_to_back=True)
    start, _, current, _ = bus.current
    assert current is later and start == pytest.approx(end)  # back to back, not at the time of reading
    bus.finish(1.01)
    # frames sent together still go lowest identifier first
    together = [frame(0x700), frame(0x181), frame(0x080)]
    for f in together:
        bus.submit(2.0, f)
    order = []
    t = 2.001
    while bus.try_start(t, back_to_back=True):
        order.append(bus.current[2].arbitration_id)
        t = max(t, bus.next_event())
        bus.finish(t)
    assert order == [0x080, 0x181, 0x700]
