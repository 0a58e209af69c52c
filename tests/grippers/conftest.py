"""Fixtures for the serial gripper tests: emulators on a pty, approved commands, a ticker."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from hw.commands import Approved, EpochSource, claim_guard_key
from hw.grippers.emulators import DynamixelEmulator, EmulatorProcess, RobotiqEmulator
from hw.types import GripperCommand

from .grip_support import MonotonicClock


@pytest.fixture
def clock() -> MonotonicClock:
    return MonotonicClock()


@pytest.fixture
def epoch() -> EpochSource:
    return EpochSource()


@pytest.fixture
def approve(epoch: EpochSource) -> Callable[[GripperCommand], Approved[GripperCommand]]:
    def make(cmd: GripperCommand) -> Approved[GripperCommand]:
        return Approved(cmd, epoch=epoch.epoch, source=epoch, _key=claim_guard_key())

    return make


@pytest.fixture(scope="module")
def dxl_emulator() -> Iterator[EmulatorProcess]:
    with EmulatorProcess(DynamixelEmulator, baudrate=57600, start_ticks=1024, reboot_s=0.05) as emu:
        yield emu


@pytest.fixture(scope="module")
def robotiq_emulator() -> Iterator[EmulatorProcess]:
    with EmulatorProcess(RobotiqEmulator, baudrate=115200, activation_s=0.1) as emu:
        yield emu
