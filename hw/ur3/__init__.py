"""UR3 backend over ur_rtde 1.6.5, and a UR controller emulator to test it against.

* :mod:`hw.ur3.arm` — :class:`~hw.ur3.arm.UR3Arm`, the :class:`hw.interfaces.Arm` the registry
  builds for ``arm.backend: ur3``. It runs on the event loop and never touches ur_rtde.
* :mod:`hw.ur3.driver` — the one owner of ``RTDEControlInterface``, ``RTDEReceiveInterface`` and
  ``DashboardClient``, in a :class:`hw.isolation.ProcessHost` child; its ``cycle()`` streams
  ``servoL`` at the controller rate and publishes state and faults.
* :mod:`hw.ur3.channels` — the shared-memory rings and the fault pipe between the two.
* :mod:`hw.ur3.emulator` — ``python -m hw.ur3.emulator``: RTDE, dashboard and script port on
  loopback, with fault injection.
"""
