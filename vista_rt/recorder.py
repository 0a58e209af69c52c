"""The runtime's import path for the run recorder (implemented in :mod:`vista_rt.recording`)."""

from vista_rt.recording import EpisodeWriter, Recorder, RecorderError, Recording, RecordingError, open_recording

__all__ = ["EpisodeWriter", "Recorder", "RecorderError", "Recording", "RecordingError", "open_recording"]
