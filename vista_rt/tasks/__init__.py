"""Tasks: scenes on the simulated world, success detection and metrics."""
