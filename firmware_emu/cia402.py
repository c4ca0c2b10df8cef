"""CiA 402 drive state machine: every state and transition of the standard, and its statusword masks.

State            statusword (mask: value)   drive's own statusword (bits 0-3, 5, 6)
not ready to switch on   0x4F: 0x00         0x0000
switch on disabled       0x4F: 0x40         0x0040
ready to switch on       0x6F: 0x21         0x0021
switched on              0x6F: 0x23         0x0023
operation enabled        0x6F: 0x27         0x0027
quick stop active        0x6F: 0x07         0x0007
fault reaction active    0x4F: 0x0F         0x000F
fault                    0x4F: 0x08         0x0008

The masks are what a master must apply: a real drive sets more bits (4 voltage enabled, 5 quick stop,
7 warning, 9 remote, 10 target reached, 11 internal limit active), so a fault often reads 0x0218 or
0x0238. Bit 7 is the warning bit (set after a watchdog stop), bit 9 "remote", bit 10 "target
reached", bit 11 "internal limit active" (a command clamped to the velocity limit).

Controlword commands (bits 7, 3, 2, 1, 0; x = any): shutdown 0xxx x110, switch on 0xxx 0111, switch on
+ enable operation 0xxx 1111 (from ready to switch on: transitions 3 + 4), disable voltage 0xxx xx0x,
quick stop 0xxx x01x, disable operation 0xxx 0111, enable operation 0xxx 1111, fault reset: a rising
edge of bit 7.
"""

from __future__ import annotations

from enum import Enum


class DriveState(Enum):
    NOT_READY_TO_SWITCH_ON = 0x0000
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0021
    SWITCHED_ON = 0x0023
    OPERATION_ENABLED = 0x0027
    QUICK_STOP_ACTIVE = 0x0007
    FAULT_REACTION_ACTIVE = 0x000F
    FAULT = 0x0008


WARNING_BIT = 1 << 7
REMOTE_BIT = 1 << 9
TARGET_REACHED_BIT = 1 << 10
INTERNAL_LIMIT_BIT = 1 << 11
FAULT_RESET_BIT = 0x80

S = DriveState
_ON = (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED)


def next_state(state: DriveState, controlword: int, previous: int = 0) -> DriveState:
    """The state after a controlword (`previous`: the controlword before it, for the fault reset
    edge), following the CiA 402 transitions. Fault reaction active and not ready to switch on
    leave on the drive's own (transitions 14 and 1), not on a command."""
    if state is S.FAULT:  # transition 15 on a rising edge of bit 7, nothing else
        return S.SWITCH_ON_DISABLED if controlword & FAULT_RESET_BIT and not previous & FAULT_RESET_BIT else state
    if state in (S.FAULT_REACTION_ACTIVE, S.NOT_READY_TO_SWITCH_ON) or controlword & FAULT_RESET_BIT:
        return state
    if controlword & 0x02 == 0:  # disable voltage: 7, 9, 10, 12
        return S.SWITCH_ON_DISABLED
    if controlword & 0x04 == 0:  # quick stop: 7, 10 to switch on disabled; 11 to quick stop active
        if state is S.OPERATION_ENABLED or state is S.QUICK_STOP_ACTIVE:
            return S.QUICK_STOP_ACTIVE
        return S.SWITCH_ON_DISABLED
    command = controlword & 0x0F
    if command in (0x06, 0x0E):  # shutdown: 2, 6, 8
        return S.READY_TO_SWITCH_ON if state in (S.SWITCH_ON_DISABLED, *_ON) else state
    if command == 0x07:  # switch on (3) / disable operation (5)
        return S.SWITCHED_ON if state in _ON else state
    if command == 0x0F:  # enable operation (4, 16; from ready to switch on: 3 + 4)
        return S.OPERATION_ENABLED if state in _ON or state is S.QUICK_STOP_ACTIVE else state
    return state


def statusword(state: DriveState, warning: bool = False, target_reached: bool = False,
               internal_limit: bool = False) -> int:
    word = state.value | REMOTE_BIT
    if warning:
        word |= WARNING_BIT
    if target_reached:
        word |= TARGET_REACHED_BIT
    if internal_limit:
        word |= INTERNAL_LIMIT_BIT
    return word


# the standard's masks: the states told apart by bit 5 (quick stop) under 0x6F, the others under 0x4F
_BY_4F = {0x00: S.NOT_READY_TO_SWITCH_ON, 0x40: S.SWITCH_ON_DISABLED, 0x0F: S.FAULT_REACTION_ACTIVE, 0x08: S.FAULT}
_BY_6F = {0x21: S.READY_TO_SWITCH_ON, 0x23: S.SWITCHED_ON, 0x27: S.OPERATION_ENABLED, 0x07: S.QUICK_STOP_ACTIVE}


def state_of(statusword_value: int) -> DriveState | None:
    """The drive state a statusword reports, by the CiA 402 masks (None if it matches none). Two dict
    look-ups: the master reads one statusword per answer, over a thousand a second."""
    state = _BY_4F.get(statusword_value & 0x4F)
    return state if state is not None else _BY_6F.get(statusword_value & 0x6F)
