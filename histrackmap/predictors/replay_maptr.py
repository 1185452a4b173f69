"""MapTR and MapTRv2 result files: `nuscmap_results.json` and `av2map_results.json`.

Facts from MapTR's code (github.com/hustvl/MapTR: `main` a6872d8 for MapTR, branch `maptrv2`
e03f097 for MapTRv2; paths under `projects/`):

- **Layout** (`mmdet3d_plugin/datasets/nuscenes_map_dataset.py` `_format_bbox`, L1272-1324; MapTRv2
  `av2_offlinemap_dataset.py` L1098-1154 and `nuscenes_offlinemap_dataset.py` L1440-1488):
  `{"meta": modality, "results": [{"sample_token": token, "vectors": [{"pts", "pts_num", "cls_name",
  "type", "confidence_level"}, ...]}, ...]}`. File names: `nuscmap_results.json` (nuScenes, and
  MapTR's AV2 dataset `av2_map_dataset.py` L1300), `av2map_results.json` (MapTRv2 AV2, L1151).
  A dict keyed by token is accepted too.
- **Classes**: `type` is the index into the config's `map_classes` and `cls_name` its name
  (L1296-1302: `name = mapped_class_names[vec['label']]`, `type=vec['label']`): divider 0,
  ped_crossing 1, boundary 2 (`configs/maptr/maptr_tiny_r50_24e.py` L27), and `centerline` 3 in
  MapTRv2's `_w_centerline` configs (`configs/maptrv2/maptrv2_av2_3d_r50_6ep_w_centerline.py` L33;
  `CLASS2LABEL`, `av2_offlinemap_dataset.py` L525-531). `cls_name` wins when present (it is right
  whatever the config's order); centerlines are skipped and counted, never an error.
- **Points**: denormalised from [0, 1] with the point cloud range, no epsilon
  (`mmdet3d_plugin/core/bbox/coders/nms_free_coder.py` L41-47, L219). MapTRv2's AV2 configs set
  `z_cfg.gt_z_flag = True` (`maptrv2_av2_3d_r50_6ep.py` L68-70), hence `code_size = 3`
  (`av2_offlinemap_dataset.py` L745-746): points are (x, y, z); z is dropped. (MapTRv2's own AV2
  evaluator then measures a 3-D chamfer, `map_utils/mean_ap.py` L95-103; we score the 2-D
  protocol of docs/metrics.md, so for imperfect 3-D predictions the two may differ.)
- **Frames**: nuScenes results are in MapTR's LiDAR frame: the map patch is cut at the LiDAR pose
  (`nuscenes_map_dataset.py` L537-546, `lidar2global = ego2global @ lidar2ego` L980-990) and
  rotated by minus the LiDAR yaw (L839), so x points right and y forward (point cloud range x in
  [-15, 15], y in [-30, 30], `maptr_tiny_r50_24e.py` L12). Ours is that patch turned by -90 deg:
  `(x, y) -> (y, -x)`. AV2 results are in the ego frame, x forward (range x in [-30, 30],
  `maptrv2_av2_3d_r50_6ep.py` L12; ego pose at the LiDAR time,
  `tools/maptrv2/custom_av2_map_converter.py` L201, L231): as ours.
- **Tokens**: nuScenes sample tokens; AV2 `<log_id>_<lidar timestamp>`
  (`custom_av2_map_converter.py` L212; MapTR `tools/data_converter/av2_converter.py` L192).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from histrackmap.predictors.replay_fields import (
    FrameVectors,
    ReplayError,
    class_of,
    frame_vectors,
    list_field,
    points_xy,
    score_of,
    track_id_of,
)

MAPTR = "maptr"
MAPTR_CLASS_NAMES = ("divider", "ped_crossing", "boundary", "centerline")
"""MapTR(v2)'s class order, its `type` ids (`CLASS2LABEL`)."""


def maptr_to_local(points_xy_maptr: np.ndarray) -> np.ndarray:
    """MapTR's nuScenes LiDAR frame (x right, y forward) -> our local frame (x forward, y left)."""
    return np.column_stack([points_xy_maptr[:, 1], -points_xy_maptr[:, 0]])


def local_to_maptr(points_xy_local: np.ndarray) -> np.ndarray:
    """Inverse of `maptr_to_local`."""
    return np.column_stack([-points_xy_local[:, 1], points_xy_local[:, 0]])


def read_maptr(entry: Any, where: str, *, lidar_frame: bool) -> FrameVectors:
    """One frame's vectors; `lidar_frame`: nuScenes results, turned into our frame."""
    if isinstance(entry, list):
        vectors = entry
    elif isinstance(entry, Mapping):
        vectors = list_field(entry, "vectors", where)
    else:
        raise ReplayError(f"{where}: expected an object with 'vectors' or a list of vectors")
    items = []
    for i, vector in enumerate(vectors):
        field_name = f"{where}: vectors[{i}]"
        if not isinstance(vector, Mapping):
            raise ReplayError(f"{field_name}: expected an object with pts / cls_name / confidence_level")
        if "pts" not in vector:
            raise ReplayError(f"{field_name}.pts: missing")
        points = points_xy(vector["pts"], f"{field_name}.pts")
        if lidar_frame:
            points = maptr_to_local(points)
        if "cls_name" in vector:
            class_id = class_of(vector["cls_name"], f"{field_name}.cls_name", names=None)
        elif "type" in vector:
            class_id = class_of(vector["type"], f"{field_name}.type", names=MAPTR_CLASS_NAMES)
        else:
            raise ReplayError(f"{field_name}: missing cls_name (or MapTR type id)")
        score_key = "confidence_level" if "confidence_level" in vector else "score"
        if score_key not in vector:
            raise ReplayError(f"{field_name}.confidence_level: missing")
        track = vector.get("track_id")
        items.append((points, class_id, score_of(vector[score_key], f"{field_name}.{score_key}"),
                      None if track is None else track_id_of(track, f"{field_name}.track_id")))
    return frame_vectors(items)
