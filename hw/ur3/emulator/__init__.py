"""A UR controller emulator that the real ur_rtde 1.6.5 client accepts, on loopback.

Run it with ``python -m hw.ur3.emulator --host 127.0.0.1 [--e-series]`` or from Python with
:class:`EmulatorProcess`. It must be its own process: ur_rtde blocks holding the GIL while it
waits for a controller.

What it speaks (learned from ur_rtde's sources and its bundled ``rtde_control.script``):

* **RTDE, TCP 30004** (protocol 2; ``>H`` size incl. the 3-byte header, 1 command byte):
  ``V`` protocol version (accepts <= 2), ``v`` URControl version (4 x uint32: 3.15.7 CB3 or
  5.11.1 e-Series), ``O`` output setup (``>d`` frequency + names; answers recipe id + types,
  ``NOT_FOUND`` for unknown names, decimates the 125/500 Hz cycle to the asked rate), ``I``
  input setup (recipe id + types; ``IN_USE`` when another client holds a register), ``S``/``P``
  start/pause, ``U`` data packages both ways (big-endian, per recipe), ``M`` text messages.
  Outputs: timestamp, joint and TCP pose/speed/force, robot/safety mode, runtime state, status
  bits, ``output_int_register_0..47``/``output_double_register_0..47`` and the rest of ur_rtde's
  state table. Inputs: ``input_int/double_register_0..47``, ``external_force_torque``, I/O masks.
* **Control script**: a program arriving on the **script port, TCP 30003** as
  ``def rtde_control(): ... end`` starts the emulated script (runtime state PLAYING, register
  offset read from ``reg_offset_int``). Each cycle it reads ``input_int_register_0`` like the
  script's main loop: realtime commands (servoL 24, servoJ 11, ...) are run and answered with
  ``output_int_register_0 = 1`` (ready); others run once and answer 2 (done) until ur_rtde clears
  the register with 0. Emulated commands: servoL, servoJ, servoStop 16, speedStop 15, stopL 33,
  stopJ 34 (braking to rest, "done" when at rest), setWatchdog 35 (``rtde_set_watchdog(...,
  "stop")``: the program stops when no input package updates the register in time), kick
  (recipe 11: a package carrying 0), triggerProtectiveStop 31, setTcp 29, setPayload 17,
  stopScript 255. servoL's pose comes from ``input_double_register_0..5`` and time, lookahead and
  gain from 8..10.
* **Dashboard, TCP 29999**: greeting line; ``PolyscopeVersion``, ``get serial number``,
  ``get robot model``, ``robotmode``, ``safetymode``, ``safetystatus``, ``unlock protective
  stop`` (refused until ``--unlock-delay`` s after the stop, as on a UR), ``close safety
  popup``, ``close popup``, ``popup``, ``power on``/``off``, ``brake release``, ``restart
  safety``, ``stop``, ``play``, ``pause``, ``programState``, ``running``, ``is in remote
  control``, ``get loaded program``, ``isProgramSaved``, ``addToLog``, ``setUserRole``,
  ``quit``, ``shutdown``.

The emulated TCP follows servo targets through :class:`hw.interp.RateLimiter` with the UR3's
TCP limits; joints follow by UR3 inverse kinematics. The side channel (JSON lines on
``--control-port``) injects protective stops, safety and robot modes, stalls (accept but never
answer, no data packages, controller clock frozen), disconnects (sockets closed, listeners
refused until ``resume``) and script stops, and returns statistics: servo package arrival times
(kernel receive timestamps), command counts, watchdog trips, program starts and stops.
"""

from hw.ur3.emulator.process import EmulatorError, EmulatorProcess

__all__ = ["EmulatorError", "EmulatorProcess"]
