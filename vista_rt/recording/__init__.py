"""Recording runs and datasets in zarr v3: written incrementally, readable after a crash.

* :class:`Recorder` / :class:`EpisodeWriter`: every episode of a run, stream by stream.
* :func:`open_recording`: read a run back (tolerant of cut-off recordings).
* :class:`DatasetWriter` / :func:`open_dataset`: 3D Diffusion Policy's dataset layout
  (``data/<key>`` concatenated over episodes, ``meta/episode_ends``).
"""

from vista_rt.recording.dataset import Dataset, DatasetWriter, open_dataset
from vista_rt.recording.reader import Episode, Recording, RecordingError, Stream, open_recording
from vista_rt.recording.store import DEPTH_UNIT_M
from vista_rt.recording.writer import EpisodeWriter, Recorder, RecorderError

__all__ = [
    "DEPTH_UNIT_M",
    "Dataset",
    "DatasetWriter",
    "Episode",
    "EpisodeWriter",
    "Recorder",
    "RecorderError",
    "Recording",
    "RecordingError",
    "Stream",
    "open_dataset",
    "open_recording",
]
