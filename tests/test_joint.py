import math

import can
import numpy as np
import pytest

from firmware_emu import cia402
from firmware_emu.cia402 import DriveState
from firmware_emu.joint import REASON_MALFORMED, REASON_OUT_OF_RANGE, REASON_WATCHDOG, JointConfig, JointNode
from hil.core.plant import PlantState, Segment
from hil.core.protocol import (
    CW_ENABLE_OPERATION,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_PREOPERATIONAL,
    NMT_START,
    ArmCodec,
)

CODEC = ArmCodec(range(1, 8))


def make_joint(**kw):
    cfg = dict(node_id=3, index=2, accel=10.0, max_velocity=2.0, turnaround=0.0002, heartbeat_period=0.0,
               watchdog_timeout=0.5)
    cfg.update(kw)
    plant = PlantState(7)
    return JointNode(JointConfig(**cfg), CODEC, plant), plant


def enabled_joint(**kw):
    joint, plant = make_joint(**kw)
    joint.start(0.0)
    joint.on_frame(0.0, CODEC.nmt(NMT_START, 0))
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
        joint.on_frame(0.0, CODEC.command(2, cw, 0.0))
    joint.responses.clear()
    assert joint.drive is DriveState.OPERATION_ENABLED
    return joint, plant


def emcy_reasons(frames):
    out = []
    for f in frames:
        decoded = CODEC.decode(f)
        if decoded and decoded[0] == "emcy":
            out.append(int(decoded[2]["Reason"]))
    return out


def test_segment_constant_acceleration_then_constant_velocity():
    seg = Segment(t0=1.0, q0=0.5, v0=0.0, target=1.0, accel=10.0)
    assert seg.t_reach == pytest.approx(1.1)
    q, v = seg.at(1.05)
    assert v == pytest.approx(0.5) and q == pytest.approx(0.5 + 0.5 * 10 * 0.05 ** 2)
    q, v = seg.at(1.3)
    assert v == 1.0 and q == pytest.approx(0.5 + 0.05 + 0.2)
    down = seg.retarget(1.3, -1.0)
    assert down.at(1.4)[1] == pytest.approx(0.0)
    assert down.at(1.5)[1] == pytest.approx(-1.0)


def test_boots_with_bootup_heartbeat_then_preoperational():
    joint, plant = make_joint(heartbeat_period=0.1)
    out = joint.start(0.0)
    assert CODEC.decode(out[0])[0] == "heartbeat" and CODEC.heartbeat_state(CODEC.decode(out[0])[2]) == HB_BOOTUP
    assert joint.nmt_state == HB_PREOPERATIONAL
    assert plant.segments[2] is not None
    hb = joint.on_timer(0.1)
    assert CODEC.heartbeat_state(CODEC.decode(hb[0])[2]) == HB_PREOPERATIONAL


def test_commands_ignored_until_nmt_start():
    joint, _ = make_joint()
    joint.start(0.0)
    joint.on_frame(0.0, CODEC.command(2, CW_SHUTDOWN, 0.0))
    assert joint.drive is DriveState.SWITCH_ON_DISABLED and not joint.responses
    joint.on_frame(0.0, CODEC.nmt(NMT_START, 5))  # another node
    assert joint.nmt_state == HB_PREOPERATIONAL
    joint.on_frame(0.0, CODEC.nmt(NMT_START, 3))
    assert joint.nmt_state == HB_OPERATIONAL


def test_cia402_state_machine():
    s = DriveState.SWITCH_ON_DISABLED
    assert cia402.next_state(s, CW_ENABLE_OPERATION) is s  # needs shutdown first
    s = cia402.next_state(s, CW_SHUTDOWN)
    assert s is DriveState.READY_TO_SWITCH_ON
    s = cia402.next_state(s, CW_SWITCH_ON)
    assert s is DriveState.SWITCHED_ON
    s = cia402.next_state(s, CW_ENABLE_OPERATION)
    assert s is DriveState.OPERATION_ENABLED
    assert cia402.next_state(s, 0x00) is DriveState.SWITCH_ON_DISABLED
    assert cia402.state_of(cia402.statusword(s, warning=True)) is DriveState.OPERATION_ENABLED
    assert cia402.next_state(DriveState.FAULT, 0x80) is DriveState.SWITCH_ON_DISABLED


