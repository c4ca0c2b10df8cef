"""Write the shipped DBC files: ``python -m dbc.generate`` (deterministic output).

The DBC files are the source of truth for every frame layout; this script only saves typing the
identical joint blocks (`hil init` writes one for any arm with `arm_dbc(node_ids, ...)`). Identifiers follow CANopen's predefined connection set:
NMT 0x000, SYNC 0x080, EMCY 0x080+id, TPDO1 0x180+id, RPDO1 0x200+id, heartbeat 0x700+id.
Joint PDOs are laid out like a CiA 402 drive in profile velocity mode:
RPDO1 = controlword (0x6040) + target velocity (0x60FF);
TPDO1 = statusword (0x6041) + position actual (0x6064) + velocity actual (0x606C, 16 bit).
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).parent
JOINT_IDS = range(1, 8)
MASTER_ID = 0x7F
SENSOR_ID = 0x10

NMT_STATES = 'VAL_ {id} NMTState 0 "BootUp" 4 "Stopped" 5 "Operational" 127 "PreOperational" ;'

HEADER = '''VERSION ""

NS_ :
    CM_
    BA_DEF_
    BA_
    VAL_
    BA_DEF_DEF_

BS_:

BU_: {nodes}
'''


def _sig(name, start, length, signed, factor, offset, lo, hi, unit, receivers):
    sign = "-" if signed else "+"
    return (f' SG_ {name} : {start}|{length}@1{sign} ({factor:g},{offset:g}) [{lo:g}|{hi:g}] '
            f'"{unit}" {receivers}')


def velocity_range(max_velocity: float) -> float:
    """The command signal's range (rad/s or m/s): 3.2 as shipped, or the joints' velocity limit with
    10% margin, rounded up to 0.1."""
    return max(3.2, math.ceil(max_velocity * 11.0) / 10.0)


def arm_dbc(joint_ids=JOINT_IDS, command_range: float = 3.2) -> str:
    """The arm bus for joints with these node ids; the command's velocity signal carries
    +-`command_range` (see `velocity_range`), and so does the actual velocity's (its 16 bits at
    1e-4 rad/s hold +-3.2767, at 1e-3 +-32.767)."""
    joint_ids = list(joint_ids)
    actual_scale = 1e-4 if command_range <= 3.2767 else 1e-3
    actual_range = 32767 * actual_scale
    joints = [f"Joint{i}" for i in joint_ids]
    out = [HEADER.format(nodes=" ".join(["Master", *joints]))]
    comments = []
    values = []
    out.append(f"BO_ {0x000} NMT: 2 Master")
    out.append(_sig("NMT_Command", 0, 8, False, 1, 0, 0, 255, "", ",".join(joints)))
    out.append(_sig("NMT_NodeId", 8, 8, False, 1, 0, 0, 127, "", ",".join(joints)))
    values.append('VAL_ 0 NMT_Command 1 "Start" 2 "Stop" 128 "EnterPreOperational" '
                  '129 "ResetNode" 130 "ResetCommunication" ;')
    out.append("")
    out.append(f"BO_ {0x080} SYNC: 0 Master")
    comments.append(f'CM_ BO_ {0x080} "CANopen SYNC: joints in synchronous mode apply latched commands";')
    out.append("")
    for i in joint_ids:
        node = f"Joint{i}"
        out.append(f"BO_ {0x200 + i} RPDO1_J{i}: 6 Master")
        out.append(_sig("Controlword", 0, 16, False, 1, 0, 0, 65535, "", node))
        out.append(_sig("TargetVelocity", 16, 32, True, 1e-6, 0, -command_range, command_range, "rad/s", node))
        comments.append(f'CM_ BO_ {0x200 + i} "Joint {i} command: CiA 402 controlword 0x6040 and '
                        f'target velocity 0x60FF";')
        out.append("")
        out.append(f"BO_ {0x180 + i} TPDO1_J{i}: 8 {node}")
        out.append(_sig("Statusword", 0, 16, False, 1, 0, 0, 65535, "", "Master"))
        out.append(_sig("PositionActual", 16, 32, True, 1e-6, 0, -2147.483648, 2147.483647, "rad", "Master"))
        out.append(_sig("VelocityActual", 48, 16, True, actual_scale, 0, -actual_range - actual_scale, actual_range,
                        "rad/s", "Master"))
        comments.append(f'CM_ BO_ {0x180 + i} "Joint {i} state: statusword 0x6041, position actual '
                        f'0x6064, velocity actual 0x606C";')
        out.append("")
        out.append(f"BO_ {0x080 + i} EMCY_J{i}: 8 {node}")
        out.append(_sig("ErrorCode", 0, 16, False, 1, 0, 0, 65535, "", "Master"))
        out.append(_sig("ErrorRegister", 16, 8, False, 1, 0, 0, 255, "", "Master"))
        out.append(_sig("Reason", 24, 8, False, 1, 0, 0, 255, "", "Master"))
        out.append(_sig("Detail", 32, 32, True, 1e-6, 0, -2147.483648, 2147.483647, "", "Master"))
        values.append(f'VAL_ {0x080 + i} Reason 0 "None" 1 "CommandOutOfRange" 2 "CommandNotFinite" '
                      f'3 "Watchdog" 4 "MalformedFrame" 5 "NotOperational" 6 "PositionLimit" ;')
        out.append("")
        out.append(f"BO_ {0x700 + i} HB_J{i}: 1 {node}")
        out.append(_sig("NMTState", 0, 8, False, 1, 0, 0, 127, "", "Master"))
        values.append(NMT_STATES.format(id=0x700 + i))
        out.append("")
    out.append(f"BO_ {0x700 + MASTER_ID} HB_Master: 1 Master")
    out.append(_sig("NMTState", 0, 8, False, 1, 0, 0, 127, "", ",".join(joints)))
    values.append(NMT_STATES.format(id=0x700 + MASTER_ID))
    comments.append(f'CM_ BO_ {0x700 + MASTER_ID} "Master heartbeat: the joints\' watchdog listens to it";')
    out.append("")
    return "\n".join(out + comments + values) + "\n"


def sensor_dbc() -> str:
    out = [HEADER.format(nodes="Master FTSensor")]
    comments = []
    values = []
    out.append(f"BO_ {0x180 + SENSOR_ID} FT_Force: 8 FTSensor")
    for k, axis in enumerate("xyz"):
        out.append(_sig(f"F{axis}", 16 * k, 16, True, 0.01, 0, -327.68, 327.67, "N", "Master"))
    out.append(_sig("Status", 48, 8, False, 1, 0, 0, 255, "", "Master"))
    out.append(_sig("Counter", 56, 8, False, 1, 0, 0, 255, "", "Master"))
    comments.append(f'CM_ BO_ {0x180 + SENSOR_ID} "Force at the wrist F/T sensor, base frame, force on the tool";')
    out.append("")
    out.append(f"BO_ {0x280 + SENSOR_ID} FT_Torque: 6 FTSensor")
    for k, axis in enumerate("xyz"):
        out.append(_sig(f"T{axis}", 16 * k, 16, True, 0.001, 0, -32.768, 32.767, "N.m", "Master"))
    out.append("")
    out.append(f"BO_ {0x700 + SENSOR_ID} HB_FT: 1 FTSensor")
    out.append(_sig("NMTState", 0, 8, False, 1, 0, 0, 127, "", "Master"))
    values.append(NMT_STATES.format(id=0x700 + SENSOR_ID))
    out.append("")
    return "\n".join(out + comments + values) + "\n"


def main() -> None:
    (HERE / "arm.dbc").write_text(arm_dbc())
    (HERE / "sensor.dbc").write_text(sensor_dbc())


if __name__ == "__main__":
    main()
