"""The joints as CANopen slaves, frame by frame: SDO server, NMT, PDO mapping, CiA 402, position
limits, the EDS and its agreement with the DBC (read with the `canopen` package and cantools)."""

import dataclasses
import io
import logging
import math
import struct

import can
import canopen
import cantools
import numpy as np
import pytest
from canopen.profiles.p402 import State402

from dbc import path as dbc_path
from firmware_emu import cia402
from firmware_emu import od as odmod
from firmware_emu.cia402 import DriveState
from firmware_emu.joint import EMCY_POSITION_LIMIT, JointConfig, JointNode, limit_crossing
from firmware_emu.sdo import SdoServer
from hil.core.plant import PlantState, Segment
from hil.core.protocol import (
    CW_ENABLE_OPERATION,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_PREOPERATIONAL,
    NMT_PREOP,
    NMT_RESET_COMM,
    NMT_RESET_NODE,
    NMT_START,
    ArmCodec,
)

CODEC = ArmCodec(range(1, 8))
NID = 3


def make_joint(**kw):
    cfg = dict(node_id=NID, index=NID - 1, accel=10.0, max_velocity=2.0, turnaround=0.0002, heartbeat_period=0.1,
               watchdog_timeout=0.0)
    cfg.update(kw)
    plant = PlantState(7)
    joint = JointNode(JointConfig(**cfg), CODEC, plant)
    joint.start(0.0)
    return joint, plant


def sdo(joint, data: bytes, now=0.0):
    """One SDO request; the response's data (None if none)."""
    out = joint.on_frame(now, can.Message(arbitration_id=0x600 + NID, data=data.ljust(8, b"\0")[:8] if len(data) <= 8
                                          else data, is_extended_id=False))
    responses = [f for f in out if f.arbitration_id == 0x580 + NID]
    return bytes(responses[0].data) if responses else None


def upload(joint, index, sub=0):
    return sdo(joint, struct.pack("<BHB", 0x40, index, sub))


def download(joint, index, sub, payload: bytes):
    n = 4 - len(payload)
    return sdo(joint, struct.pack("<BHB", 0x23 | (n << 2), index, sub) + payload.ljust(4, b"\0"))


def abort_code(response):
    assert response[0] == 0x80, response.hex()
    return struct.unpack_from("<L", response, 4)[0]


def enable(joint, now=0.0):
    joint.on_frame(now, CODEC.nmt(NMT_START, 0))
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
        joint.on_frame(now, CODEC.command(NID - 1, cw, 0.0))
    joint.responses.clear()
    assert joint.drive is DriveState.OPERATION_ENABLED


# -- CiA 402 --------------------------------------------------------------------------------------

def test_every_drive_statusword_decodes_with_our_masks_and_the_canopen_packages():
    names = {state: state.name.replace("_", " ") for state in DriveState}
    for state in DriveState:
        for extra in (0, 0x0010, 0x0200, 0x0400, 0x0080 | 0x0200):
            word = cia402.statusword(state) | extra
            if state.value & 0x20 == 0 and extra & 0x10 and state in (DriveState.QUICK_STOP_ACTIVE,):
                continue
            assert cia402.state_of(word) is state
            matches = [name for name, (mask, value) in State402.SW_MASK.items() if word & mask == value]
            assert names[state] in matches, (hex(word), matches)


def test_a_real_drives_fault_statusword_decodes_as_fault():
    for word in (0x0238, 0x0218, 0x0208, 0x0008, 0x0628):
        assert cia402.state_of(word) is DriveState.FAULT
    assert cia402.state_of(0x0237) is DriveState.OPERATION_ENABLED
    assert cia402.state_of(0x0250) is DriveState.SWITCH_ON_DISABLED
    assert cia402.state_of(0x0217) is DriveState.QUICK_STOP_ACTIVE
    assert cia402.state_of(0x021F) is DriveState.FAULT_REACTION_ACTIVE