def test_command_accelerates_at_constant_rate_and_answers_after_turnaround():
    joint, plant = enabled_joint()
    assert joint.on_frame(1.0, CODEC.command(2, CW_ENABLE_OPERATION, 1.0)) == []
    assert joint.next_wakeup() == pytest.approx(1.0002)
    q_start = joint.config.q0
    out = joint.on_timer(1.0002)
    kind, index, values = CODEC.decode(out[0])
    status, pos, vel = CODEC.state_fields(values)
    assert kind == "state" and index == 2
    assert vel == pytest.approx(10 * 0.0002, abs=1e-4)
    assert cia402.state_of(status) is DriveState.OPERATION_ENABLED
    q, v = plant.segments[2].at(1.05)
    assert v == pytest.approx(0.5) and q == pytest.approx(q_start + 0.5 * 10 * 0.05 ** 2)
    assert plant.segments[2].at(1.2)[0] == pytest.approx(q_start + 0.05 + 0.1)


def test_synchronous_mode_latches_until_sync():
    joint, plant = enabled_joint(sync_mode=True)
    joint.on_frame(1.0, CODEC.command(2, CW_ENABLE_OPERATION, 1.0))
    assert plant.segments[2].target == 0.0 and joint.pending == 1.0
    joint.on_frame(1.01, CODEC.command(2, CW_ENABLE_OPERATION, -0.5))  # the newer command wins
    joint.on_frame(1.02, CODEC.sync())
    assert plant.segments[2].target == -0.5 and plant.segments[2].t0 == 1.02
    assert joint.pending is None
    joint.on_frame(1.03, CODEC.sync())  # nothing latched: no change
    assert plant.segments[2].t0 == 1.02


def test_out_of_range_command_is_rejected_with_emcy_and_target_held():
    joint, plant = enabled_joint()
    joint.on_frame(1.0, CODEC.command(2, CW_ENABLE_OPERATION, 0.3))
    out = joint.on_frame(1.1, CODEC.command(2, CW_ENABLE_OPERATION, 2.5))  # DBC allows it, the joint does not
    assert emcy_reasons(out) == [REASON_OUT_OF_RANGE]
    assert plant.segments[2].target == 0.3


def test_watchdog_ramps_to_zero_and_reports():
    joint, plant = enabled_joint(watchdog_timeout=0.5)
    joint.on_frame(1.0, CODEC.command(2, CW_ENABLE_OPERATION, 1.0))
    joint.on_frame(1.3, CODEC.master_heartbeat(HB_OPERATIONAL))  # feeds the watchdog
    joint.on_timer(1.0002)
    assert joint.watchdog_deadline == pytest.approx(1.8)
    out = joint.on_timer(1.8)
    assert REASON_WATCHDOG in emcy_reasons(out)
    assert plant.segments[2].target == 0.0 and plant.segments[2].at(1.95)[1] == 0.0
    assert joint.warning
    status = CODEC.state_fields(CODEC.decode(joint._state_frame(1.9))[2])[0]
    assert status & cia402.WARNING_BIT


def test_malformed_and_unknown_frames_are_counted_not_fatal():
    joint, plant = enabled_joint()
    short = can.Message(arbitration_id=0x203, data=b"\x0f\x00", is_extended_id=False)
    out = joint.on_frame(1.0, short)
    assert emcy_reasons(out) == [REASON_MALFORMED]
    assert joint.stats.malformed == 1
    joint.on_frame(1.0, can.Message(arbitration_id=0x5A5, data=b"\x01", is_extended_id=False))
    joint.on_frame(1.0, can.Message(arbitration_id=0x203, is_remote_frame=True, dlc=6, is_extended_id=False))
    assert joint.stats.unknown == 1 and joint.stats.malformed == 2
    joint.on_frame(1.0, CODEC.command(4, CW_ENABLE_OPERATION, 1.0))  # another joint's command
    assert plant.segments[2].target == 0.0


