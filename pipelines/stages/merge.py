"""`merge` stage: tracked `predictions` + `frames` -> `global_map.parquet` (GeoParquet, the scene's
global frame; paper Sec. 3.4, MapTracker's Merge). Its PNG is drawn by the render stage, with the GT."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from histrackmap.merge import global_frame_name, merge_scene
from histrackmap.merge.config import MergeConfig
from histrackmap.merge.geoparquet import read_global_map as read_geoparquet_map
from histrackmap.merge.geoparquet import write_global_map
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.codedigest import stage_code_digest
from pipelines.stages import extract, predict
from pipelines.toolchain import stage_toolchain

NAME = "merge"
VERSION = 2
GLOBAL_MAP_FILE = "global_map.parquet"


@dataclass(frozen=True)
class MergeStageConfig:
    """The build's merge: MapTracker's rules at the metrics' resolution by default
    (`MergeConfig.resolution_preserving`: crossings unioned, 0.05 m simplification; with the GT
    replayed MapTracker's hull and 0.5 m simplification cost GlobalMapNet's GAP ~0.2, see README);
    `MergeStageConfig(MergeConfig())` is MapTracker's exactly."""

    merge: MergeConfig = field(default_factory=MergeConfig.resolution_preserving)


def run_merge(store: ArtifactStore, extracted: ArtifactRef, predicted: ArtifactRef, config: MergeStageConfig, *,
              force: bool = False) -> ArtifactRef:
    def compute(folder: Path) -> dict:
        frames = extract.read_frames(extracted)
        global_map = merge_scene(frames, predict.read_predictions(predicted), config.merge)
        dataset = extracted.meta.get("dataset", "")
        location = frames.column("location")[0].as_py() if frames.num_rows else ""
        frame_name = global_frame_name(dataset, location or "")
        write_global_map(global_map, folder / GLOBAL_MAP_FILE, frame_name)
        classes = global_map.column("class_id").to_numpy() if global_map.num_rows else np.zeros(0, np.int8)
        return {"scene_id": extracted.meta.get("scene_id"), "frame": frame_name,
                "n_global": {str(c): int(np.count_nonzero(classes == c)) for c in (0, 1, 2)}}

    return store.run(NAME, VERSION, config=config, inputs={"extract": extracted, "predict": predicted},
                     code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute, force=force)


def read_global_map(ref: ArtifactRef) -> pa.Table:
    return read_geoparquet_map(ref.file(GLOBAL_MAP_FILE))
