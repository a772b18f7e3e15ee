"""Readers: each turns one kind of source into `RawEpisode`s (see `episode.EpisodeSource`).

    xarm_raw    XArmRawSource   this package's per-episode format (recorder.py)
    gello_xarm  GelloSource     GELLO xArm logs (pickles or state.npz + JPEG)
    lerobot     LeRobotSource   existing LeRobot v3.0 datasets through a declarative mapping
    oxe_rlds    RldsSource      Open X-Embodiment RLDS folders (needs tensorflow-datasets)
"""

from .mappings import MAPPINGS, DatasetMapping, Take, find_mapping

SOURCE_KINDS = ("xarm_raw", "gello_xarm", "lerobot", "oxe_rlds")

__all__ = ["MAPPINGS", "SOURCE_KINDS", "DatasetMapping", "Take", "find_mapping"]
