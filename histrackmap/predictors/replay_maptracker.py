"""MapTracker / StreamMapNet files: `submission_vector.json` and MapTracker's `pos_predictions.pkl`.

Facts from MapTracker's code (github.com/woodfrog/maptracker, commit ee8321f; StreamMapNet's
`format_results` is the same):

- **`submission_vector.json`** (`plugin/datasets/base_dataset.py`, `format_results`):
  `{"meta": ..., "results": {token: {"vectors", "scores", "labels", "props", "track_vectors", ...}}}`
  (L185-187, L221-222, L264; file name L283). `labels` are the config's `cat2id` ids,
  ped_crossing 0, divider 1, boundary 2 (`plugin/configs/maptracker/*/..._stage3_joint_finetune.py`
  L29-33), which are ours. Vectors are metres in the ego frame, denormalised from the network's
  [0, 1] ROI coordinates with `vector * (roi_size + 1e-5) + origin`, origin `-roi_size / 2`
  (L225, L242-244) - the same local frame as ours (nuScenes: the LiDAR-centred, x-forward frame
  of docs/data.md). Every query is written: `MapTracker.py` L670 calls
  `MapDetectorHead.post_process(preds_dict, tokens, track_dict)` with its default `thr=0.0`
  (`MapDetectorHead.py` L644, L662), and the evaluator (`plugin/datasets/evaluation/vector_eval.py`)
  ranks all of them. Tokens: nuScenes sample tokens; AV2 `str(lidar timestamp)`
  (`tools/data_converter/argoverse_converter.py` L179). There are no track ids in this file; our
  own writer adds `"track_ids"` (int or null per vector).
- **`pos_predictions.pkl`** (`base_dataset.py` L267-291): a pickled list, one dict per frame, with
  `vectors` (N, 40) = 20 (x, y) points per row denormalised as `v * roi_size + origin` (no 1e-5,
  L269-271), `labels`, `scores`, `global_ids`, `scene_name`, `local_idx` and `meta` (the frame's
  img_metas; `meta["token"]` is the sample token, read so by `tools/tracking/cmap_utils/data_utils.py`
  L88, vectors reshaped with `reshape(-1, 2)` at L67). The rows are the tracked queries only
  (`MapDetectorHead.prepare_temporal_propagation`, L709-746: track queries above 0.5, new
  detections above 0.4 on the first frame and 0.6 after, `MapTracker.py` L665-667); `global_ids`
  are the scene's track ids (L737-746: numbered from 0 on the first frame, a track query keeps its
  id, new ones are numbered after). `tools/tracking/calculate_cmap.py` scores C-mAP on these ids,
  per class (L193-198). `prepare_pred_tracks.py` writes the same layout from a
  `submission_vector.json` (L176-201, L266: `pos_predictions_<cons_frames>.pkl`, vectors as a list
  of (20, 2) arrays); both are read here. The ids are kept as given: C-mAP and the merge treat a
  track per (class, id), as `calculate_cmap.py` does.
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

SUBMISSION_VECTOR = "submission_vector"
POS_PREDICTIONS = "pos_predictions"


def read_submission_vector(entry: Any, where: str) -> FrameVectors:
    """One frame of a `submission_vector.json` (`vectors`, `scores`, `labels`, our optional `track_ids`)."""
    if not isinstance(entry, Mapping):
        raise ReplayError(f"{where}: expected an object with vectors / scores / labels")
    return _read_columns(entry, where, id_field="track_ids")


def index_pos_predictions(path: Any, document: list[Any]) -> dict[str, Any]:
    """`pos_predictions.pkl` frames keyed by `meta["token"]`."""
    entries: dict[str, Any] = {}
    for position, item in enumerate(document):
        where = f"{path}: frame [{position}]"
        if not isinstance(item, Mapping):
            raise ReplayError(f"{where}: expected a dict with vectors / labels / scores / global_ids / meta")
        meta = item.get("meta")
        token = meta.get("token") if isinstance(meta, Mapping) else None
        if token is None:
            raise ReplayError(f"{where}: meta.token: missing (MapTracker's pos_predictions.pkl keeps each frame's "
                              "img_metas there)")
        token = str(token)
        if token in entries:
            raise ReplayError(f"{where}: meta.token {token} appears twice")
        entries[token] = item
    return entries


def read_pos_predictions(entry: Mapping[str, Any], where: str) -> FrameVectors:
    """One frame of MapTracker's `pos_predictions.pkl`: its `global_ids` become track ids."""
    return _read_columns(entry, where, id_field="global_ids", ids_required=True)


def _read_columns(entry: Mapping[str, Any], where: str, *, id_field: str, ids_required: bool = False) -> FrameVectors:
    vectors = list_field(entry, "vectors", where)
    scores = list_field(entry, "scores", where)
    labels = list_field(entry, "labels", where)
    if ids_required or entry.get(id_field) is not None:
        track_ids: list[Any] | None = list_field(entry, id_field, where)
    else:
        track_ids = None
    lengths = {"vectors": len(vectors), "scores": len(scores), "labels": len(labels)}
    if track_ids is not None:
        lengths[id_field] = len(track_ids)
    if len(set(lengths.values())) > 1:
        raise ReplayError(f"{where}: fields differ in length ({', '.join(f'{k} {v}' for k, v in lengths.items())})")
    return frame_vectors([
        (points_xy(vectors[i], f"{where}: vectors[{i}]"), _label(labels[i], f"{where}: labels[{i}]"),
         score_of(scores[i], f"{where}: scores[{i}]"),
         None if track_ids is None else track_id_of(track_ids[i], f"{where}: {id_field}[{i}]"))
        for i in range(len(vectors))
    ])


def _label(value: Any, field_name: str) -> int | str:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    return class_of(value, field_name, names=None)
