"""Serial gripper backends: a Dynamixel Protocol 2.0 servo gripper and a Robotiq 2F-85/140.

* :mod:`hw.grippers.dxl_protocol` and :mod:`hw.grippers.modbus_rtu` build and parse frames
  (pure functions, no I/O), with resynchronisation after garbage: :mod:`hw.grippers.framing`;
  :mod:`hw.grippers.dxl_table` and :mod:`hw.grippers.robotiq_map` hold the device registers.
* :mod:`hw.grippers.serial_link` owns one serial port on one thread: every transaction has a
  timeout, bounded retries and CRC-checked replies; coroutines await its futures.
* :mod:`hw.grippers.polled` is the shared gripper shell: a status poll into a latest-state slot,
  staleness detection and fault push.
* :mod:`hw.grippers.dynamixel` and :mod:`hw.grippers.robotiq` are the backends named in
  :mod:`hw.registry`.
* :mod:`hw.grippers.emulators` holds protocol emulators on a pty for tests and tools.
"""