@pytest.mark.parametrize("state, cw, after", [
    (DriveState.SWITCH_ON_DISABLED, 0x06, DriveState.READY_TO_SWITCH_ON),  # 2
    (DriveState.READY_TO_SWITCH_ON, 0x07, DriveState.SWITCHED_ON),  # 3
    (DriveState.READY_TO_SWITCH_ON, 0x0F, DriveState.OPERATION_ENABLED),  # 3 + 4
    (DriveState.SWITCHED_ON, 0x0F, DriveState.OPERATION_ENABLED),  # 4
    (DriveState.OPERATION_ENABLED, 0x07, DriveState.SWITCHED_ON),  # 5
    (DriveState.SWITCHED_ON, 0x06, DriveState.READY_TO_SWITCH_ON),  # 6
    (DriveState.READY_TO_SWITCH_ON, 0x00, DriveState.SWITCH_ON_DISABLED),  # 7
    (DriveState.READY_TO_SWITCH_ON, 0x02, DriveState.SWITCH_ON_DISABLED),  # 7 (quick stop)
    (DriveState.OPERATION_ENABLED, 0x06, DriveState.READY_TO_SWITCH_ON),  # 8
    (DriveState.OPERATION_ENABLED, 0x00, DriveState.SWITCH_ON_DISABLED),  # 9
    (DriveState.SWITCHED_ON, 0x00, DriveState.SWITCH_ON_DISABLED),  # 10
    (DriveState.SWITCHED_ON, 0x02, DriveState.SWITCH_ON_DISABLED),  # 10 (quick stop)
    (DriveState.OPERATION_ENABLED, 0x02, DriveState.QUICK_STOP_ACTIVE),  # 11
    (DriveState.QUICK_STOP_ACTIVE, 0x00, DriveState.SWITCH_ON_DISABLED),  # 12
    (DriveState.QUICK_STOP_ACTIVE, 0x0F, DriveState.OPERATION_ENABLED),  # 16
    (DriveState.SWITCH_ON_DISABLED, 0x0F, DriveState.SWITCH_ON_DISABLED),  # no transition
    (DriveState.FAULT, 0x06, DriveState.FAULT),
    (DriveState.FAULT_REACTION_ACTIVE, 0x80, DriveState.FAULT_REACTION_ACTIVE),
    (DriveState.NOT_READY_TO_SWITCH_ON, 0x06, DriveState.NOT_READY_TO_SWITCH_ON),
])
def test_cia402_transitions(state, cw, after):
    assert cia402.next_state(state, cw) is after


def test_fault_reset_is_a_rising_edge_of_bit_7():
    assert cia402.next_state(DriveState.FAULT, 0x80, previous=0x0F) is DriveState.SWITCH_ON_DISABLED  # 15
    assert cia402.next_state(DriveState.FAULT, 0x80, previous=0x80) is DriveState.FAULT
    assert cia402.next_state(DriveState.OPERATION_ENABLED, 0x8F) is DriveState.OPERATION_ENABLED


# -- SDO server ------------------------------------------------------------------------------------

def test_expedited_upload_of_the_identity_and_segmented_upload_of_the_device_name():
    joint, _ = make_joint()
    assert upload(joint, 0x1018, 4) == struct.pack("<BHBL", 0x43, 0x1018, 4, NID)
    assert upload(joint, 0x1000) == struct.pack("<BHBL", 0x43, 0x1000, 0, odmod.DEVICE_TYPE)
    assert upload(joint, 0x1017) == struct.pack("<BHBHxx", 0x4B, 0x1017, 0, 100)
    first = upload(joint, 0x1008)
    assert first[0] == 0x41 and struct.unpack_from("<L", first, 4)[0] == len(odmod.DEVICE_NAME)
    text, toggle = b"", 0
    while True:
        seg = sdo(joint, bytes([0x60 | toggle]))
        assert seg[0] & 0x10 == toggle
        text += seg[1:8 - ((seg[0] >> 1) & 7)]
        toggle ^= 0x10
        if seg[0] & 1:
            break
    assert text.decode() == odmod.DEVICE_NAME


