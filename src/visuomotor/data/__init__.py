"""Episode storage (HDF5) and dataset access."""

from visuomotor.data.episodes import FORMAT_VERSION, DatasetError, Episode, EpisodeDataset, EpisodeWriter
from visuomotor.envs.task_graph import UnitSegment

__all__ = ["FORMAT_VERSION", "DatasetError", "Episode", "EpisodeDataset", "EpisodeWriter", "UnitSegment"]
