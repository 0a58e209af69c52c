"""Policies: the slot ``predict(observation window) -> timestamped action chunk``."""