def test_sdo_abort_codes():
    joint, _ = make_joint()
    assert abort_code(upload(joint, 0x1234)) == 0x06020000  # no object
    assert abort_code(upload(joint, 0x1018, 9)) == 0x06090011  # no sub-index
    assert abort_code(upload(joint, 0x1017, 1)) == 0x06090011
    assert abort_code(download(joint, 0x1000, 0, b"\1\0\0\0")) == 0x06010002  # read only
    assert abort_code(download(joint, 0x1017, 0, b"\1\0\0\0")) == 0x06070012  # too long for UNSIGNED16
    assert abort_code(download(joint, 0x1017, 0, b"\1")) == 0x06070013  # too short
    assert abort_code(download(joint, 0x1600, 0, b"\x09")) == 0x06090031  # more than 8 mapped objects
    assert abort_code(download(joint, 0x6083, 0, b"\0\0\0\0")) == 0x06090032  # acceleration 0
    assert abort_code(download(joint, 0x6060, 0, b"\x01")) == 0x06090030  # profile position: not offered
    assert abort_code(sdo(joint, bytes([0xC0]))) == 0x05040001  # block upload
    assert abort_code(sdo(joint, bytes([0x60]))) == 0x05040001  # a segment with no transfer
    # a segmented download of the wrong size, and a toggle bit that does not alternate
    assert sdo(joint, struct.pack("<BHBL", 0x21, 0x1017, 0, 2)) == struct.pack("<BHB4x", 0x60, 0x1017, 0)
    assert abort_code(sdo(joint, bytes([0x09, 1, 0, 0]))) == 0x06070010  # 3 bytes, 2 announced
    assert sdo(joint, struct.pack("<BHBL", 0x21, 0x1017, 0, 2)) is not None
    assert abort_code(sdo(joint, bytes([0x1D, 50, 0]))) == 0x05030000
    assert joint.value(0x1017) == 100  # nothing was written


def test_write_only_abort_from_the_sdo_server_alone():
    class Obj:
        readable, writable = False, True

    class Access:
        def find(self, index, subindex):
            return Obj()

    server = SdoServer(Access())
    assert abort_code(server.request(struct.pack("<BHB4x", 0x40, 0x2100, 0))) == 0x06010001


def test_bad_sdo_frames_never_crash_and_short_ones_are_ignored():
    joint, _ = make_joint()
    for data in (b"", b"\x40", b"\x40\x18\x10", bytes(7)):
        out = joint.on_frame(0.0, can.Message(arbitration_id=0x600 + NID, data=data, is_extended_id=False))
        assert out == []
    assert joint.stats.malformed == 4
    out = joint.on_frame(0.0, can.Message(arbitration_id=0x600 + NID, is_remote_frame=True, dlc=8,
                                          is_extended_id=False))
    assert out == []
    for command in range(256):  # every command byte, any index: an answer or silence, no exception
        sdo(joint, bytes([command, 0x17, 0x10, 0, 1, 2, 3, 4]))
    assert sdo(joint, bytes([0x80, 0x17, 0x10, 0, 0, 0, 0, 0])) is None  # an abort is not answered


def test_segmented_download_then_expedited_download_change_the_heartbeat_period():
    joint, _ = make_joint()
    assert sdo(joint, struct.pack("<BHBL", 0x21, 0x1017, 0, 2)) is not None
    assert sdo(joint, bytes([0x0B, 50, 0])) == bytes([0x20]) + bytes(7)  # last segment, 2 bytes
    assert joint.value(0x1017) == 50 and joint.heartbeat_period == 0.05
    assert download(joint, 0x1017, 0, struct.pack("<H", 20)) == struct.pack("<BHB4x", 0x60, 0x1017, 0)
    assert joint.next_wakeup() == pytest.approx(0.02)


# -- NMT -------------------------------------------------------------------------------------------

