"""Merge: tracked per-frame map elements -> one global vector map per scene (paper Sec. 3.4).

  config      MergeConfig, every knob in one frozen record
  crossings   ped crossings: convex hull of the track's points
  lines       dividers and boundaries: observations stitched into pieces
  scene       merge_scene(frames, predictions, config) -> global_map table
  geoparquet  write_global_map / read_global_map (GeoParquet 1.1.0), to_shapely
"""

from histrackmap.merge.config import MergeConfig
from histrackmap.merge.scene import global_frame_name, merge_scene

__all__ = ["MergeConfig", "global_frame_name", "merge_scene"]
