"""CiA 402 drive state machine (the part a velocity-mode joint needs).

States and their statusword (bits 0-3, 5, 6): switch on disabled 0x0040, ready to switch on 0x0021,
switched on 0x0023, operation enabled 0x0027, fault 0x0008. Bit 7 is the warning bit (set after a
watchdog stop), bit 9 "remote", bit 10 "target reached".
"""

from __future__ import annotations

from enum import Enum


class DriveState(Enum):
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0021
    SWITCHED_ON = 0x0023
    OPERATION_ENABLED = 0x0027
    FAULT = 0x0008


WARNING_BIT = 1 << 7
REMOTE_BIT = 1 << 9
TARGET_REACHED_BIT = 1 << 10


def next_state(state: DriveState, controlword: int) -> DriveState:
    """The state after a controlword, following the CiA 402 transitions."""
    if state is DriveState.FAULT:
        return DriveState.SWITCH_ON_DISABLED if controlword & 0x80 else state
    if controlword & 0x02 == 0:  # disable voltage
        return DriveState.SWITCH_ON_DISABLED
    if controlword & 0x04 == 0:  # quick stop (active low): end in switch on disabled
        return DriveState.SWITCH_ON_DISABLED
    command = controlword & 0x0F
    if command == 0x06:  # shutdown
        return DriveState.READY_TO_SWITCH_ON
    if command == 0x07:  # switch on / disable operation
        if state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED):
            return DriveState.SWITCHED_ON
        return state
    if command == 0x0F:  # enable operation (from ready to switch on this is transitions 3 + 4)
        if state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED):
            return DriveState.OPERATION_ENABLED
        return state
    return state


def statusword(state: DriveState, warning: bool = False, target_reached: bool = False) -> int:
    word = state.value | REMOTE_BIT
    if warning:
        word |= WARNING_BIT
    if target_reached:
        word |= TARGET_REACHED_BIT
    return word


_BY_STATUS = {state.value & 0x006F: state for state in DriveState}


def state_of(statusword_value: int) -> DriveState | None:
    """The drive state a statusword reports (None if it is not one of ours). A dict look-up: the
    master reads one statusword per answer, over a thousand a second."""
    return _BY_STATUS.get(statusword_value & 0x006F)
