"""One scene's input tables, checked and turned into arrays the metrics work on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs import predictions as pred_spec
from data_specs.common import points_to_list, poses_to_numpy
from histrackmap.metrics.config import MetricsError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Elements:
    """Map elements (GT instances or predictions) of one scene as arrays, in table row order."""

    class_id: IntArray
    frame_index: IntArray
    points: list[FloatArray]  # (n_i, 2) local frame
    track_id: IntArray  # -1 where null
    track_known: NDArray[np.bool_]
    score: FloatArray  # 1.0 for GT

    def __len__(self) -> int:
        return len(self.class_id)

    def take(self, rows: IntArray) -> "Elements":
        rows = np.asarray(rows, dtype=np.int64)
        return Elements(self.class_id[rows], self.frame_index[rows], [self.points[i] for i in rows],
                        self.track_id[rows], self.track_known[rows], self.score[rows])


@dataclass(frozen=True, eq=False)
class SceneInputs:
    dataset: str
    scene_id: str
    frame_index: IntArray  # (F,) as in `frames`
    global_SE3_local: FloatArray  # (F, 4, 4)
    gt: Elements
    predictions: Elements

    @property
    def n_frames(self) -> int:
        return len(self.frame_index)

    def pose_of(self, frame_index: IntArray) -> FloatArray:
        """(N, 4, 4) local2global of each given frame index."""
        return self.global_SE3_local[np.searchsorted(self.frame_index, frame_index)]


def _ids(column: pa.ChunkedArray) -> tuple[IntArray, NDArray[np.bool_]]:
    known = pc.is_valid(column).to_numpy(zero_copy_only=False).astype(bool)
    values = pc.fill_null(column, -1).to_numpy(zero_copy_only=False).astype(np.int64)
    return values, known


def _elements(table: pa.Table, track_column: str, with_score: bool) -> Elements:
    track_id, known = _ids(table.column(track_column))
    score = (table.column("score").to_numpy().astype(np.float64) if with_score
             else np.ones(table.num_rows))
    return Elements(
        class_id=table.column("class_id").to_numpy().astype(np.int64),
        frame_index=table.column("frame_index").to_numpy().astype(np.int64),
        points=points_to_list(table.column("points")),
        track_id=track_id, track_known=known, score=score,
    )


def _single_scene(table: pa.Table, name: str) -> tuple[str, str] | None:
    if table.num_rows == 0:
        return None
    datasets = pc.unique(table.column("dataset")).to_pylist()
    scenes = pc.unique(table.column("scene_id")).to_pylist()
    if len(datasets) != 1 or len(scenes) != 1:
        raise MetricsError(f"{name}: one scene per call expected, got datasets {datasets}, scenes {scenes[:5]}")
    return datasets[0], scenes[0]


def scene_inputs(frames: pa.Table, gt_instances: pa.Table, predictions: pa.Table,
                 sources: dict[str, str] | None = None) -> SceneInputs:
    """Validate the three tables of one scene (data_specs contracts, one scene, same scene id in
    all, frame indices known to `frames`) and convert them. Raises `MetricsError` or
    `ContractError` naming the table, the scene and the field."""
    sources = sources or {}
    frames = frames_spec.validate(frames, source=sources.get("frames"))
    gt_instances = gt_spec.validate(gt_instances, source=sources.get("gt"))
    predictions = pred_spec.validate(predictions, source=sources.get("pred"))
    scene = _single_scene(frames, sources.get("frames", "frames"))
    if scene is None:
        raise MetricsError(f"{sources.get('frames', 'frames')}: no frames")
    for table, key in ((gt_instances, "gt"), (predictions, "pred")):
        other = _single_scene(table, sources.get(key, key))
        if other is not None and other != scene:
            raise MetricsError(
                f"{sources.get(key, key)}: scene {other[0]}/{other[1]} does not match the frames' "
                f"scene {scene[0]}/{scene[1]}")
    frame_index = frames.column("frame_index").to_numpy().astype(np.int64)
    for table, key in ((gt_instances, "gt"), (predictions, "pred")):
        used = table.column("frame_index").to_numpy().astype(np.int64)
        unknown = ~np.isin(used, frame_index)
        if unknown.any():
            row = int(np.flatnonzero(unknown)[0])
            raise MetricsError(f"{sources.get(key, key)}: scene {scene[1]}, row {row}: frame_index {used[row]} "
                               f"is not in the frames table")
    return SceneInputs(
        dataset=scene[0], scene_id=scene[1], frame_index=frame_index,
        global_SE3_local=poses_to_numpy(frames.column("local2global")),
        gt=_elements(gt_instances, "gt_track_id", with_score=False),
        predictions=_elements(predictions, "track_id", with_score=True),
    )
