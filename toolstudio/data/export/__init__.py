"""Exports into formats other robot-learning tools read (LeRobot v3, HDF5).

A `.tsd` dataset exports to both (the per-move view of `source.py`); executed trials
(`trials.py`) and experience files (`optimize.experience_export`) to LeRobot, through the one
LeRobot writer (`lerobot.write_source`, fed `episodes.EpisodeSource`). Every export is written
into a fresh sibling directory and moved into place whole, so it is either complete or absent,
and an existing one is replaced only when asked to.
"""

from toolstudio.data.export.episodes import Episode, EpisodeSource
from toolstudio.data.export.source import ExportError, MoveRecord, iter_moves
from toolstudio.data.export.writer import FORMATS, export_dataset, export_episodes, sniff

__all__ = [
    "FORMATS",
    "Episode",
    "EpisodeSource",
    "ExportError",
    "MoveRecord",
    "export_dataset",
    "export_episodes",
    "iter_moves",
    "sniff",
]
