"""CiA 402 (IEC 61800-7-201) as the drive client and the simulated drive both speak it: controlword
commands, statusword bits, the state machine's states and :func:`cia402_state`, operation modes."""
from __future__ import annotations

# ----------------------------------------------------------------------------------------------
# CiA 402
# ----------------------------------------------------------------------------------------------

CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_FAULT_RESET = 0x80
CW_HOMING_START = 0x10          # bit 4 in homing mode: start homing

SW_READY = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OP_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE = 1 << 4
SW_QUICK_STOP = 1 << 5          # active low: 0 = quick stop in progress
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_BIT12 = 1 << 12              # profile velocity: speed = 0; homing: homing attained
SW_BIT13 = 1 << 13              # homing: homing error

NOT_READY = "not ready to switch on"
SWITCH_ON_DISABLED = "switch on disabled"
READY_TO_SWITCH_ON = "ready to switch on"
SWITCHED_ON = "switched on"
OPERATION_ENABLED = "operation enabled"
QUICK_STOP_ACTIVE = "quick stop active"
FAULT_REACTION_ACTIVE = "fault reaction active"
FAULT = "fault"

# (mask, value, name) in the order CiA 402 (IEC 61800-7-201) lists them
_STATE_PATTERNS = (
    (0x4F, 0x00, NOT_READY),
    (0x4F, 0x40, SWITCH_ON_DISABLED),
    (0x6F, 0x21, READY_TO_SWITCH_ON),
    (0x6F, 0x23, SWITCHED_ON),
    (0x6F, 0x27, OPERATION_ENABLED),
    (0x6F, 0x07, QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, FAULT),
)

# statusword of each state (voltage enabled and remote set as a powered drive reports them)
STATE_STATUSWORD = {
    NOT_READY: 0x0000,
    SWITCH_ON_DISABLED: 0x0040 | SW_REMOTE,
    READY_TO_SWITCH_ON: 0x0021 | SW_VOLTAGE | SW_REMOTE,
    SWITCHED_ON: 0x0023 | SW_VOLTAGE | SW_REMOTE,
    OPERATION_ENABLED: 0x0027 | SW_VOLTAGE | SW_REMOTE,
    QUICK_STOP_ACTIVE: 0x0007 | SW_VOLTAGE | SW_REMOTE,
    FAULT_REACTION_ACTIVE: 0x000F | SW_VOLTAGE | SW_REMOTE,
    FAULT: 0x0008 | SW_VOLTAGE | SW_REMOTE,
}

MODE_PROFILE_VELOCITY = 3
MODE_HOMING = 6
HOMING_CURRENT_POSITION = (35, 37)   # 35 in DSP 402 v2, 37 in IEC 61800-7-201


def cia402_state(statusword: int) -> str:
    """The CiA 402 state name a statusword reports (``"unknown (0x....)"`` for an illegal pattern)."""
    for mask, value, name in _STATE_PATTERNS:
        if statusword & mask == value:
            return name
    return f"unknown (statusword 0x{statusword:04X})"
