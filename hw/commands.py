"""The seal that makes the safety guard the only way to reach an actuator.

Arm and gripper backends accept only :class:`Approved` commands and check them with
:func:`require_approved`. An ``Approved`` value can be built only with the guard key, which
the safety guard (``vista_rt.safety.guard``) claims at import; a test asserts that no other
module in the repository calls :func:`claim_guard_key`. Each approval also carries the guard's
*epoch*: when the guard latches a trip it bumps its epoch, so commands approved before the trip
are refused by the devices even if a stale one is still in flight.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from hw.errors import NotApprovedError

T = TypeVar("T")


class _GuardKey:
    __slots__ = ()

    def __repr__(self) -> str:
        return "<guard key>"


_KEY = _GuardKey()


class EpochSource:
    """The guard's trip counter, shared with the devices it protects."""

    __slots__ = ("_epoch",)

    def __init__(self) -> None:
        self._epoch = 0

    @property
    def epoch(self) -> int:
        return self._epoch

    def bump(self, key: object) -> int:
        if key is not _KEY:
            raise NotApprovedError("only the safety guard may advance the approval epoch")
        self._epoch += 1
        return self._epoch


@dataclass(frozen=True, slots=True)
class Approved(Generic[T]):
    """A command that passed the safety guard at ``epoch``."""

    command: T
    epoch: int
    source: EpochSource
    _key: object

    def __post_init__(self) -> None:
        if self._key is not _KEY:
            raise NotApprovedError("Approved commands are created by the safety guard only")

    @property
    def current(self) -> bool:
        return self.epoch == self.source.epoch


def claim_guard_key() -> object:
    """Return the key that creates :class:`Approved` values. Only the safety guard calls this."""
    return _KEY


def require_approved(cmd: object, expected: type[T], device: str) -> T:
    """Unwrap an approved command or raise :class:`NotApprovedError`.

    Refused: anything that is not an ``Approved``, an approval of the wrong command type, and
    approvals from before the guard's latest trip.
    """
    if not isinstance(cmd, Approved):
        raise NotApprovedError(f"refused {type(cmd).__name__}: not approved by the safety guard", device=device)
    if not isinstance(cmd.command, expected):
        raise NotApprovedError(
            f"refused approval of {type(cmd.command).__name__}, expected {expected.__name__}", device=device
        )
    if not cmd.current:
        raise NotApprovedError(
            f"refused command approved at epoch {cmd.epoch}: the guard has tripped since (epoch {cmd.source.epoch})",
            device=device,
        )
    return cmd.command
