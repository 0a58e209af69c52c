"""Hardware-in-the-loop fixtures: the real ur_rtde 1.6.5 client against the UR emulator.

ur_rtde connects to fixed ports (30004, 30003, 29999), so one emulator process serves a whole
test module in turn; each test starts from a ``reset`` emulator (safety normal, no program,
home pose, statistics cleared).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from ur3_rig import HOST

from hw.ur3.emulator import EmulatorProcess


@pytest.fixture(scope="module")
def emulator() -> Iterator[EmulatorProcess]:
    with EmulatorProcess(HOST, unlock_delay_s=0.0) as emu:
        yield emu


@pytest.fixture
def emu(emulator: EmulatorProcess) -> EmulatorProcess:
    emulator.request("reset")
    return emulator
