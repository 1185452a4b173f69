"""`gt_tracks` stage: `gt_instances` with `gt_track_id` filled (docs/metrics.md, C-mAP, GT track ids)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

import data_specs.gt_instances
from data_specs.common import read_table, write_table
from histrackmap.metrics.track_ids import assign_gt_track_ids
from histrackmap.types import ROI_60X30, Roi
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.stages import extract
from pipelines.codedigest import stage_code_digest
from pipelines.toolchain import stage_toolchain

NAME = "gt_tracks"
VERSION = 1
GT_FILE = "gt_instances.parquet"


@dataclass(frozen=True)
class GtTracksConfig:
    roi: Roi = ROI_60X30


def run_gt_tracks(store: ArtifactStore, extracted: ArtifactRef, config: GtTracksConfig, *,
                  force: bool = False) -> ArtifactRef:
    def compute(folder: Path) -> dict:
        frames = extract.read_frames(extracted)
        gt = assign_gt_track_ids(frames, extract.read_gt(extracted), config.roi)
        gt = data_specs.gt_instances.validate(gt, source=f"scene {extracted.meta.get('scene_id')} {GT_FILE}")
        if gt.column("gt_track_id").null_count:
            raise ValueError(f"scene {extracted.meta.get('scene_id')}: assign_gt_track_ids left "
                             f"{gt.column('gt_track_id').null_count} gt_track_id value(s) null")
        write_table(gt, folder / GT_FILE)
        ids = gt.column("gt_track_id").to_numpy()
        classes = gt.column("class_id").to_numpy()
        return {"scene_id": extracted.meta.get("scene_id"),
                "n_gt_tracks": {str(c): int(len(np.unique(ids[classes == c]))) for c in (0, 1, 2)}}

    return store.run(NAME, VERSION, config=config, inputs={"extract": extracted}, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__),
                     compute=compute, force=force)


def read_gt(ref: ArtifactRef):  # noqa: ANN201 - pa.Table
    return read_table(ref.file(GT_FILE))