def test_leaving_operation_enabled_stops_the_joint():
    joint, plant = enabled_joint()
    joint.on_frame(1.0, CODEC.command(2, CW_ENABLE_OPERATION, 1.0))
    joint.on_frame(1.2, CODEC.command(2, CW_SWITCH_ON, 1.0))  # disable operation
    assert joint.drive is DriveState.SWITCHED_ON
    assert plant.segments[2].target == 0.0


def test_heartbeat_keeps_its_period():
    joint, _ = make_joint(heartbeat_period=0.1)
    joint.start(0.0)
    times = []
    t = 0.0
    for _ in range(5):
        t = joint.next_wakeup()
        joint.on_timer(t)
        times.append(t)
    assert times == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert math.isinf(make_joint(heartbeat_period=0)[0].next_wakeup())


def test_acceptance_filters_pass_exactly_what_the_joint_uses():
    joint, _ = make_joint()
    wanted = {f["can_id"] for f in joint.acceptance_filters("arm")}
    assert wanted == {0x000, 0x080, 0x77F, 0x203, 0x303, 0x603}  # NMT, SYNC, master heartbeat, RPDO1, RPDO2, SDO


def test_plant_history_gives_the_positions_each_segment_gave_at_its_time():
    plant = PlantState(2, history=True)
    plant.publish(0, Segment(t0=-0.1, q0=0.5, v0=0.0, target=0.0, accel=10.0))
    plant.publish(1, Segment(t0=-0.1, q0=-1.0, v0=0.0, target=0.0, accel=10.0))
    times = [i * 0.001 for i in range(400)]
    expected = []
    for k, t in enumerate(times):  # retarget as a joint does, and read as a live probe would
        if k % 37 == 0:
            plant.publish(k % 2, plant.segments[k % 2].retarget(t, (-1) ** k * 0.3 * k / 400))
        expected.append(plant.positions(t))
    np.testing.assert_allclose(plant.positions_many(times), expected, rtol=0, atol=1e-15)
    with pytest.raises(RuntimeError, match="no history"):
        PlantState(2).positions_many(times)


def test_state_frames_saturate_where_their_signals_end():
    """A position or velocity beyond what the DBC signal holds is sent at its limit, not a crash."""
    from hil.core.protocol import encodable_range

    position = CODEC._state[2].get_signal_by_name("PositionActual")
    assert encodable_range(position) == (-2147.48, 2147.48)
    for q, v in ((5000.0, 9.0), (-1e9, -1e9)):
        fields = CODEC.state_fields(CODEC.decode(CODEC.state(2, 0x27, q, v))[2])
        assert fields[1] == pytest.approx(math.copysign(2147.48, q)) and fields[2] == pytest.approx(
            3.2767 if v > 0 else -3.2768)


def test_encodable_range_of_signals_without_declared_limits():
    from types import SimpleNamespace

    from hil.core.protocol import encodable_range

    def sig(**kw):
        base = dict(is_float=False, length=8, is_signed=False, scale=0.5, offset=10.0, minimum=None, maximum=None)
        return SimpleNamespace(**{**base, **kw})

    assert encodable_range(sig()) == (10.0, 137.5)
    assert encodable_range(sig(is_signed=True, scale=-1.0, offset=0.0)) == (-127.0, 128.0)
    assert encodable_range(sig(minimum=20.0)) == (20.0, 137.5)
    assert encodable_range(sig(is_float=True, length=32)) == (-math.inf, math.inf)