def test_reset_node_and_reset_communication_end_in_a_boot_up_message():
    joint, _ = make_joint()
    enable(joint)
    download(joint, 0x1017, 0, struct.pack("<H", 20)) if joint.nmt_state != HB_OPERATIONAL else None
    joint.on_frame(0.1, CODEC.nmt(NMT_PREOP, NID))
    assert joint.nmt_state == HB_PREOPERATIONAL
    download(joint, 0x1017, 0, struct.pack("<H", 20))
    download(joint, 0x6083, 0, struct.pack("<L", 5_000_000))
    for command, keeps_accel in ((NMT_RESET_COMM, True), (NMT_RESET_NODE, False)):
        out = joint.on_frame(0.2, CODEC.nmt(command, NID))
        assert [CODEC.heartbeat_state(CODEC.decode(f)[2]) for f in out] == [HB_BOOTUP]
        assert joint.nmt_state == HB_PREOPERATIONAL and joint.drive is DriveState.SWITCH_ON_DISABLED
        assert joint.value(0x1017) == 100 and joint.next_wakeup() == pytest.approx(0.3)
        assert (joint.value(0x6083) == 5_000_000) is keeps_accel


# -- PDOs ------------------------------------------------------------------------------------------

def test_default_mapping_frames_are_the_dbcs():
    joint, _ = make_joint()
    enable(joint)
    joint.on_frame(1.0, CODEC.command(NID - 1, CW_ENABLE_OPERATION, 1.234567))
    frame = joint.on_timer(1.0002)[0]
    kind, index, values = CODEC.decode(frame)
    assert kind == "state" and frame.arbitration_id == 0x180 + NID
    q, v = joint.segment.at(1.0002)
    assert bytes(frame.data) == bytes(CODEC.state(NID - 1, cia402.statusword(DriveState.OPERATION_ENABLED), q, v).data)
    assert joint.value(0x60FF) == 0 and joint.target == pytest.approx(1.234567)


def test_a_tpdo_remapped_and_made_sync_cyclic_in_pre_operational():
    joint, _ = make_joint()
    assert download(joint, 0x1801, 1, struct.pack("<L", 0x80000280 + NID))[0] == 0x60
    assert download(joint, 0x1A01, 0, b"\0")[0] == 0x60
    assert download(joint, 0x1A01, 1, struct.pack("<L", 0x60640020))[0] == 0x60
    assert download(joint, 0x1A01, 2, struct.pack("<L", 0x60410010))[0] == 0x60
    assert abort_code(download(joint, 0x1A01, 3, struct.pack("<L", 0x10170010))) == 0x06040041  # not mappable
    assert download(joint, 0x1A01, 0, b"\2")[0] == 0x60
    assert abort_code(download(joint, 0x1A01, 1, struct.pack("<L", 0x60640020))) == 0x06010000  # sub 0 not 0
    assert download(joint, 0x1801, 2, b"\2")[0] == 0x60  # every 2nd SYNC
    assert download(joint, 0x1801, 1, struct.pack("<L", 0x280 + NID))[0] == 0x60
    enable(joint)
    assert abort_code(download(joint, 0x1801, 2, b"\1")) == 0x08000022  # not in operational
    frames = [f for k in range(6) for f in joint.on_frame(1.0 + k * 0.01, CODEC.sync())]
    assert [f.arbitration_id for f in frames] == [0x280 + NID] * 3
    assert len(frames[0].data) == 6
    position, status = struct.unpack("<lH", frames[0].data)
    assert position == round(joint.config.q0 * 1e6) and cia402.state_of(status) is DriveState.OPERATION_ENABLED


def test_joints_of_one_configuration_share_their_dictionary_but_not_its_values_or_mapping():
    """A sweep's runs build each joint's object dictionary once (firmware_emu.joint._dictionary): what
    one joint is written by SDO stays its own."""
    remapped, _ = make_joint()
    assert download(remapped, 0x1017, 0, struct.pack("<H", 250))[0] == 0x60
    assert download(remapped, 0x1801, 1, struct.pack("<L", 0x80000280 + NID))[0] == 0x60
    assert download(remapped, 0x1A01, 0, b"\0")[0] == 0x60
    assert download(remapped, 0x1A01, 1, struct.pack("<L", 0x60640020))[0] == 0x60
    assert download(remapped, 0x1A01, 0, b"\1")[0] == 0x60
    assert download(remapped, 0x1801, 1, struct.pack("<L", 0x280 + NID))[0] == 0x60
    fresh, _ = make_joint()
    assert fresh.od is remapped.od  # shared
    assert remapped.values[(0x1017, 0)] == 250 and fresh.values[(0x1017, 0)] == 100
    assert remapped.tpdos[1].valid and not fresh.tpdos[1].valid
    assert remapped.values[(0x1A01, 1)] == 0x60640020 and fresh.values == make_joint()[0].values
    other = JointNode(dataclasses.replace(fresh.config, q0=0.25), CODEC, PlantState(7))
    assert other.od is not fresh.od  # another configuration: its own


