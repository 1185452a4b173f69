"""The tracker on the shared AV2 log: GT fed in without ids comes out with MapTracker's GT tracks."""

from __future__ import annotations

import numpy as np

from data_specs.common import points_to_list
from histrackmap.datasets import av2
from histrackmap.datasets.base import ExtractConfig
from histrackmap.metrics.track_ids import assign_gt_track_ids
from histrackmap.predictors.tables import predictions_table
from histrackmap.tracking import TrackerConfig, track_scene
from histrackmap.types import Roi


def test_gt_without_ids_is_split_into_the_gt_tracks(av2_dataroot):
    (scene,) = av2.list_scenes(av2_dataroot, "val", ExtractConfig())
    extracted = av2.extract_scene(av2_dataroot, scene, "val", ExtractConfig())
    frames = extracted.frames
    gt = assign_gt_track_ids(frames, extracted.gt_instances, Roi())
    as_predictions = predictions_table(
        "av2", scene.scene_id, gt.column("frame_index").to_numpy(), gt.column("class_id").to_numpy(),
        np.ones(len(gt)), points_to_list(gt.column("points")))
    tracked = track_scene(frames, as_predictions, TrackerConfig())
    assert len(tracked) == len(gt)  # every row tracked, in order
    ours = tracked.column("track_id").to_numpy()
    reference = gt.column("gt_track_id").to_numpy()
    # Same partition of the rows: each of our tracks is one GT track and each GT track one of ours
    # (including a 0.02 m divider stub at the ROI corner that grows into a divider next frame).
    pairs = set(zip(ours.tolist(), reference.tolist()))
    assert len(pairs) == len(set(ours.tolist())) == len(set(reference.tolist()))
