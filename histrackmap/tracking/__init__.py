"""The history-map tracker (docs/model.md steps 3-5, paper Sec. 3.2), usable on any model's predictions."""

from histrackmap.tracking.config import PAPER_POSE_NOISE, TrackerConfig
from histrackmap.tracking.history_maps import HistoryMaps, warp_maps
from histrackmap.tracking.scene import track_scene
from histrackmap.tracking.tracker import NO_TRACK, FramePredictions, HistoryMapTracker, TrackView

__all__ = [
    "NO_TRACK", "PAPER_POSE_NOISE", "FramePredictions", "HistoryMapTracker", "HistoryMaps", "TrackView",
    "TrackerConfig", "track_scene", "warp_maps",
]
