"""vista-rt: a real-time control service for VISTA-Policy (UR3 + fin-ray gripper + RealSense)."""

__version__ = "0.1.0"
