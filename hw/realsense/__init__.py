"""RealSense L515 (global view) and D405 (wrist view) over pyrealsense2 2.54.

* :mod:`hw.realsense.camera`: :class:`~hw.realsense.camera.RealSenseCamera`, the backend
  (``backend: realsense``), on the event loop; the pipeline runs in a driver process.
* :mod:`hw.realsense.driver`: the pyrealsense2 pipeline, alignment and frame pump in that process.
* :mod:`hw.realsense.timesync`: hardware-timestamp -> host-clock mapping, drop counting.
* :mod:`hw.realsense.softdev`: a synthetic camera on ``rs.software_device`` (tests, recordings).

pyrealsense2 2.54.2.5684 is pinned: 2.54.x is the last release line that supports the L515
(support was removed after it), and the D405 needs 2.51.1 or newer.
"""