def test_sync_and_emcy_identifiers_written_by_sdo_take_effect():
    joint, _ = make_joint(sync_mode=True)
    assert download(joint, 0x1005, 0, struct.pack("<L", 0x0F0)) == bytes([0x60, 0x05, 0x10, 0, 0, 0, 0, 0])
    assert 0x0F0 in {f["can_id"] for f in joint.acceptance_filters("arm")}
    download(joint, 0x1014, 0, struct.pack("<L", 0x0A3))
    enable(joint)
    out = joint.on_frame(0.0, can.Message(arbitration_id=0x200 + NID, data=b"\x0f", is_extended_id=False))
    assert [f.arbitration_id for f in out] == [0x0A3]  # the short command's EMCY, on the new identifier
    download(joint, 0x1014, 0, struct.pack("<L", 0x80000000 | 0x0A3))  # bit 31: EMCY off
    out = joint.on_frame(0.1, can.Message(arbitration_id=0x200 + NID, data=b"\x0f", is_extended_id=False))
    assert out == [] and joint.emcy_sent == 2


def test_two_rpdos_cannot_share_an_identifier():
    joint, _ = make_joint()
    download(joint, 0x1401, 1, struct.pack("<L", 0x80000000 | 0x300 + NID))  # RPDO2 invalid first
    response = download(joint, 0x1401, 1, struct.pack("<L", 0x200 + NID))  # RPDO1's identifier, valid
    assert abort_code(response) == 0x06090030


def test_short_command_frames_get_an_emcy():
    joint, _ = make_joint()
    enable(joint)
    out = joint.on_frame(1.0, can.Message(arbitration_id=0x200 + NID, data=b"\x0f\0", is_extended_id=False))
    assert [CODEC.decode(f)[2]["ErrorCode"] for f in out] == [0x8210]


# -- limits ----------------------------------------------------------------------------------------

def test_limit_crossing_is_exact_in_both_phases():
    seg = Segment(t0=0.0, q0=0.0, v0=0.0, target=1.0, accel=10.0)  # ramp for 0.1 s (0.05 rad), then 1 rad/s
    t = limit_crossing(seg, 0.0, -1.0, 0.02)
    assert t == pytest.approx(math.sqrt(0.02 * 2 / 10)) and seg.at(t)[0] == pytest.approx(0.02, abs=1e-12)
    t = limit_crossing(seg, 0.0, -1.0, 0.5)
    assert t == pytest.approx(0.1 + 0.45) and seg.at(t)[0] == pytest.approx(0.5, abs=1e-12)
    assert limit_crossing(seg, 0.0, -0.5, math.inf) == math.inf  # moving away from the lower limit
    back = Segment(t0=0.0, q0=0.6, v0=-1.0, target=1.0, accel=10.0)  # beyond 0.5, coming back, then out
    assert limit_crossing(back, 0.0, -1.0, 0.5) == pytest.approx(0.1)  # where its velocity turns outward
    assert limit_crossing(Segment(0.0, 0.6, 0.5, 0.5, 10.0), 0.2, -1.0, 0.5) == 0.2  # beyond and moving out


