"""Hardware abstraction layer for vista-rt.

``hw`` never imports ``vista_rt``. It holds the device contracts (:mod:`hw.interfaces`), the
shared value types (:mod:`hw.types`), the error hierarchy (:mod:`hw.errors`), the backend
registry (:mod:`hw.registry`), the command-approval seal that the safety guard owns
(:mod:`hw.commands`), the lock-free ring buffer (:mod:`hw.ring`), device isolation helpers
(:mod:`hw.isolation`) and the backends themselves (``hw.sim``, ``hw.ur3``, ``hw.realsense``,
``hw.grippers``).
"""
