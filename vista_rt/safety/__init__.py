"""Safety: the command guard (the only way to an actuator) and the escalating watchdog."""

from vista_rt.safety.guard import SafetyGuard, Verdict
from vista_rt.safety.watchdog import DEFAULT_FAULT_LEVELS, FAULT_LEVELS, Level, SafetyEvent, Watchdog, fault_level

__all__ = [
    "DEFAULT_FAULT_LEVELS",
    "FAULT_LEVELS",
    "Level",
    "SafetyEvent",
    "SafetyGuard",
    "Verdict",
    "Watchdog",
    "fault_level",
]