def test_reaching_a_position_limit_quick_stops_faults_and_sends_emcy_0x8612():
    joint, plant = make_joint(upper=0.1, lower=-0.1, heartbeat_period=0.0)
    assert joint.value(0x607D, 1) == -100_000 and joint.value(0x607D, 2) == 100_000
    enable(joint)
    joint.on_frame(1.0, CODEC.command(NID - 1, CW_ENABLE_OPERATION, 1.0))
    joint.on_timer(1.0002)
    t_limit = 1.0 + 0.1 + 0.05  # 0.05 rad in the 0.1 s ramp, then 0.05 rad at 1 rad/s
    assert joint.next_wakeup() == pytest.approx(t_limit)
    assert plant.segments[NID - 1].at(joint.next_wakeup())[0] == pytest.approx(0.1, abs=1e-12)
    out = joint.on_timer(joint.next_wakeup())
    emcy = [CODEC.decode(f)[2] for f in out if CODEC.decode(f)[0] == "emcy"]
    assert [(e["ErrorCode"], e["Reason"]) for e in emcy] == [(EMCY_POSITION_LIMIT, 6)]
    assert emcy[0]["Detail"] == pytest.approx(0.1, abs=1e-6)
    states = [cia402.state_of(CODEC.state_fields(CODEC.decode(f)[2])[0]) for f in out if CODEC.decode(f)[0] == "state"]
    assert states == [DriveState.FAULT_REACTION_ACTIVE]
    assert plant.segments[NID - 1].target == 0.0 and joint.value(0x1001) == 1 and joint.value(0x603F) == 0x8612
    t_stop = joint.next_wakeup()
    assert t_stop == pytest.approx(t_limit + 0.1)  # decelerated with `accel`
    out = joint.on_timer(t_stop)
    assert [cia402.state_of(CODEC.state_fields(CODEC.decode(f)[2])[0]) for f in out] == [DriveState.FAULT]
    assert joint.on_frame(t_stop, CODEC.command(NID - 1, CW_ENABLE_OPERATION, -1.0)) == []  # ignored in fault
    out = joint.on_frame(t_stop + 0.01, CODEC.command(NID - 1, 0x80, 0.0))  # fault reset
    assert [CODEC.decode(f)[2]["ErrorCode"] for f in out if CODEC.decode(f)[0] == "emcy"] == [0]
    assert joint.drive is DriveState.SWITCH_ON_DISABLED and joint.value(0x1001) == 0


def test_over_velocity_clamp_runs_at_the_limit_and_says_so():
    joint, plant = make_joint(over_velocity="clamp")
    enable(joint)
    assert joint.on_frame(1.0, CODEC.command(NID - 1, CW_ENABLE_OPERATION, 3.0)) == []
    assert plant.segments[NID - 1].target == 2.0
    status = CODEC.state_fields(CODEC.decode(joint.on_timer(1.0002)[0])[2])[0]
    assert status & cia402.INTERNAL_LIMIT_BIT and cia402.state_of(status) is DriveState.OPERATION_ENABLED
    with pytest.raises(ValueError, match="over_velocity"):
        make_joint(over_velocity="saturate")


def test_a_simulated_joint_driven_into_its_limit_stops_the_run_with_a_named_fault(monkeypatch):
    from hil.config import assemble, scenario
    from hil.sim.run import simulate

    original = assemble.make_joint

    def with_limit(s, index, codec, plant, sync_mode, q0, arm=None):
        joint = original(s, index, codec, plant, sync_mode, q0, arm)
        if index == 6:
            q = float(q0[index])
            joint = JointNode(dataclasses.replace(joint.config, lower=q - 0.002, upper=q + 0.002), codec, plant)
        return joint

    monkeypatch.setattr(assemble, "make_joint", with_limit)
    result = simulate(scenario.load("paper-sim"), "line", "E", 600.0, 1.0)
    assert result.metrics["fault"] == "joint 7: position limit (EMCY 0x8612)"
    assert not result.metrics["stable"]
    joint = result.nodes.joints[6]
    assert joint.drive is DriveState.FAULT and joint.last_emcy == (0x8612, 6)
    q = result.nodes.plant.segments[6].q0
    assert abs(q - float(joint.config.q0)) < 0.01  # stopped just past the limit


# -- EDS and DBC ------------------------------------------------------------------------------------

def _import(text: str, node_id: int):
    f = io.StringIO(text)
    f.name = f"joint{node_id}.eds"
    return canopen.import_od(f, node_id)


