"""Numbers of the UR controller interfaces that both the driver and the emulator use.

Values follow the RTDE guide and ur_rtde 1.6.5 (``rtde_control_interface.h``, ``rtde.h`` and
its bundled control script, version "14.02.2024-12:23").
"""

from __future__ import annotations

import enum

# ur_rtde 1.6.5 connects to these fixed ports (RTDEControlInterface takes no port arguments).
RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003

CB3_MAJOR_VERSION = 3
CB3_RATE_HZ = 125.0
E_SERIES_RATE_HZ = 500.0

# ur_rtde's servo parameter ranges (verifyValueIsWithin in servoL)
SERVO_LOOKAHEAD_RANGE = (0.03, 0.2)
SERVO_GAIN_RANGE = (100.0, 2000.0)


class RuntimeState(enum.IntEnum):
    """``runtime_state`` output of RTDE."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class RobotStatusBit(enum.IntEnum):
    """Bit positions of ``robot_status_bits``."""

    POWER_ON = 0
    PROGRAM_RUNNING = 1
    TEACH_BUTTON_PRESSED = 2
    POWER_BUTTON_PRESSED = 3


class SafetyStatusBit(enum.IntEnum):
    """Bit positions of ``safety_status_bits``."""

    NORMAL_MODE = 0
    REDUCED_MODE = 1
    PROTECTIVE_STOPPED = 2
    RECOVERY_MODE = 3
    SAFEGUARD_STOPPED = 4
    SYSTEM_EMERGENCY_STOPPED = 5
    ROBOT_EMERGENCY_STOPPED = 6
    EMERGENCY_STOPPED = 7
    VIOLATION = 8
    FAULT = 9
    STOPPED_DUE_TO_SAFETY = 10


class ScriptCommand(enum.IntEnum):
    """Command numbers ur_rtde writes into ``input_int_register_0`` for its control script."""

    NO_CMD = 0
    MOVEJ = 1
    MOVEL = 3
    SERVOJ = 11
    SPEED_STOP = 15
    SERVO_STOP = 16
    SET_PAYLOAD = 17
    SERVOL = 24
    SET_TCP = 29
    PROTECTIVE_STOP = 31
    STOPL = 33
    STOPJ = 34
    SET_WATCHDOG = 35
    STOP_SCRIPT = 255


# Commands the control script runs and acknowledges at once ("realtime" commands): it writes
# READY right after processing them instead of DONE.
REALTIME_COMMANDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})

# output_int_register_0 handshake values written by the control script
SCRIPT_READY = 1
SCRIPT_DONE = 2
