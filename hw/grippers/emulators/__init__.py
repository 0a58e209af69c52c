"""Protocol emulators of the serial grippers, each on a pty with real pyserial at both ends.

* :class:`~hw.grippers.emulators.dynamixel.DynamixelEmulator`: an X-series servo (Protocol 2.0);
* :class:`~hw.grippers.emulators.robotiq.RobotiqEmulator`: a 2F-85/140 (Modbus RTU);
* :class:`~hw.grippers.emulators.host.EmulatorProcess` / :class:`~hw.grippers.emulators.host.EmulatorThread`
  start one and expose its ``port`` and control methods (fault injection: ``inject``).

Example::

    with EmulatorProcess(DynamixelEmulator, baudrate=57600) as emu:
        cfg = DynamixelGripperConfig(backend="dynamixel", port=emu.port)
        emu.inject("no_reply")   # a stalled device
"""

from hw.grippers.emulators.dynamixel import DynamixelEmulator
from hw.grippers.emulators.host import EmulatorHandle, EmulatorProcess, EmulatorThread
from hw.grippers.emulators.robotiq import RobotiqEmulator
from hw.grippers.emulators.serve import REPLY_FAULTS, Emulator

__all__ = [
    "REPLY_FAULTS",
    "DynamixelEmulator",
    "Emulator",
    "EmulatorHandle",
    "EmulatorProcess",
    "EmulatorThread",
    "RobotiqEmulator",
]