def test_the_eds_imports_without_warnings_and_its_default_mapping_is_the_dbc(caplog):
    db = cantools.database.load_file(str(dbc_path("arm.dbc")))
    for nid in range(1, 8):
        joint, _ = make_joint(node_id=nid, index=nid - 1)
        with caplog.at_level(logging.WARNING):
            od = _import(odmod.eds_text(joint.od), nid)
        assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
        for comm, mapping, message in ((0x1400, 0x1600, f"RPDO1_J{nid}"), (0x1800, 0x1A00, f"TPDO1_J{nid}")):
            msg = db.get_message_by_name(message)
            assert od[comm][1].default == msg.frame_id
            entries = [od[mapping][k].default for k in range(1, od[mapping][0].default + 1)]
            bit = 0
            for entry, sig in zip(entries, sorted(msg.signals, key=lambda s: s.start), strict=True):
                obj = od[entry >> 16]
                assert (sig.start, sig.length) == (bit, entry & 0xFF) == (bit, len(obj))
                assert sig.is_signed == (obj.data_type in (0x2, 0x3, 0x4)) and sig.byte_order == "little_endian"
                bit += sig.length
            assert bit == 8 * msg.length
            # and the message the joint builds from that mapping is laid out as the DBC's
            built, _ = joint._pdo_message(comm + 0x100, msg.frame_id + 0x400, tuple(entries), comm == 0x1400)
            assert [(s.name, s.start, s.length, s.is_signed, s.scale) for s in built.signals] == \
                   [(s.name, s.start, s.length, s.is_signed, s.scale) for s in msg.signals]


def test_every_value_of_the_eds_reads_back_as_the_joint_serves_it():
    """The canopen package reads every default, low and high limit of the EDS back as the joint's
    dictionary has it (negative ones too: the package itself writes them in a form no reader parses)."""
    from hil.config import scenario
    from hil.config.assemble import arm_codec
    from hil.config.assemble import make_joint as make_scenario_joint

    s = scenario.load("paper-robot")
    joint = make_scenario_joint(s, 0, arm_codec(s), None, False, np.zeros(7))
    assert joint.config.lower == pytest.approx(-2 * math.pi)  # the URDF's limits reach the drive
    text = odmod.eds_text(joint.od)
    assert "=0x-" not in text
    back = _import(text, 1)
    for index, obj in joint.od.items():
        for var in (obj.values() if hasattr(obj, "values") else [obj]):
            mirror = back[index] if not hasattr(obj, "values") else back[index][var.subindex]
            assert (mirror.default, mirror.min, mirror.max) == (var.default, var.min, var.max), (hex(index), var.name)


def test_the_shipped_eds_files_are_what_the_generator_writes(tmp_path):
    from hil.config import scenario
    from hil.config.eds import SHIPPED, SHIPPED_SCENARIO, write_eds

    written = write_eds(scenario.load(SHIPPED_SCENARIO), tmp_path)
    assert [p.name for p in written] == [f"joint{i}.eds" for i in range(1, 8)]
    for path in written:
        assert (SHIPPED / path.name).read_text() == path.read_text(), \
            f"{SHIPPED / path.name} is stale: run `hil eds --out {SHIPPED}`"


# -- robustness ------------------------------------------------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FRAMES = st.lists(st.tuples(st.sampled_from([0x000, 0x080, 0x77F, 0x200 + NID, 0x300 + NID, 0x600 + NID, 0x700 + NID,
                                              0x181, 0x7FF]),
                            st.binary(min_size=0, max_size=8), st.booleans()), max_size=40)


@settings(max_examples=60, deadline=None)
@given(FRAMES, st.sampled_from(["pre-operational", "enabled"]))
def test_no_frame_sequence_crashes_a_joint(frames, start):
    joint, _ = make_joint(upper=0.5, lower=-0.5)
    if start == "enabled":
        enable(joint)
    t = 1.0
    for ident, data, remote in frames:
        msg = can.Message(arbitration_id=ident, data=None if remote else data, dlc=len(data), is_remote_frame=remote,
                          is_extended_id=False)
        for out in joint.on_frame(t, msg):
            assert isinstance(out, can.Message) and out.dlc <= 8
        t = max(t + 0.001, min(joint.next_wakeup(), t + 0.01))
        joint.on_timer(t)
    assert joint.drive in DriveState
