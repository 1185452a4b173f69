"""`extract` stage: one scene of a dataset -> `frames.parquet` and `gt_instances.parquet` (docs/data.md).

The key covers the dataset kind and split, the scene, the `ExtractConfig`, the extractor code and
a fingerprint of the files the scene reads (`SceneInfo.files`), not the root folder's name: the
same files elsewhere give the same artifact.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import data_specs.frames
import data_specs.gt_instances
from data_specs.common import read_table, write_table
from histrackmap.datasets import api
from histrackmap.datasets.base import ExtractConfig
from pipelines.cache import ArtifactRef, ArtifactStore, fingerprint_files
from pipelines.codedigest import stage_code_digest
from pipelines.stages.common import DatasetRef, SceneRecord
from pipelines.toolchain import stage_toolchain

NAME = "extract"
VERSION = 1
FRAMES_FILE = "frames.parquet"
GT_FILE = "gt_instances.parquet"


@dataclass(frozen=True)
class ExtractKey:
    """The config part of the key: which scene, read how."""

    dataset: str
    split: str
    scene_id: str
    extract: ExtractConfig


def run_extract(store: ArtifactStore, dataset: DatasetRef, scene: SceneRecord, config: ExtractConfig, *,
                force: bool = False) -> ArtifactRef:
    fingerprint = fingerprint_files(dataset.root_path, scene.files)

    def compute(folder: Path) -> dict:
        extracted = api.extract_scene(dataset.dataset, dataset.root_path, scene.info(), dataset.split, config)
        where = f"scene {scene.scene_id}"
        frames = data_specs.frames.validate(extracted.frames, source=f"{where} {FRAMES_FILE}")
        gt = data_specs.gt_instances.validate(extracted.gt_instances, source=f"{where} {GT_FILE}")
        write_table(frames, folder / FRAMES_FILE)
        write_table(gt, folder / GT_FILE)
        return {"dataset": dataset.dataset, "scene_id": scene.scene_id, "location": scene.location,
                "n_frames": frames.num_rows, "n_gt_instances": gt.num_rows,
                "map_repairs": dict(extracted.map_repairs)}  # histrackmap.datasets.validate

    key_config = ExtractKey(dataset=dataset.dataset, split=dataset.split, scene_id=scene.scene_id, extract=config)
    return store.run(NAME, VERSION, config=key_config, fingerprint=fingerprint, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__),
                     compute=compute, force=force)


def read_frames(ref: ArtifactRef):  # noqa: ANN201 - pa.Table
    return read_table(ref.file(FRAMES_FILE))


def read_gt(ref: ArtifactRef):  # noqa: ANN201 - pa.Table
    return read_table(ref.file(GT_FILE))
